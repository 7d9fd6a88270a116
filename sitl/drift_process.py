#!/usr/bin/env python3
"""The EKF velocity-estimate drift as a random process: its statistics on flown logs against the
vehicle model's (``EKF_VEL_BIAS_*``), measured the same way, and a fit of the model's process.

    python sitl/drift_process.py LOGS.csv ... [--window 40] [--param NAME=VALUE ...] [--fit [--level CSV ...]]

The drift d = v - dp/dt (v the velocity estimate, p the position estimate, ENU) is measured on
each log (``utm4d fly --log`` / ``sitl/px4_flights.py``'s CSVs) as ``sitl/drift_fit.py`` does,
over the plan's time, cut into windows of ``--window`` s. Per window and axis: the std and the
autocorrelation at lags of 1, 2, 4 and 8 s (the window's mean removed); printed, the median over
the windows. The model's side: its drift process (``utm4d.vehicle_model``, held in the air, no
follower needed: in the model d is that process exactly) sampled at the logs' rate over 32
windows of the same length from 4 seeds, through the same estimator (the finite window biases the
autocorrelation down on both sides alike). ``--fit``: for each correlation time and period of a
grid, the stds that match the logs' (or ``--level``'s: the drift is smaller late after PX4's boot
than in the first minutes, where every table flight is) and the mismatch of the autocorrelations
(sum of squares over lags and the two horizontal axes), best first.

Why: the first-order (Gauss-Markov) drift identified in issue 12 (std and 1/e time) left
``predictive``, whose correction is bounded to 0.6 m/s while on schedule, at 0.55-0.9x of PX4's
space error on most plans. Measured this way, PX4's drift is smoother than that (east
autocorrelation 0.87-0.89 at 1 s against 0.72; north 0.82 against 0.74) and swings back (-0.30
at 8 s east), as a GNSS-aided EKF's velocity/position error loop does, and it was larger on the
identification flights in the first minutes after PX4's boot than on the later ones.
docs/sitl.md section 9 has the fit, and how it was judged.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "sitl"))

from drift_fit import measured_drift, plan_of  # noqa: E402
from utm4d.tracking import read_log_csv  # noqa: E402
from utm4d.vehicle_model import PX4Params, VehicleModel, with_params  # noqa: E402

LAGS = (1.0, 2.0, 4.0, 8.0)  # s
AXES = ("east", "north", "up")
TC_GRID = (2.0, 3.0, 4.0, 6.0, 8.0)  # s
PERIOD_GRID = (0.0, 10.0, 14.0, 18.0, 25.0)  # s, 0: first order
MODEL_WINDOWS = 32  # the model's side: enough windows for its median to be nearly exact


def window_stats(d: np.ndarray, dt: float) -> np.ndarray:
    """(1 + len(LAGS), 3): std and autocorrelations per axis of one window of drift d (n, 3)."""
    x = d - d.mean(axis=0)
    var = x.var(axis=0)
    rows = [np.sqrt(var)]
    with np.errstate(invalid="ignore", divide="ignore"):
        for lag in LAGS:
            k = int(round(lag / dt))
            rows.append((x[k:] * x[:-k]).mean(axis=0) / var if 0 < k < len(x) else np.full(3, np.nan))
    return np.array(rows)


def windows(d: np.ndarray, dt: float, length: float) -> list[np.ndarray]:
    """Consecutive whole windows of ``length`` s of d (NaN rows dropped first: the estimator's
    ends; a flown log has no gaps inside the plan's time)."""
    d = d[np.isfinite(d).all(axis=1)]
    n = int(round(length / dt))
    return [d[i:i + n] for i in range(0, len(d) - n + 1, n)]


def log_stats(csvs: list[Path], length: float) -> tuple[list[np.ndarray], float]:
    """Per-window statistics of the flown logs, and their sample period (s)."""
    out, dts = [], []
    for csv in csvs:
        log = read_log_csv(csv)
        end = plan_of(csv).waypoints[-1, 3]
        inside = (log.t >= 0.0) & (log.t <= end)
        t, p, v = log.t[inside], log.pos[inside], log.vel[inside]
        dt = float(np.median(np.diff(t)))
        dts.append(dt)
        out += [window_stats(w, dt) for w in windows(measured_drift(t, p, v), dt, length)]
    return out, float(np.median(dts))


def model_drift(params: PX4Params, seconds: float, dt: float, seed: int) -> np.ndarray:
    """(n, 3) the model's EKF velocity-estimate drift, ENU m/s, every dt s, held at 10 m."""
    m = VehicleModel(params, position=(0.0, 0.0, 10.0), seed=seed)
    hold = np.array([0.0, 0.0, 10.0])
    m.step(20.0, position_sp=hold)  # past the start from 0
    out = np.empty((int(round(seconds / dt)), 3))
    for i in range(len(out)):
        m.step(dt, position_sp=hold)
        out[i] = m.velocity_estimate_drift
    return out


def model_stats(params: PX4Params, n_windows: int, length: float, dt: float, seeds=(0, 1, 2, 3)) -> list:
    per_seed = max(1, -(-n_windows // len(seeds)))
    out = []
    for s in seeds:
        d = model_drift(params, per_seed * length + 30 * dt, dt, s)  # + the estimator's NaN ends (10 samples each)
        t = np.arange(len(d)) * dt
        d = measured_drift(t, np.zeros_like(d), d)  # the logs' estimator: d's slope-window mean
        out += [window_stats(w, dt) for w in windows(d, dt, length)]
    return out


def summary(stats: list[np.ndarray]) -> np.ndarray:
    """Median over the windows (an axis without drift has NaN autocorrelations: NaN stays)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(np.array(stats), axis=0)


def show(name: str, s: np.ndarray, n: int) -> str:
    cells = [f"{s[0, i]:.3f} | " + " ".join(f"{s[1 + j, i]:+.2f}" for j in range(len(LAGS))) for i in range(3)]
    return f"| {name} | {n} | " + " | ".join(cells) + " |"


def mismatch(model: np.ndarray, flown: np.ndarray) -> float:
    return float(np.sum((model[1:, :2] - flown[1:, :2]) ** 2))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--window", type=float, default=40.0, help="s per window (default 40)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="a utm4d.vehicle_model.PX4Params field for the model's side")
    ap.add_argument("--fit", action="store_true", help="fit the correlation time, period and stds")
    ap.add_argument("--level", nargs="+", type=Path, default=None, metavar="CSV",
                    help="with --fit: match the stds on these logs instead (e.g. flights soon after PX4's boot, "
                         "as the table's), the autocorrelations on LOGS")
    args = ap.parse_args(argv)
    if args.window < 3 * max(LAGS):
        ap.error(f"--window must be at least {3 * max(LAGS):g} s")
    if args.level and not args.fit:
        ap.error("--level needs --fit")
    try:
        params = with_params(args.param)
    except ValueError as e:
        ap.error(str(e))
    flown, dt = log_stats(args.logs, args.window)
    if not flown:
        ap.error(f"no whole window of {args.window:g} s in the logs")
    head = " | ".join(f"{a} std (m/s) | {a} autocorr. {'/'.join(f'{x:g}' for x in LAGS)} s" for a in AXES)
    print(f"drift statistics over windows of {args.window:g} s (median over the windows), sampled every {dt:.2f} s\n")
    print(f"| drift | windows | {head} |\n|---|---|" + "---|" * 6)
    f = summary(flown)
    print(show("flown", f, len(flown)))
    m_stats = model_stats(params, MODEL_WINDOWS, args.window, dt)
    m = summary(m_stats)
    print(show(f"model (TC {params.EKF_VEL_BIAS_TC:g} s, period {params.EKF_VEL_BIAS_PERIOD:g} s)", m, len(m_stats)))
    if args.fit:
        level = f
        if args.level:
            lv, _ = log_stats(args.level, args.window)
            if not lv:
                ap.error(f"--level: no whole window of {args.window:g} s in those logs")
            level = summary(lv)
            print(show("flown (--level)", level, len(lv)))
        rows = []
        for tc in TC_GRID:
            for period in PERIOD_GRID:
                unit = replace(params, EKF_VEL_BIAS_TC=tc, EKF_VEL_BIAS_PERIOD=period,
                               EKF_VEL_BIAS_E=1.0, EKF_VEL_BIAS_N=1.0, EKF_VEL_BIAS_Z=1.0)
                s = summary(model_stats(unit, MODEL_WINDOWS, args.window, dt))
                rows.append((mismatch(s, f), tc, period, level[0] / s[0]))
        rows.sort(key=lambda r: r[0])
        print("\nfit, best first: | TC (s) | period (s) | EKF_VEL_BIAS_E / _N / _Z (m/s) | autocorr. mismatch |")
        print("|---|---|---|---|")
        for err, tc, period, std in rows[:8]:
            print(f"| {tc:g} | {period:g} | {' / '.join(f'{x:.3f}' for x in std)} | {err:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
