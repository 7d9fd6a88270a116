"""Fly a whole traffic in fast time under one policy and say what was flown (issue 27, items 3-4).

Policies, on the same traffic, perturbations and seed:

* ``filed``: every plan flown as filed (no service at all);
* ``resolved``: strategic deconfliction before take-off only (``utm4d resolve``'s resolver, its
  defaults), then flown without a hub;
* ``hub``: the hub in the loop (:mod:`.hub_loop`): the plans as filed, registered with the hub's
  own service on a virtual clock, revised in flight by its monitoring cycle;
* ``resolved+hub``: both, as a service would run them: resolved before take-off, those plans
  filed with the hub, revised in flight.

The drones are the batch flight core (:mod:`.flights`: the ``trajectory`` follower's law and the
PX4-like vehicle model, numpy over drones); the losses are computed from their true positions
(:mod:`.losses`). Perturbations, each off by default and seeded: take-off delays, mean wind with
gusts, a spread of the vehicles' PX4 parameters.
"""

from __future__ import annotations

import asyncio
import logging
import math
import resource
import time
from dataclasses import asdict, dataclass, replace
from typing import Any, Callable, Sequence

import numpy as np

from ..deconfliction.continuous import resolve_continuous
from ..deconfliction.pads import Pad
from ..plans import Scenario, Traffic, position_at
from ..px4_params import PX4Params
from ..vehicle_batch import NOISE_PERIOD
from .flights import FlightBatch
from .hub_loop import HubInTheLoop
from .losses import FlownLosses, Tracks, flown_losses

POLICIES = ("filed", "resolved", "hub", "resolved+hub")
WITH_HUB = ("hub", "resolved+hub")  # the policies flown with the hub in the loop
DEFAULT_SAMPLE_HZ = 2.0  # Hz of the recorded tracks (the losses' input)
DEFAULT_SUBSTEP = 0.01  # s, the vehicles' physics step in fast time (5 ms in utm4d track)
#: The vehicle parameters a ``spread`` varies, each by a factor drawn uniformly in [1 - s, 1 + s]:
#: the response lags, the drag, the EKF's velocity drift and the turbulence (not the PX4 limits).
SPREAD_PARAMS = ("DEAD_TIME_XY", "ATT_TAU_XY", "EST_DELAY_XY", "SIH_KDV", "EKF_VEL_BIAS_E", "EKF_VEL_BIAS_N",
                 "EKF_VEL_BIAS_Z", "DRIFT_ACC_XY")


SPEED_HEADROOM = 1.5  # a drone's top speed in still air, x its max_speed


def airframe(max_speed: float) -> PX4Params:
    """The PX4 SIH quadrotor, as a drone of ``max_speed`` (m/s) would be set up: PX4's defaults
    (top speed g tan(MPC_TILTMAX_AIR) / (SIH_KDV / SIH_MASS) = 9.8 m/s in still air), with, for a
    faster drone, less drag so that it reaches SPEED_HEADROOM x its max_speed and MPC_XY_VEL_MAX
    above that (PX4's default 12 m/s would hold an 18 m/s drone back)."""
    base = PX4Params()
    top = 9.80665 * math.tan(math.radians(base.MPC_TILTMAX_AIR)) * base.SIH_MASS / base.SIH_KDV
    if SPEED_HEADROOM * max_speed <= top:
        return base
    kdv = base.SIH_KDV * top / (SPEED_HEADROOM * max_speed)
    return replace(base, SIH_KDV=kdv, MPC_XY_VEL_MAX=max(base.MPC_XY_VEL_MAX, SPEED_HEADROOM * max_speed))


