#!/usr/bin/env python3
"""Open-loop replay: the velocity commands a follower sent to real PX4 (the ``--log`` CSV of
``utm4d fly``: t, x, y, z, vx, vy, vz, cmd_vx, cmd_vy, cmd_vz, ENU) flown through the vehicle model
(noise off, from the flight's first state), its velocity against PX4's EKF velocity. Prints, over
the flights given, how much faster than PX4 the model flies along the command, by how jittery
the command is (mean |change| per setpoint over 1 s, m/s), and by commanded speed.

    python sitl/command_replay.py out/px4/*_predictive_*.csv

PX4's velocity includes its estimate's drift (a few tenths of m/s, zero-mean over flights), so
only the means over many flights say something. Not for ``trajectory`` flights: their position
setpoints are not in the CSV. (2026-12-21, docs/sitl.md section 8: on 18 ``predictive`` flights the
model was +0.26 m/s fast where the command jittered more than 0.3 m/s per setpoint, +0.11 with the
anti-windup against the produced thrust; on 18 ``carrot`` flights' smooth commands +0.07 / +0.05.)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from utm4d.vehicle_model import PX4Params, replay_commands  # noqa: E402

BINS = {"jitter < 0.1": lambda j, s: j < 0.1, "jitter 0.1-0.3": lambda j, s: (j >= 0.1) & (j < 0.3),
        "jitter > 0.3": lambda j, s: j >= 0.3, "speed < 3": lambda j, s: s < 3.0,
        "speed 3-3.9": lambda j, s: (s >= 3.0) & (s < 3.9), "speed >= 3.9": lambda j, s: s >= 3.9}


def replay(csv: Path, params: PX4Params | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t s, PX4 velocity, model velocity, command), ENU m/s, one row per log line."""
    a = np.genfromtxt(csv, delimiter=",", names=True)
    px4 = np.c_[a["vx"], a["vy"], a["vz"]]
    cmd = np.c_[a["cmd_vx"], a["cmd_vy"], a["cmd_vz"]]
    model = replay_commands(a["t"], cmd, params, position=(a["x"][0], a["y"][0], a["z"][0]), velocity=px4[0])
    return a["t"], px4, model, cmd


def along_bias(csvs: list[Path], params: PX4Params | None = None) -> dict[str, tuple[float, int]]:
    """Per bin: mean (model - PX4) horizontal velocity along the command (m/s) and sample count,
    over samples after the first 2 s at a commanded speed above 1 m/s."""
    sums = {k: [0.0, 0] for k in BINS}
    for f in csvs:
        t, px4, model, cmd = replay(f, params)
        speed = np.hypot(cmd[:, 0], cmd[:, 1])
        u = cmd[:, :2] / np.maximum(speed, 1e-6)[:, None]
        along = ((model[:, :2] - px4[:, :2]) * u).sum(axis=1)
        step = np.r_[0.0, np.hypot(*np.diff(cmd[:, :2], axis=0).T)]
        jitter = np.convolve(step, np.ones(20) / 20, "same")  # mean |change| per setpoint over 1 s
        keep = (t > 2.0) & (speed > 1.0)
        for k, sel in BINS.items():
            m = keep & sel(jitter, speed)
            sums[k][0] += float(along[m].sum())
            sums[k][1] += int(m.sum())
    return {k: (s / n if n else float("nan"), n) for k, (s, n) in sums.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+", type=Path, help="utm4d fly --log CSVs of real-PX4 flights")
    args = ap.parse_args(argv)
    print(f"{len(args.logs)} flights: model - PX4 velocity along the command (m/s)")
    for k, (bias, n) in along_bias(args.logs).items():
        print(f"  {k:15s} {bias:+.3f}  ({n} samples)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
