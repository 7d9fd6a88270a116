#!/usr/bin/env python3
"""Is PX4's velocity-estimate error a function of the acceleration? From PX4's own .ulg of SITL
flights (``sitl/px4_flights.py --ulg``): the EKF's velocity estimate minus the SIH ground truth,
e = v_est - v_true (ENU m/s), against the true acceleration a (ENU m/s^2), over the offboard part
of each flight (nav_state OFFBOARD).

    python sitl/accel_error.py out/px4ulg/*.ulg [--tau 1 2 4 8]

The law tried: an inertial-navigation error that the acceleration drives and the GNSS fusion
bleeds off with a time constant tau, de/dt = K a - e / tau, K = [[s, -k], [k, s]] horizontally
(s: accelerometer scale error along the acceleration, k: a heading (yaw) error rotating it,
rad), and s_z vertically. With F the acceleration low-passed that way (dF/dt = a - F / tau, F ~ the
velocity change of the last tau seconds), e = K F + l a (l, s: a timing offset of the estimate,
e.g. a GNSS delay the EKF assumes wrong): a linear least-squares fit of (s, k, l, s_z, l_z) per
flight and pooled, with its R^2 (the share of e's variance explained), next to a world-frame
constant bias and the heading estimate's error (vehicle_attitude vs its ground truth, deg).
Prints one row per log and per tau, then the pooled fits (over the logs given).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

OFFBOARD = 14  # vehicle_status.nav_state


def load(path: Path, dt: float = 0.05) -> dict[str, np.ndarray]:
    """The offboard part of a flight on a 20 Hz grid: t (s), e (ENU m/s), a (true, ENU m/s^2),
    v (true, ENU m/s), heading error (deg)."""
    from pyulog import ULog

    topics = ["vehicle_local_position", "vehicle_local_position_groundtruth", "vehicle_status",
              "vehicle_attitude", "vehicle_attitude_groundtruth"]
    u = ULog(str(path), topics)
    d = {x.name: x.data for x in u.data_list}
    est, tru, st = d["vehicle_local_position"], d["vehicle_local_position_groundtruth"], d["vehicle_status"]
    ts = st["timestamp"] * 1e-6
    off = np.flatnonzero(st["nav_state"] == OFFBOARD)
    if not off.size:
        raise SystemExit(f"{path}: never in offboard")
    t0 = ts[off[0]]
    later = np.flatnonzero((ts > t0) & (st["nav_state"] != OFFBOARD))
    t1 = ts[later[0]] if later.size else est["timestamp"][-1] * 1e-6
    grid = np.arange(t0, t1, dt)
    te, tt = est["timestamp"] * 1e-6, tru["timestamp"] * 1e-6

    def enu(data, tm, n, e, dwn) -> np.ndarray:  # NED fields -> ENU columns
        return np.c_[np.interp(grid, tm, data[e]), np.interp(grid, tm, data[n]), -np.interp(grid, tm, data[dwn])]

    ve, vt = enu(est, te, "vx", "vy", "vz"), enu(tru, tt, "vx", "vy", "vz")
    pe = enu(est, te, "x", "y", "z")
    # drift d = v_est - d(p_est)/dt: minus the slope of x = p_est - integral(v_est) over 1 s (centred)
    x = pe - np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (ve[1:] + ve[:-1]) * dt, axis=0)])
    tc = np.arange(-10, 11) * dt
    drift = np.c_[[-np.convolve(x[:, i], tc[::-1] / (tc @ tc), "same") for i in range(3)]].T
    drift[:10], drift[-10:] = np.nan, np.nan
    # true acceleration: centred difference of the true velocity, smoothed over 0.25 s
    a = np.gradient(vt, dt, axis=0)
    k = np.ones(5) / 5
    a = np.c_[[np.convolve(a[:, i], k, "same") for i in range(3)]].T

    def yaw(data) -> np.ndarray:
        q = [data[f"q[{i}]"] for i in range(4)]
        return np.degrees(np.arctan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2)))

    att, attg = d["vehicle_attitude"], d["vehicle_attitude_groundtruth"]
    dy = (np.interp(grid, att["timestamp"] * 1e-6, yaw(att)) - np.interp(grid, attg["timestamp"] * 1e-6, yaw(attg))
          + 180.0) % 360.0 - 180.0
    ok = np.isfinite(drift).all(axis=1)
    return {"t": (grid - t0)[ok], "e": (ve - vt)[ok], "d": drift[ok], "a": a[ok], "v": vt[ok], "yaw_err": dy[ok]}


def lowpass(a: np.ndarray, tau: float, dt: float = 0.05) -> np.ndarray:
    """F with dF/dt = a - F / tau (F: the velocity change of about the last tau s)."""
    f = np.zeros_like(a)
    c = np.exp(-dt / tau)
    for i in range(1, len(a)):
        f[i] = c * f[i - 1] + tau * (1 - c) * a[i]
    return f


def design(f: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Design matrices for e_xy = [[s, -k], [k, s]] F_xy + l a_xy (columns s, k, l) and
    e_z = s_z F_z + l_z a_z (columns s_z, l_z); l (s): a timing offset of the estimate."""
    fx, fy = f[:, 0], f[:, 1]
    xh = np.r_[np.c_[fx, -fy, a[:, 0]], np.c_[fy, fx, a[:, 1]]]
    return xh, np.c_[f[:, 2], a[:, 2]]