@dataclass(frozen=True)
class Perturbations:
    """What the world does to the plans; every part off by default. ``takeoff_delay`` (s): each
    drone ready at its first waypoint U(0, this) s late; ``wind_mps``: one mean wind for the
    whole traffic (its direction drawn from the seed) with PX4Params.GUST_INTENSITY gusts;
    ``spread``: relative spread of :data:`SPREAD_PARAMS` across the drones; ``seed``."""

    takeoff_delay: float = 0.0
    wind_mps: float = 0.0
    spread: float = 0.0
    seed: int = 0

    def check(self) -> None:
        for name in ("takeoff_delay", "wind_mps", "spread"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: must be a finite number >= 0 (got {v!r})")
        if self.spread >= 1:
            raise ValueError(f"spread: must be < 1 (a factor 1 +- spread; got {self.spread!r})")

    def vehicles(self, max_speed: np.ndarray) -> tuple[list[PX4Params], np.ndarray, float, np.ndarray]:
        """Per drone: PX4 parameters (its airframe, :func:`airframe`, then the spread), take-off
        delay (s); the wind's heading (deg) and speeds (m/s)."""
        n = max_speed.shape[0]
        rng = np.random.default_rng([self.seed, 27])
        frames = {float(v): airframe(float(v)) for v in np.unique(max_speed)}
        params = [frames[float(v)] for v in max_speed]
        if self.spread > 0:
            f = rng.uniform(1 - self.spread, 1 + self.spread, (n, len(SPREAD_PARAMS)))
            params = [replace(b, **{k: getattr(b, k) * float(x) for k, x in zip(SPREAD_PARAMS, row)})
                      for b, row in zip(params, f)]
        delay = rng.uniform(0.0, self.takeoff_delay, n) if self.takeoff_delay > 0 else np.zeros(n)
        heading = float(rng.uniform(0.0, 360.0))
        return params, delay, heading, np.full(n, self.wind_mps)


@dataclass
class Flown:
    """A traffic flown under one policy: the tracks, the losses and what the drones did."""

    policy: str
    ids: list[str]
    tracks: Tracks
    losses: FlownLosses
    finish: np.ndarray  # (n,) plan clock s each drone was done
    deviation: np.ndarray  # (n,) m, largest distance from its filed plan at the same time
    delay: np.ndarray  # (n,) s, arrival (within ARRIVE_RADIUS) at its last waypoint after the filed plan's end; NaN: never
    wall_s: float
    sim_s: float
    peak_mib: float
    stats: dict[str, Any]
    complete: bool = True  # False: interrupted (Ctrl-C); what was flown until then

    def report(self) -> dict[str, Any]:
        def dist(a: np.ndarray) -> dict[str, float | None]:  # over the drones that flew to the end
            a = a[np.isfinite(a)]
            if not a.size:
                return {"mean": None, "p95": None, "max": None}
            return {"mean": float(a.mean()), "p95": float(np.percentile(a, 95)), "max": float(a.max())}

        flew = np.isfinite(self.finish)
        return {
            "policy": self.policy, "drones": len(self.ids), "drones_finished": int(flew.sum()),
            "losses": self.losses.summary(),
            "deviation_m": dist(np.where(flew, self.deviation, np.nan)), "arrival_delay_s": dist(self.delay),
            "not_arrived": int((flew & ~np.isfinite(self.delay)).sum()),
            "wall_s": self.wall_s, "simulated_s": self.sim_s,
            "speed_vs_real_time": self.sim_s / self.wall_s if self.wall_s > 0 else None,
            "peak_mib": self.peak_mib, "complete": self.complete, **self.stats,
        }


def _deviation(tracks: Tracks, plans: Sequence[np.ndarray]) -> np.ndarray:
    """Per drone, the largest distance (m) of its airborne samples within its plan's time span
    (not its flying start, behind the first waypoint) from its plan at the same time."""
    out = np.zeros(len(plans))
    for i, wp in enumerate(plans):  # per drone, vectorised over its samples (post-processing)
        on = tracks.air[:, i] & (tracks.t >= wp[0, 3]) & (tracks.t <= wp[-1, 3])
        if on.any():
            ref = position_at(wp, tracks.t[on])
            out[i] = float(np.linalg.norm(tracks.pos[on, i].astype(float) - ref, axis=1).max())
    return out


def fly(plans: Sequence[np.ndarray], max_speed: np.ndarray, ids: list[str], safety_distance: float,
        filed: Sequence[np.ndarray] | None = None, *, policy: str = "filed",
        perturbations: Perturbations = Perturbations(), rate_hz: float = 20.0,
        sample_hz: float = DEFAULT_SAMPLE_HZ, substep: float = DEFAULT_SUBSTEP,
        progress: Callable[[float, float], None] | None = None,
        hub: Callable[[FlightBatch], HubInTheLoop] | None = None, quiet_hub: bool = True,
        entry: str = "hover") -> Flown:
    """Fly ``plans`` (the policy's, per drone (m_i, 4) ENU m / s) in fast time and measure the
    flown losses of separation; deviation and delay are against ``filed`` (default the plans).
    ``hub``: makes, from the flights, the :class:`~.hub_loop.HubInTheLoop` stepped before every
    tick (the ``hub`` policy; ``quiet_hub``: only its errors are logged); ``entry``: how drones
    enter (:class:`~.flights.FlightBatch`: "hover" as utm4d fly, "inflight" cruising). Interrupted
    (KeyboardInterrupt), it measures what was flown and says it is incomplete."""
    perturbations.check()
    n = len(plans)
    max_speed = np.asarray(max_speed, dtype=float)
    params, delay, heading, wind = perturbations.vehicles(max_speed)
    drag = np.array([p.SIH_KDV / p.SIH_MASS for p in params])  # the follower knows its airframe's drag
    t_wall = time.perf_counter()
    fb = FlightBatch(plans, max_speed, rate_hz=rate_hz, params=params, wind_mps=wind, wind_dir_deg=heading,
                     seed=perturbations.seed, start_delay=delay, max_substep=substep, drag=drag,
                     noise_period=NOISE_PERIOD, entry=entry)
    loop = hub(fb) if hub is not None else None
    every = max(1, int(round(rate_hz / sample_hz)))
    t_first = fb.t
    t_last = float(fb.k_last.max()) * fb.period
    samples_t: list[float] = []
    samples_pos: list[np.ndarray] = []
    samples_air: list[np.ndarray] = []

    async def run() -> None:
        k = 0
        while not fb.finished:
            if loop is not None:
                await loop.step(fb)
            if k % every == 0:
                samples_t.append(fb.t)
                samples_pos.append(fb.position.astype(np.float32))
                samples_air.append(fb.airborne & ~fb.vehicle.on_ground)
            fb.tick()
            k += 1
            if progress is not None and k % 20 == 0:
                progress(fb.t - t_first, t_last - t_first)

    complete = True
    hub_log = logging.getLogger("utm4d.hub")
    level = hub_log.level
    if loop is not None and quiet_hub:
        hub_log.setLevel(logging.ERROR)  # its per-conflict warnings would flood a terminal; counted in the report
    try:
        asyncio.run(run())
    except KeyboardInterrupt:
        complete = False
    finally:
        hub_log.setLevel(level)
    k_done = min(len(samples_t), len(samples_pos), len(samples_air))
    tracks = Tracks(np.array(samples_t[:k_done]), np.array(samples_pos[:k_done]).reshape(-1, n, 3),
                    np.array(samples_air[:k_done]).reshape(-1, n), list(ids))
    wall = time.perf_counter() - t_wall
    t_loss = time.perf_counter()
    losses = flown_losses(tracks, safety_distance)
    losses.mark_in_plan(fb.t0, fb.t_end)  # the plans as flown (revised ones included) start and end there
    t_loss = time.perf_counter() - t_loss
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024.0  # Linux: KiB; the process's peak
    ref = list(filed) if filed is not None else list(plans)
    stats = {"entry": entry, "rate_hz": rate_hz, "sample_hz": sample_hz, "substep_s": substep, "losses_s": t_loss,
             "perturbations": asdict(perturbations)}
    if loop is not None:
        stats.update(loop.report())
        rogue = np.isfinite(loop.left_plan_at)
        involved = rogue[losses.a] | rogue[losses.b]
        stats["link"]["losses_with_off_plan_drones"] = {
            "events": int(involved.sum()),
            "min_distance_m": float(losses.distance[involved].min()) if involved.any() else None}
    return Flown(policy, list(ids), tracks, losses, fb.finished_at.copy(), _deviation(tracks, ref),
                 fb.arrived_at - np.array([w[-1, 3] for w in ref]), wall,
                 float(fb.t - t_first), peak / 2 ** 20, stats, complete)


def policy_plans(policy: str, scenario: Scenario, safety_distance: float, tau: float) -> tuple[list[np.ndarray], dict]:
    """The plans a policy flies: as filed, or resolved before take-off (``utm4d resolve``'s
    resolver and defaults: plans resampled to tau, the scenario's pads, PX4's dynamics)."""
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r} (choose from {', '.join(POLICIES)})")
    filed = [p.waypoints for p in scenario.plans]
    if policy in ("filed", "hub"):  # the hub revises the filed plans in flight
        return filed, {}
    traffic = Traffic.from_plans(scenario.plans, tau)
    pads = [Pad(p.name, p.x, p.y, p.z, p.radius, p.capacity) for p in scenario.pads] or None
    t0 = time.perf_counter()
    res = resolve_continuous(traffic, safety_distance, tau, pads=pads)
    rev = res.revised(traffic)
    out = [rev.plan_points(k) for k in range(rev.n_plans)]
    return out, {"resolve_s": time.perf_counter() - t0, "left_unresolved": len(res.unresolved)}
