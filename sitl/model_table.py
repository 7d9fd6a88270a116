#!/usr/bin/env python3
"""The README's model-vs-real-PX4 table, its model side recomputed with today's model: for every
row of the table (plan, follower, the real-PX4 space / time means measured), the model's figures
(``utm4d track``'s simulate, median of seeds 0-9, as ``sitl/px4_flights.py --report``) and the
ratios model / real, with how many of the figures are within 0.7-1.5x (the unrounded ratios;
the README's column is rounded, so ``--only-readme`` may count one more).

    python sitl/model_table.py [--readme README.md] [--param NAME=VALUE ...] [--seeds N ...] [--noise N] [--only-readme]

``--param``: a ``utm4d.vehicle_model.PX4Params`` field set for the model (to try a value before
it is the default). ``--only-readme``: count the README's own ratio column, no simulation.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from utm4d.plans import load_plans  # noqa: E402
from utm4d.tracking import metrics, simulate  # noqa: E402
from utm4d.vehicle_model import PX4Params, with_params  # noqa: E402

ROW = re.compile(r"^\| (\w+) \| (\w+) \| (\d+) \| ([\d.]+) \([^)]*\) \| ([\d.]+) \([^)]*\) \| [\d.]+ \| "
                 r"([\d.]+) / ([\d.]+) \| ([\d.]+) / ([\d.]+) \|$")
LO, HI = 0.7, 1.5


def readme_rows(readme: Path) -> list[tuple]:
    """(plan, follower, px4 space m, px4 time s, readme model space, time, ratio space, time)."""
    return [(m[1], m[2], *(float(m[i]) for i in range(4, 10)))
            for m in map(ROW.match, readme.read_text().splitlines()) if m]


def plan_file(plan: str) -> Path:
    for d in (ROOT / "flightplans", ROOT / "sitl" / "heldout"):
        if (d / f"{plan}.yaml").is_file():
            return d / f"{plan}.yaml"
    raise SystemExit(f"no plan {plan}.yaml")


def model_runs(plan: str, follower: str, params: PX4Params, seeds=(0, 1, 2)) -> np.ndarray:
    """(len(seeds), 2): the model's space and time error means (m, s), one row per seed."""
    p = load_plans([plan_file(plan)]).plans[0]
    return np.array([(m["space_error"]["mean"], m["time_error"]["mean"])
                     for m in (metrics(simulate(p.waypoints, p.max_speed, follower, seed=s, params=params), p.waypoints)
                               for s in seeds)])


def model(plan: str, follower: str, params: PX4Params, seeds=(0, 1, 2)) -> tuple[float, float]:
    s, t = np.median(model_runs(plan, follower, params, seeds), axis=0)
    return float(s), float(t)


def noise_ceiling(runs: list[np.ndarray], draws: int = 200, seed: int = 0) -> np.ndarray:
    """How many of the 2 x len(runs) figures a *perfect* model would get within LO-HI x, judged as
    the README judges it: the model itself stands in for PX4. Per draw, each row's seeds are
    shuffled; the mean of 3 stands in for PX4's 3 flights, the median of 3 others for the model.
    ``runs``: per row, (n >= 6, 2) per-seed figures. Returns the count of each draw."""
    rng = np.random.default_rng(seed)
    counts = np.zeros(draws, dtype=np.int64)
    for r in runs:
        for d in range(draws):
            k = rng.permutation(r.shape[0])
            ratio = np.median(r[k[3:6]], axis=0) / r[k[:3]].mean(axis=0)
            counts[d] += int(((ratio >= LO) & (ratio <= HI)).sum())
    return counts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--readme", type=Path, default=ROOT / "README.md")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--only-readme", action="store_true")
    ap.add_argument("--followers", nargs="*", default=None, help="only these rows (default all)")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)),
                    help="model seeds, median (default 0-9, the README's; tune on others)")
    ap.add_argument("--noise", type=int, default=0, metavar="N",
                    help="also fly seeds 0..N-1 (N >= 6) of every row and print the noise ceiling: how many "
                         "figures the model would get within the band against itself (3 seeds' mean as PX4)")
    args = ap.parse_args(argv)
    try:
        params = with_params(args.param)
    except ValueError as e:
        ap.error(f"--param {e}")
    rows = readme_rows(args.readme)
    if args.followers:
        rows = [r for r in rows if r[1] in args.followers]
    print("| plan | follower | PX4 space / time | model space / time | model / real | README ratio |")
    print("|---|---|---|---|---|---|")
    n_in = n_readme = 0
    runs: list[np.ndarray] = []
    if args.noise and args.noise < 6:
        ap.error("--noise needs N >= 6 (3 seeds as PX4, 3 as the model)")
    if args.noise and args.only_readme:
        ap.error("--noise simulates: not with --only-readme")
    if min(args.seeds) < 0:
        ap.error("--seeds must be >= 0")
    for plan, fol, s_px4, t_px4, _, _, rs, rt in rows:
        if args.noise:
            runs.append(model_runs(plan, fol, params, seeds=tuple(range(args.noise))))
        if args.only_readme:
            ms, mt = s_px4 * rs, t_px4 * rt
        elif args.noise and max(args.seeds) < args.noise:  # the seeds are among the noise runs
            ms, mt = (float(v) for v in np.median(runs[-1][args.seeds], axis=0))
        else:
            ms, mt = model(plan, fol, params, seeds=tuple(args.seeds))
        qs, qt = ms / s_px4, mt / t_px4
        n_in += (LO <= qs <= HI) + (LO <= qt <= HI)  # the ratios themselves, not as printed
        n_readme += (LO <= rs <= HI) + (LO <= rt <= HI)
        flag = "" if LO <= qs <= HI and LO <= qt <= HI else " *"
        print(f"| {plan} | {fol} | {s_px4:.3f} / {t_px4:.3f} | {ms:.3f} / {mt:.3f} | {qs:.2f} / {qt:.2f}{flag} "
              f"| {rs:.2f} / {rt:.2f} |", flush=True)
    print(f"\n{n_in} of {2 * len(rows)} figures within {LO}-{HI}x (README's column: {n_readme})")
    if runs:
        c = noise_ceiling(runs)
        print(f"noise ceiling (the model against itself, {args.noise} seeds, 200 draws): median {np.median(c):.0f} "
              f"of {2 * len(rows)}, 5-95 % {np.percentile(c, 5):.0f}-{np.percentile(c, 95):.0f}, "
              f"min {c.min()}, max {c.max()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
