#!/usr/bin/env python3
"""How well the ``trajectory`` follower's drift fit follows PX4's velocity-estimate drift, offline,
on flown logs (``utm4d fly --log`` / ``sitl/px4_flights.py``'s CSVs): the drift is exogenous (the
EKF's), so a fit can be judged open loop on any flight's telemetry before it is flown.

    python sitl/drift_fit.py out/px4/*_trajectory_*.csv [--windows 0.5 1 2] [--gates 0.5 inf]

The drift d = v - dp/dt (v the velocity estimate, p the position estimate): "measured" as the
centred slope of x = p - integral(v dt) over 1 s; each fit (the follower's, replayed on the log's
telemetry, for each window and gate) against it, from t0 to the plan's end, split into the parts
where the follower's reference accelerates more than 0.5 m/s^2 (corners, speed changes) or not:
the median absolute error per axis (ENU x / y / z, m/s). First, per plan, the measured drift's
std per axis (what the vehicle model's EKF_VEL_BIAS_E / _N / _Z stand for). The plan of each log
is found from its name (PLAN_FOLLOWER_N.csv) in flightplans/, sitl/heldout/ or sitl/ident/.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from utm4d.follower import TrajectoryFollower  # noqa: E402
from utm4d.plans import load_plans  # noqa: E402


def plan_of(csv: Path):
    stem = csv.stem.rsplit("_", 2)[0]
    for d in (ROOT / "flightplans", ROOT / "sitl" / "heldout", ROOT / "sitl" / "ident"):
        if (d / f"{stem}.yaml").is_file():
            return load_plans([d / f"{stem}.yaml"]).plans[0]
    raise SystemExit(f"{csv}: no plan {stem}.yaml in flightplans/, sitl/heldout/ or sitl/ident/")


def measured_drift(t: np.ndarray, p: np.ndarray, v: np.ndarray, half: int = 10) -> np.ndarray:
    """-(slope of p - integral v) over 2 * half + 1 samples around each (NaN at the ends)."""
    x = p - np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t)[:, None], axis=0)])
    out = np.full_like(x, np.nan)
    for i in range(half, len(t) - half):
        s = slice(i - half, i + half + 1)
        tc = t[s] - t[s].mean()
        out[i] = -(tc @ (x[s] - x[s].mean(axis=0))) / (tc @ tc)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--windows", nargs="+", type=float, default=[0.5, 1.0, 2.0], help="fit windows, s")
    ap.add_argument("--gates", nargs="+", type=float, default=[math.inf, 0.5],
                    help="drift_gate values, m/s^2 (inf: the fit never pauses)")
    args = ap.parse_args(argv)
    errs: dict[tuple[float, float], tuple[list, list]] = {(w, g): ([], []) for w in args.windows for g in args.gates}
    spread: dict[str, list] = {}
    for csv in args.logs:
        plan = plan_of(csv)
        d = np.genfromtxt(csv, delimiter=",", names=True)
        t = d["t"]
        p = np.c_[d["x"], d["y"], d["z"]]
        v = np.c_[d["vx"], d["vy"], d["vz"]]
        truth = measured_drift(t, p, v)
        inside = (t >= 0) & (t <= plan.waypoints[-1, 3]) & np.isfinite(truth).all(axis=1)
        spread.setdefault(plan.id, []).append(truth[inside].std(axis=0))
        for (w, g), (quiet, acc) in errs.items():
            f = TrajectoryFollower(plan.waypoints, plan.max_speed, drift_window=w, drift_gate=g)
            fit, a_ref = np.empty_like(p), np.empty(len(t))
            for i in range(len(t)):
                f.command(t[i], p[i], v[i])
                fit[i] = f._drift
                a_ref[i] = np.linalg.norm(f.reference(t[i] + f.lead)[2])
            hi = inside & (a_ref > 0.5)
            quiet.append(fit[inside & ~hi] - truth[inside & ~hi])
            acc.append(fit[hi] - truth[hi])
    print("| plan | logs | drift std east / north / up (m/s) |\n|---|---|---|")
    for plan_id, rows in sorted(spread.items()):
        print(f"| {plan_id} | {len(rows)} | {' / '.join(f'{x:.3f}' for x in np.mean(rows, axis=0))} |")
    print(f"\n{len(args.logs)} logs; median |fit - drift| (m/s, x / y / z)")
    print("| window (s) | gate (m/s^2) | reference steady | reference accelerating |")
    print("|---|---|---|---|")
    for (w, g), (quiet, acc) in errs.items():
        q, a = (np.median(np.abs(np.concatenate(e)), axis=0) if e else np.full(3, np.nan) for e in (quiet, acc))
        print(f"| {w:g} | {g:g} | {' / '.join(f'{x:.3f}' for x in q)} | {' / '.join(f'{x:.3f}' for x in a)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
