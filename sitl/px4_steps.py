#!/usr/bin/env python3
"""Velocity step responses of a real PX4 SITL SIH instance, measured through MAVSDK offboard
velocity setpoints (what the velocity followers send): the figures the vehicle model is
calibrated to (``utm4d.calibration.SITL_FIGURES``).

    python sitl/px4_steps.py --build ../shared/px4-sitl [--repeat 2] [--json out.json]

Per run: a fresh PX4 instance, arm, take off to 10 m, offboard, hover 4 s, then a 2 m/s step east
for 5 s, hover, a +1 m/s climb step for 3 s, hover, a -1 m/s descent step for 3 s; telemetry
(the EKF's velocity) logged at 20 Hz. Figures as :func:`utm4d.vehicle_model.step_metrics` defines
them (dead time = first 5 % of the final value, 63 % / 90 % times, overshoot), plus the speed after
5 s of the 2 m/s step.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from utm4d import px4sitl  # noqa: E402
from utm4d.vehicle_link import VehicleLink  # noqa: E402
from utm4d.vehicle_model import step_metrics  # noqa: E402

RATE = 20.0  # Hz


async def _hold_velocity(link: VehicleLink, v_ned, duration: float, log: list, t0: float) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + duration
    while loop.time() < end:
        await link.set_velocity_ned(np.asarray(v_ned, float))
        tel = link.telemetry
        log.append((loop.time() - t0, *tel.velocity_ned, *v_ned))
        await asyncio.sleep(1.0 / RATE)


@contextlib.asynccontextmanager
async def offboard_at_10m(build: str, name: str):
    """A fresh PX4 SITL instance, armed, taken off to 10 m and in offboard holding there: yields
    its VehicleLink; on the way out it holds, lands, and the instance is stopped."""
    with tempfile.TemporaryDirectory(prefix=f"utm4d-px4-{name}-") as tmp:
        inst = await asyncio.to_thread(px4sitl.start, build, run_root=Path(tmp))
        try:
            link = VehicleLink(inst.url, name=name)
            try:
                await link.connect(60.0)
                await link.arm()
                await link.takeoff(10.0)
                await link.start_offboard_position(link.telemetry.position_ned.copy())
                yield link
                await link.hold()
                await link.land()
            finally:
                await link.close()
        finally:
            await asyncio.to_thread(inst.stop)


async def one_run(build: str) -> dict[str, float]:
    async with offboard_at_10m(build, "steps") as link:
        loop = asyncio.get_running_loop()
        log: list = []
        t0 = loop.time()
        phases = [((0, 0, 0), 4.0, None), ((0, 2.0, 0), 5.0, "xy"), ((0, 0, 0), 5.0, None),
                  ((0, 0, -1.0), 3.0, "up"), ((0, 0, 0), 4.0, None), ((0, 0, 1.0), 3.0, "down"),
                  ((0, 0, 0), 3.0, None)]
        marks = {}
        for v, dur, name in phases:
            if name:
                marks[name] = (len(log), loop.time() - t0)
            await _hold_velocity(link, v, dur, log, t0)
            if name:
                marks[name] = (*marks[name], len(log))
    a = np.array(log)
    out = {}
    for name, axis, amp in (("xy", 2, 2.0), ("up", 3, -1.0), ("down", 3, 1.0)):  # NED columns: 1 N, 2 E, 3 D
        i0, ts, i1 = marks[name]
        t = a[i0:i1, 0] - ts
        v = a[i0:i1, axis]
        m = step_metrics(t, v, amp)
        out.update({f"{name}_{k}": float(val) for k, val in m.items()})
        if name == "xy":
            out["xy_v_at_5s"] = float(np.mean(v[t >= t[-1] - 0.25]))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build", default=os.environ.get("UTM4D_PX4_SITL"), required=os.environ.get("UTM4D_PX4_SITL") is None)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    runs = [asyncio.run(one_run(args.build)) for _ in range(args.repeat)]
    keys = list(runs[0])
    for k in keys:
        vals = [r[k] for r in runs]
        print(f"{k:18s} " + "  ".join(f"{v:7.3f}" for v in vals))
    if args.json:
        args.json.write_text(json.dumps(runs, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
