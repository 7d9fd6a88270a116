"""Mocked PX4s that take off and land quicker, for the real-time tests that check plumbing (links,
hub revisions, faults, CLI output) rather than flight figures.

A default mocked flight to 10 m spends ~10 s taking off (MPC_TKO_SPEED 1.5 m/s) and ~15 s landing
(MPC_LAND_SPEED 0.7 m/s below 5 m, MPC_LAND_CRWL 0.3 m/s in the last metre, COM_DISARM_LAND 2 s);
these take ~6 s and ~8 s. None of the four acts while a plan is flown: the mock uses them only in
its TAKEOFF and LAND modes and after touchdown (offboard tracking, hold and RTL's climb and return
are unchanged). Tests that compare with the offline model or the paper's figures keep the default
take-off (tests/test_fly.py's offline-track test lands quickly: after its log ends).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any, Sequence

from utm4d.mock_vehicle import MockConfig, fleet_configs
from utm4d.vehicle_model import PX4Params

#: climb at the climb limit (MPC_Z_VEL_MAX_UP 3 m/s), descend at the descent limit (1.5 m/s)
QUICK_PARAMS = replace(PX4Params(), MPC_TKO_SPEED=3.0, MPC_LAND_SPEED=1.5)
#: the last metre at 1 m/s; auto-disarm as soon as the land detector says ON_GROUND
QUICK_EXTRA_PARAMS = {"MPC_LAND_CRWL": 1.0, "COM_DISARM_LAND": 1.0}


def quick(params: PX4Params | None = None, *, takeoff: bool = True) -> PX4Params:
    """``params`` (default :class:`PX4Params`) with QUICK_PARAMS' landing speed and, unless
    ``takeoff`` is False, its take-off speed (pass QUICK_EXTRA_PARAMS to the mock as well)."""
    p = replace(params or PX4Params(), MPC_LAND_SPEED=QUICK_PARAMS.MPC_LAND_SPEED)
    return replace(p, MPC_TKO_SPEED=QUICK_PARAMS.MPC_TKO_SPEED) if takeoff else p


def quick_fleet(plans: Sequence[Any], *, params: PX4Params | None = None, takeoff: bool = True,
                **kw: Any) -> list[MockConfig]:
    """:func:`utm4d.mock_vehicle.fleet_configs` with the quick landing (and take-off, see quick)."""
    return fleet_configs(plans, params=quick(params, takeoff=takeoff), extra_params=QUICK_EXTRA_PARAMS, **kw)


def quick_sim_args(*, takeoff: bool = True) -> list[str]:
    """The ``utm4d sim --param`` options for the same quick landing (and take-off)."""
    p = quick(takeoff=takeoff)
    names = ["MPC_LAND_SPEED"] + (["MPC_TKO_SPEED"] if takeoff else [])
    items = [f"{n}={getattr(p, n):g}" for n in names] + [f"{n}={v:g}" for n, v in QUICK_EXTRA_PARAMS.items()]
    return [a for item in items for a in ("--param", item)]
