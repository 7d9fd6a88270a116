#!/usr/bin/env python3
"""PX4's own flight log (.ulg) of a SITL flight: the EKF's estimate against the SIH ground truth,
and the drift of its velocity estimate from its position estimate's rate, the disturbance the
vehicle model calls EKF_VEL_BIAS (``utm4d.vehicle_model.PX4Params``).

    python sitl/ulog_estimate.py LOG.ulg [--from S --to S]

Reads ``vehicle_local_position`` (estimate) and ``vehicle_local_position_groundtruth`` (SIH) with
pyulog (``pip install pyulog``; a flight with PX4's logger on: ``utm4d.px4sitl.start(...,
logger=True)``). Prints, per NED axis, the estimate's position and velocity error against the
truth (mean, std), the drift d = v_est - d(p_est)/dt over 1 s windows (std, correlation time),
the largest speed estimated and flown (truth), and the heading estimate's error (deg).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def correlation_time(x: np.ndarray, dt: float) -> float:
    """Lag (s) at which the autocorrelation of x falls below 1/e."""
    x = x - x.mean()
    ac = np.correlate(x, x, "full")[x.size - 1:]
    ac = ac / ac[0]
    below = np.flatnonzero(ac < np.exp(-1.0))
    return float(below[0] * dt) if below.size else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ulog")
    ap.add_argument("--from", dest="t_from", type=float, default=None, help="s of log time (default: takeoff + 5 s)")
    ap.add_argument("--to", dest="t_to", type=float, default=None, help="s of log time (default: the end - 10 s)")
    args = ap.parse_args(argv)
    try:
        from pyulog import ULog
    except ImportError:
        print("sitl/ulog_estimate.py needs pyulog: pip install pyulog", file=sys.stderr)
        return 2
    topics = ["vehicle_local_position", "vehicle_local_position_groundtruth", "vehicle_attitude",
              "vehicle_attitude_groundtruth"]
    u = ULog(args.ulog, topics)
    d = {x.name: x.data for x in u.data_list}
    est, tru = d["vehicle_local_position"], d["vehicle_local_position_groundtruth"]
    te, tt = est["timestamp"] * 1e-6, tru["timestamp"] * 1e-6
    airborne = np.flatnonzero(-est["z"] > 2.0)
    t0 = args.t_from if args.t_from is not None else (te[airborne[0]] + 5.0 if airborne.size else te[0])
    t1 = args.t_to if args.t_to is not None else te[-1] - 10.0
    grid = np.arange(t0, t1, 0.05)  # 20 Hz
    print(f"{args.ulog}: {t1 - t0:.1f} s from log time {t0:.1f} s")
    print(f"{'axis':5s} {'pos err mean':>12s} {'std':>6s} {'vel err mean':>12s} {'std':>6s} "
          f"{'drift std':>9s} {'drift tc':>8s}")
    for p, v, name in (("x", "vx", "N"), ("y", "vy", "E"), ("z", "vz", "D")):
        pe, pt = np.interp(grid, te, est[p]), np.interp(grid, tt, tru[p])
        ve, vt = np.interp(grid, te, est[v]), np.interp(grid, tt, tru[v])
        k = 20  # 1 s windows
        drift = np.convolve(ve, np.ones(k + 1) / (k + 1), "valid") - (pe[k:] - pe[:-k]) / (k * 0.05)
        print(f"{name:5s} {np.mean(pe - pt):12.3f} {np.std(pe - pt):6.3f} {np.mean(ve - vt):12.3f} "
              f"{np.std(ve - vt):6.3f} {np.std(drift):9.3f} {correlation_time(drift, 0.05):8.2f}")
    speed = [np.linalg.norm(np.c_[[np.interp(grid, tm, data[v]) for v in ("vx", "vy", "vz")]], axis=0)
             for tm, data in ((te, est), (tt, tru))]
    i = int(np.argmax(speed[0]))
    print(f"speed: estimate max {speed[0].max():.3f} m/s (the truth then {speed[1][i]:.3f}), "
          f"truth max {speed[1].max():.3f} m/s")
    a, g = d["vehicle_attitude"], d["vehicle_attitude_groundtruth"]

    def yaw(data) -> np.ndarray:
        q = [data[f"q[{i}]"] for i in range(4)]
        return np.degrees(np.arctan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2)))

    ya = np.interp(grid, a["timestamp"] * 1e-6, yaw(a))
    yg = np.interp(grid, g["timestamp"] * 1e-6, yaw(g))
    dy = (ya - yg + 180.0) % 360.0 - 180.0
    print(f"heading estimate error: mean {dy.mean():.2f} deg, std {dy.std():.2f}, max |.| {np.abs(dy).max():.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