def fit(runs: list[dict], tau: float, key: str = "e") -> dict[str, float]:
    xs, ys, zs, zy = [], [], [], []
    for r in runs:
        f = lowpass(r["a"], tau)
        xh, xz = design(f, r["a"])
        xs.append(xh)
        ys.append(np.r_[r[key][:, 0], r[key][:, 1]])
        zs.append(xz)
        zy.append(r[key][:, 2])
    xh, yh, xz, yz = np.concatenate(xs), np.concatenate(ys), np.concatenate(zs), np.concatenate(zy)
    ch, *_ = np.linalg.lstsq(xh, yh, rcond=None)
    cz, *_ = np.linalg.lstsq(xz, yz, rcond=None)
    r2h = 1 - np.sum((yh - xh @ ch) ** 2) / np.sum(yh ** 2)
    r2z = 1 - np.sum((yz - xz @ cz) ** 2) / np.sum(yz ** 2)
    return {"s": float(ch[0]), "k_deg": float(np.degrees(ch[1])), "l": float(ch[2]), "sz": float(cz[0]),
            "lz": float(cz[1]), "r2h": float(r2h), "r2z": float(r2z)}


def row(name: str, tau: float, f: dict[str, float]) -> str:
    return (f"| {name} | {tau:g} | {f['s']:+.3f} | {f['k_deg']:+.2f} | {f['l']:+.3f} | {f['sz']:+.3f} | "
            f"{f['lz']:+.3f} | {f['r2h']:.2f} | {f['r2z']:.2f} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--tau", nargs="+", type=float, default=[1.0, 2.0, 4.0, 8.0], help="s")
    ap.add_argument("--target", nargs="+", choices=("e", "d"), default=["e", "d"],
                    help="e: estimate - truth; d: estimate - its position's rate (the model's EKF_VEL_BIAS)")
    args = ap.parse_args(argv)
    runs = {p.stem: load(p) for p in args.logs}
    print("| log | s | e mean E / N / U (m/s) | e std E / N / U | |e_h| max | d std E / N / U "
          "| yaw err mean / std (deg) |")
    print("|---|---|---|---|---|---|---|")
    for name, r in runs.items():
        e = r["e"]
        print(f"| {name} | {r['t'][-1]:.0f} | {' / '.join(f'{x:+.3f}' for x in e.mean(0))} | "
              f"{' / '.join(f'{x:.3f}' for x in e.std(0))} | {np.hypot(e[:, 0], e[:, 1]).max():.2f} | "
              f"{' / '.join(f'{x:.3f}' for x in r['d'].std(0))} | "
              f"{r['yaw_err'].mean():+.2f} / {r['yaw_err'].std():.2f} |")
    for key in args.target:
        print(f"\nper log: {key} = K F_tau(a); s (scale), k (deg, heading), s_z; R^2 horizontal / vertical")
        print("| log | tau (s) | s | k (deg) | l (s) | s_z | l_z (s) | R^2 xy | R^2 z |")
        print("|---|---|---|---|---|---|---|---|---|")
        for name, r in runs.items():
            for tau in args.tau:
                print(row(name, tau, fit([r], tau, key)))
        print(f"\n{key}: pooled over the logs given")
        print("| logs | tau (s) | s | k (deg) | l (s) | s_z | l_z (s) | R^2 xy | R^2 z |")
        print("|---|---|---|---|---|---|---|---|---|")
        for tau in args.tau:
            print(row("all", tau, fit(list(runs.values()), tau, key)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
