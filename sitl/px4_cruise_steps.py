#!/usr/bin/env python3
"""In-flight velocity steps at cruise speed on a real PX4 SITL SIH instance, next to the vehicle
model given the same commands: how fast PX4 brakes, turns a 90-degree corner and speeds up at
3-4 m/s, where the followers fly (``sitl/px4_steps.py`` only steps from hover at 2 m/s).

    python sitl/px4_cruise_steps.py --build ../shared/px4-sitl [--repeat 2] [--speed 3.5] [--jitter 0.5] [--json out.json]

Per run: a fresh PX4, arm, take off to 10 m, offboard, hover 4 s, then MAVSDK velocity (NED)
setpoints at 20 Hz: ``go`` east at SPEED for 7 s (a step from hover), ``brake`` to 0 for 5 s,
east at SPEED again for 7 s, ``turn`` to 2 m/s north for 5 s (the 90-degree corner), hover 4 s,
then ``jitter``: east at SPEED for 10 s with the vertical setpoint alternating +-JITTER m/s every
setpoint (as a follower reacting to noise sends it), against ``go``'s steady cruise: PX4's
horizontal anti-windup runs only when the produced acceleration is short of the wanted one, and
thrust below hover cuts the produced horizontal acceleration, so such jitter lowers the cruise.
Telemetry (the EKF's velocity, what PX4's loop tracks) is logged with each command. The model
(default parameters, noise off) is flown through the logged command sequence from rest, and the
figures of each step (on the stepped axis, from its value at the step to the commanded one) are
printed for PX4's runs and the model: dead time (first 5 % of the change), times to 63 % and
90 %, overshoot (fraction of the change). ``turn`` is measured on the east axis (3.5 -> 0).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from utm4d.vehicle_model import PX4Params, replay_commands, step_metrics, with_params  # noqa: E402

sys.path.insert(0, str(ROOT / "sitl"))
from px4_steps import offboard_at_10m  # noqa: E402

RATE = 20.0  # Hz
STEPS = ("go", "brake", "turn")


def phases(speed: float, jitter: float = 0.0) -> list[tuple[tuple[float, float, float], float, str | None]]:
    """(velocity NED m/s, duration s, step name or None); in ``jitter`` the vertical part's sign
    alternates every setpoint."""
    out = [((0.0, 0.0, 0.0), 4.0, None), ((0.0, speed, 0.0), 7.0, "go"), ((0.0, 0.0, 0.0), 5.0, "brake"),
           ((0.0, speed, 0.0), 7.0, None), ((2.0, 0.0, 0.0), 5.0, "turn"), ((0.0, 0.0, 0.0), 4.0, None)]
    if jitter > 0:
        out += [((0.0, speed, jitter), 10.0, "jitter"), ((0.0, 0.0, 0.0), 3.0, None)]
    return out


async def fly(build: str, speed: float, jitter: float = 0.0) -> tuple[np.ndarray, dict[str, tuple[int, int]]]:
    """Rows (t s, vN, vE, vD telemetry, cN, cE, cD command) and each step's row range."""
    async with offboard_at_10m(build, "cruise-steps") as link:
        loop = asyncio.get_running_loop()
        log: list = []
        marks: dict[str, tuple[int, int]] = {}
        t0 = loop.time()
        tick = t0
        for v, dur, name in phases(speed, jitter):
            i0 = len(log)
            end = tick + dur
            sign = 1.0
            while tick < end - 1e-9:
                sp = (v[0], v[1], sign * v[2] if name == "jitter" else v[2])
                sign = -sign
                await link.set_velocity_ned(np.asarray(sp, float))
                log.append((loop.time() - t0, *link.telemetry.velocity_ned, *sp))
                tick += 1.0 / RATE
                await asyncio.sleep(max(0.0, tick - loop.time()))
            if name:
                marks[name] = (i0, len(log))
    return np.array(log), marks


def model_replay(log: np.ndarray, params: PX4Params | None = None) -> np.ndarray:
    """The model's velocity (NED m/s, noise off) under the logged commands, from rest at 10 m."""
    c = log[:, 4:7]
    v = replay_commands(log[:, 0], np.c_[c[:, 1], c[:, 0], -c[:, 2]], params)  # NED -> ENU and back
    return np.c_[v[:, 1], v[:, 0], -v[:, 2]]


def figures(t: np.ndarray, v_ned: np.ndarray, log: np.ndarray, marks) -> dict[str, float]:
    """Step figures of one run (PX4's telemetry or the model's replay) on the stepped axis."""
    out = {}
    for name in STEPS:
        i0, i1 = marks[name]
        axis = 1  # east: go, brake, and the turn's east part
        start = float(v_ned[i0, axis])
        target = float(log[i0, 4 + axis])
        m = step_metrics(t[i0:i1] - t[i0], v_ned[i0:i1, axis] - start, target - start)
        out.update({f"{name}_{k}": float(m[k]) for k in ("dead_time", "t63", "t90", "overshoot")})
        out[f"{name}_from"] = start
    for name in ("go", "jitter"):  # cruise speed east over the phase's last 3 s
        if name in marks:
            i0, i1 = marks[name]
            sel = slice(i0, i1)
            tt = t[sel]
            out[f"{name}_cruise"] = float(np.mean(v_ned[sel, 1][tt >= tt[-1] - 3.0]))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build", default=os.environ.get("UTM4D_PX4_SITL"), help="PX4 SITL build folder")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--speed", type=float, default=3.5, help="cruise speed east, m/s (default 3.5)")
    ap.add_argument("--jitter", type=float, default=0.5,
                    help="vertical setpoint jitter of the last cruise, +- m/s (default 0.5; 0: none)")
    ap.add_argument("--json", type=Path, default=None, help="every run's log and figures")
    ap.add_argument("--from-json", type=Path, nargs="+", default=None,
                    help="no flight: the runs saved by --json, the model's column recomputed (today's model)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="a utm4d.vehicle_model.PX4Params field set for the model's column (to try a value)")
    args = ap.parse_args(argv)
    try:
        params = with_params(args.param)
    except ValueError as e:
        ap.error(str(e))
    if args.from_json:
        saved = [(np.array(r["log"]), {k: tuple(v) for k, v in r["marks"].items()})
                 for f in args.from_json for r in json.loads(f.read_text())]
    elif not args.build:
        ap.error("--build (or UTM4D_PX4_SITL) is needed to fly")
    else:
        saved = [asyncio.run(fly(args.build, args.speed, args.jitter)) for _ in range(args.repeat)]
    runs = []
    for log, marks in saved:
        t = log[:, 0]
        runs.append({"log": log.tolist(), "marks": marks, "px4": figures(t, log[:, 1:4], log, marks),
                     "model": figures(t, model_replay(log, params), log, marks)})
    print(f"{'figure':18s} " + "  ".join(f"PX4 #{k}  model" for k in range(len(runs))))
    for key in runs[0]["px4"]:
        print(f"{key:18s} " + "  ".join(f"{r['px4'][key]:6.3f} {r['model'][key]:6.3f}" for r in runs))
    keys = [f"{n}_{k}" for n in STEPS for k in ("dead_time", "t63")]
    px4 = np.array([[r["px4"][k] for k in keys] for r in runs]).mean(axis=0)
    model = np.array([[r["model"][k] for k in keys] for r in runs]).mean(axis=0)
    print(f"model vs PX4 (means over the runs), dead times and 63 % times: relative rms "
          f"{float(np.sqrt(np.mean(((model - px4) / px4) ** 2))):.2f}")
    if args.json and not args.from_json:
        args.json.write_text(json.dumps(runs) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
