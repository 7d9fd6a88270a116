#!/usr/bin/env python3
"""Do real-PX4 flights meet the same estimator drift? PX4's SIH draws all its sensor noise from C's
``rand()`` and never seeds it, so every boot replays one noise sequence; the EKF's velocity-estimate
drift d = v - dp/dt (v the velocity estimate, p the position estimate, ENU) is then nearly the same
function of the time since boot in every flight, whatever the plan or follower.

    python sitl/sih_noise.py out/px4/*.csv [--lag 10]

For each pair of flown logs (``utm4d fly --log`` / ``sitl/px4_flights.py``'s CSVs), the drift on a
0.5 s grid of plan time (centred slope over 1 s), and the best correlation of the two drifts over
time shifts within +-``--lag`` s (all three axes together): near 1 means the two flights met the same
drift, shifted. Printed: per flight its most similar other flight (correlation, shift), then the
share of pairs above 0.8 (19 flights of 2026-12-21 started as soon as PX4 was ready: 18 had a twin
at 0.88-0.99, median over all pairs 0.63).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

STEP = 0.5  # s, drift grid


def drift(csv: Path) -> np.ndarray:
    """(n, 3) drift on the STEP grid from t = 0, m/s (rows with too few samples dropped at the end)."""
    a = np.genfromtxt(csv, delimiter=",", names=True)
    t = a["t"]
    out = []
    for c in np.arange(0.5, t.max() - 0.5, STEP):
        m = (t >= c - 0.5) & (t < c + 0.5)
        if m.sum() < 10:
            break
        out.append([a[f"v{ax}"][m].mean() - np.polyfit(t[m], a[ax][m], 1)[0] for ax in "xyz"])
    return np.array(out)


def best_match(a: np.ndarray, b: np.ndarray, max_shift: int) -> tuple[float, float]:
    """Best normalised correlation of a and b over shifts of b by -max_shift..max_shift steps,
    on overlaps of at least 20 s: (correlation, shift in s)."""
    best = (-1.0, 0.0)
    for k in range(-max_shift, max_shift + 1):
        x, y = (a[k:], b) if k >= 0 else (a, b[-k:])
        n = min(len(x), len(y))
        if n * STEP < 20.0:
            continue
        x, y = x[:n] - x[:n].mean(0), y[:n] - y[:n].mean(0)
        r = float((x * y).sum() / np.sqrt((x * x).sum() * (y * y).sum()))
        if r > best[0]:
            best = (r, k * STEP)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="+", type=Path)
    ap.add_argument("--lag", type=float, default=10.0, help="largest time shift tried, s (default 10)")
    args = ap.parse_args(argv)
    names = [f"{p.parent.name}/{p.stem}" for p in args.logs]
    waits = {}
    for name, p in zip(names, args.logs):
        j = p.with_suffix(".json")
        waits[name] = json.loads(j.read_text()).get("px4_boot_wait_s") if j.is_file() else None
    d = [drift(p) for p in args.logs]
    n, shift = len(d), int(round(args.lag / STEP))
    r = np.full((n, n), np.nan)
    lag = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1, n):
            r[i, j], lag[i, j] = best_match(d[i], d[j], shift)
            r[j, i], lag[j, i] = r[i, j], -lag[i, j]
    print("flight                                  boot wait  drift rms E/N/U (m/s)   most similar flight              r     shift")
    for i in range(n):
        j = int(np.nanargmax(r[i])) if n > 1 else i
        w = "-" if waits[names[i]] is None else f"{waits[names[i]]:5.1f} s"
        rms = np.sqrt((d[i] ** 2).mean(0))
        print(f"{names[i]:38s}  {w:>9s}  {rms[0]:.2f} / {rms[1]:.2f} / {rms[2]:.2f}      "
              f"{names[j]:38s}  {r[i, j]:+.2f}  {lag[i, j]:+5.1f} s")
    if n > 1:
        iu = np.triu_indices(n, 1)
        print(f"pairs with r > 0.8: {(r[iu] > 0.8).sum()} of {len(iu[0])}; median r {np.median(r[iu]):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
