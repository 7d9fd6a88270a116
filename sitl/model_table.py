#!/usr/bin/env python3
"""The README's model-vs-real-PX4 table, its model side recomputed with today's model: for every
row of the table (plan, follower, the real-PX4 space / time means measured), the model's figures
(``utm4d track``'s simulate, mean over seeds 0-19, as ``sitl/px4_flights.py --report``) and the
ratios model / real, with how many of the figures are within 0.7-1.5x (the unrounded ratios;
the README's column is rounded, so ``--only-readme`` may count one more).

    python sitl/model_table.py [--readme FILE ...] [--param NAME=VALUE ...] [--seeds N ...] [--noise N] [--only-readme]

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
from utm4d.tracking import MODEL_SEEDS, seed_figures  # noqa: E402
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


def model_runs(plan: str, follower: str, params: PX4Params, seeds=MODEL_SEEDS) -> np.ndarray:
    """(len(seeds), 2): the model's space and time error means (m, s), one row per seed."""
    p = load_plans([plan_file(plan)]).plans[0]
    return seed_figures(p.waypoints, p.max_speed, follower, seeds, params)


def noise_ceiling(runs: list[np.ndarray], draws: int = 200, seed: int = 0,
                  model_seeds: int | None = None) -> np.ndarray:
    """How many of the 2 x len(runs) figures a *perfect* model would get within LO-HI x, judged as
    the README judges it: the model itself stands in for PX4. Per draw, each row's seeds are
    shuffled; the mean of 3 stands in for PX4's 3 flights, the mean of ``model_seeds`` others (all
    the others if None or fewer) for the model's prediction. ``runs``: per row, (n >= 6, 2)
    per-seed figures. Returns the count of each draw."""
    rng = np.random.default_rng(seed)
    counts = np.zeros(draws, dtype=np.int64)
    for r in runs:
        for d in range(draws):
            k = rng.permutation(r.shape[0])
            ratio = r[k[3:3 + model_seeds] if model_seeds else k[3:]].mean(axis=0) / r[k[:3]].mean(axis=0)
            counts[d] += int(((ratio >= LO) & (ratio <= HI)).sum())
    return counts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--readme", type=Path, nargs="+", default=[ROOT / "README.md"], metavar="FILE",
                    help="tables of real-PX4 figures (README.md, px4_flights.py --report output); several: the "
                         "model flies each plan and follower once, judged against each table")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--only-readme", action="store_true")
    ap.add_argument("--followers", nargs="*", default=None, help="only these rows (default all)")
    ap.add_argument("--spread", action="store_true",
                    help="also print, under each row, the model's figures per seed: min, median, max")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(MODEL_SEEDS),
                    help="model seeds, mean (default 0-19, the README's; tune on others)")
    ap.add_argument("--noise", type=int, default=0, metavar="N",
                    help="also fly seeds 0..N-1 (N >= 6) of every row and print the noise ceiling: how many "
                         "figures the model would get within the band against itself (3 seeds' mean as PX4, "
                         "the mean of as many others as --seeds has, at most N-3, as the model; N = 3 + the "
                         "number of --seeds judges the way the table does)")
    args = ap.parse_args(argv)
    try:
        params = with_params(args.param)
    except ValueError as e:
        ap.error(str(e))
    if args.noise and args.noise < 6:
        ap.error("--noise needs N >= 6 (3 seeds as PX4, 3 as the model)")
    if args.noise and args.only_readme:
        ap.error("--noise simulates: not with --only-readme")
    if min(args.seeds) < 0:
        ap.error("--seeds must be >= 0")
    for f in args.readme:
        if not f.is_file():
            ap.error(f"--readme {f}: no such file")
        if not readme_rows(f):
            ap.error(f"--readme {f}: no rows of a real-PX4 table (px4_flights.py --report's layout)")
    tables = {f: [r for r in readme_rows(f) if not args.followers or r[1] in args.followers] for f in args.readme}
    runs: dict[tuple[str, str], np.ndarray] = {}  # (plan, follower) -> the noise seeds' figures
    predicted: dict[tuple[str, str], tuple[float, float]] = {}
    per_seed: dict[tuple[str, str], np.ndarray] = {}

    def model_of(plan: str, fol: str) -> tuple[float, float]:
        key = (plan, fol)
        if key not in predicted:
            if args.noise:
                runs[key] = model_runs(plan, fol, params, seeds=tuple(range(args.noise)))
            if args.noise and max(args.seeds) < args.noise:  # the seeds are among the noise runs
                figures = runs[key][args.seeds]
            else:
                figures = model_runs(plan, fol, params, seeds=tuple(args.seeds))
            predicted[key] = tuple(float(v) for v in figures.mean(axis=0))
            per_seed[key] = figures
        return predicted[key]

    for f, rows in tables.items():
        if len(tables) > 1:
            print(f"\n{f}")
        print("| plan | follower | PX4 space / time | model space / time | model / real | README ratio |")
        print("|---|---|---|---|---|---|")
        n_in = n_readme = 0
        ratios: list[float] = []
        for plan, fol, s_px4, t_px4, _, _, rs, rt in rows:
            ms, mt = (s_px4 * rs, t_px4 * rt) if args.only_readme else model_of(plan, fol)
            qs, qt = ms / s_px4, mt / t_px4
            ratios += [qs, qt]
            n_in += (LO <= qs <= HI) + (LO <= qt <= HI)  # the ratios themselves, not as printed
            n_readme += (LO <= rs <= HI) + (LO <= rt <= HI)
            flag = "" if LO <= qs <= HI and LO <= qt <= HI else " *"
            print(f"| {plan} | {fol} | {s_px4:.3f} / {t_px4:.3f} | {ms:.3f} / {mt:.3f} | {qs:.2f} / {qt:.2f}{flag} "
                  f"| {rs:.2f} / {rt:.2f} |", flush=True)
            if args.spread and (plan, fol) in per_seed:
                lo, med, hi = np.percentile(per_seed[(plan, fol)], [0, 50, 100], axis=0)
                print(f"|   | seeds {len(per_seed[(plan, fol)])}: min / median / max | | space {lo[0]:.3f} / "
                      f"{med[0]:.3f} / {hi[0]:.3f}, time {lo[1]:.3f} / {med[1]:.3f} / {hi[1]:.3f} | | |")
        q = np.array(ratios)
        centre = (f"; median ratio {np.median(q):.3f}, median |ln ratio| {np.median(np.abs(np.log(q))):.3f}"
                  if q.size else "")
        print(f"\n{n_in} of {2 * len(rows)} figures within {LO}-{HI}x (README's column: {n_readme}){centre}")
    if runs:
        n_model = min(len(args.seeds), args.noise - 3)
        c = noise_ceiling(list(runs.values()), model_seeds=n_model)
        print(f"noise ceiling (the model against itself, {args.noise} seeds: 3 as PX4, {n_model} as the model; "
              f"200 draws): median {np.median(c):.0f} "
              f"of {2 * len(runs)}, 5-95 % {np.percentile(c, 5):.0f}-{np.percentile(c, 95):.0f}, "
              f"min {c.min()}, max {c.max()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
