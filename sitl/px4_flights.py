#!/usr/bin/env python3
"""Fly plans on real PX4 SITL SIH instances, several flights per plan and follower, and compare
with the offline model (``utm4d track``): the README's real-PX4 figures are made by this.

    python sitl/px4_flights.py --build ../shared/px4-sitl --flights 3 --out out/px4 \\
        flightplans/single.yaml flightplans/turn_climb.yaml --followers trajectory carrot
    python sitl/px4_flights.py --report --out out/px4          # the tables from the flights kept

Each flight: a fresh PX4 instance at the plan's home (``utm4d.px4sitl``), ``utm4d fly PLAN --json
--log`` on it, the instance stopped; ``--jobs`` flights at once (default 2: the machine has 2
cores; PX4 SIH runs in real time, not in lockstep: a loaded machine, or one where PX4 gets no
real-time priority, starves its simulator and spoils the flight rather than slowing it).
Results: OUT/<plan>_<follower>_<n>.json (``fly --json``) and .csv (the flown log), with ``--ulg``
also PX4's own .ulg. ``--report``:
per plan and follower the mean over the flights with the spread (min-max), the model's figure
(``utm4d track``, mean over ``--model-seeds``, default 0-19) and the ratio model / real PX4.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import math
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from utm4d import px4sitl  # noqa: E402
from utm4d.follower import FOLLOWERS  # noqa: E402
from utm4d.mock_vehicle import DEFAULT_HOME, plan_home  # noqa: E402
from utm4d.plans import load_plans  # noqa: E402
from utm4d.tracking import MODEL_SEEDS, predicted_figures  # noqa: E402


GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0  # 0.618...


def boot_wait(plan: str, follower: str, k: int, span: tuple[float, float]) -> float:
    """Seconds to leave a fresh PX4 on the ground before flight ``k`` of ``plan`` / ``follower``:
    ``span``'s start plus its length times frac(u + k * 0.618...), u uniform and seeded by the plan
    and follower (the same flight waits the same): a golden-ratio sequence, so that a cell's flights
    are spread over the span (any two of 3 flights at least 0.236 of it apart, of 4 at least 0.146;
    3 independent uniform draws over 60 s put two within 4 s of each other in about 1 cell of 4).

    Why: PX4's SIH draws all its sensor noise from C's ``rand()``, never seeded, so every boot
    replays the same noise sequence, and the EKF's velocity-estimate drift it causes is the same
    function of the time since boot in every flight (``python sitl/sih_noise.py`` on the logs).
    Flights that start the same time after boot all meet the same drift: not independent samples.
    A random wait makes each flight meet a different stretch of it."""
    lo, hi = span
    u = random.Random(f"{plan}/{follower}").random()
    return lo + (hi - lo) * ((u + k * GOLDEN) % 1.0) if hi > lo else float(lo)


def fly_once(build: str, plan_file: Path, follower: str, out: Path, options: list[str] = (),
             ulg: bool = False, wait_s: float = 0.0) -> dict:
    plan = load_plans([plan_file]).plans[0]
    with tempfile.TemporaryDirectory(prefix="utm4d-px4-flight-") as tmp:
        inst = _start(build, plan_home(plan, DEFAULT_HOME), Path(tmp), logger=ulg)
        booted = time.monotonic()
        try:
            time.sleep(wait_s)
            launched = time.monotonic() - booted
            r = subprocess.run([sys.executable, "-m", "utm4d.cli", "fly", str(plan_file), "--connect", inst.url,
                                "--follower", follower, "--json", "--log", str(out.with_suffix(".csv")),
                                "--connect-timeout", "60", "--log-level", "warning",
                                *(a for o in options for a in ("--follower-option", o))],
                               cwd=ROOT, capture_output=True, text=True, timeout=400,
                               env={**os.environ, "PYTHONPATH": str(ROOT)})
        finally:
            inst.stop()
            logs = inst.ulogs() if ulg else []
            if logs:  # PX4's own log (estimate and SIH truth), kept as OUT/<flight>.ulg
                shutil.copyfile(logs[-1], out.with_suffix(".ulg"))
    if r.returncode != 0 or not r.stdout.strip():
        raise RuntimeError(f"{out.name}: fly exited {r.returncode}: {r.stderr[-500:]}")
    doc = json.loads(r.stdout)
    doc["px4_boot_wait_s"] = wait_s  # s on the ground after PX4's start, before `fly` was launched
    doc["px4_started_to_fly_s"] = launched
    out.with_suffix(".json").write_text(json.dumps(doc) + "\n")
    return doc


def _start(build: str, home, run_root: Path, logger: bool = False):
    deadline = time.monotonic() + 600
    while True:
        try:
            return px4sitl.start(build, home=home, run_root=run_root, logger=logger)
        except px4sitl.Px4Error as e:
            if "all in use" not in str(e) or time.monotonic() > deadline:
                raise
            time.sleep(2.0)


def report(out: Path, plans_dir: Path, model_seeds=MODEL_SEEDS) -> str:
    groups: dict[tuple[str, str], list[dict]] = {}
    for f in sorted(out.glob("*.json")):
        doc = json.loads(f.read_text())
        if doc.get("status") != "completed":
            continue
        plan, follower = doc.get("plan"), doc.get("follower")
        groups.setdefault((plan, follower), []).append(doc)
    lines = ["| plan | follower | flights | real PX4 space mean (m) | real PX4 time mean (s) | max speed flown (m/s) "
             "| model space / time | model / real |", "|---|---|---|---|---|---|---|---|"]
    for (plan, follower), docs in sorted(groups.items()):
        s = np.array([d["space_error"]["mean"] for d in docs])
        t = np.array([d["time_error"]["mean"] for d in docs])
        vmax = max(d.get("max_speed_flown") or float("nan") for d in docs)
        pf = next((d / f"{plan}.yaml" for d in (plans_dir, ROOT / "sitl" / "heldout") if (d / f"{plan}.yaml").is_file()),
                  None)
        if pf is not None:
            plan_doc = load_plans([pf]).plans[0]
            ms, mt = predicted_figures(plan_doc.waypoints, plan_doc.max_speed, follower, model_seeds)
            model = f"{ms:.3f} / {mt:.3f}"
            ratio = f"{ms / s.mean():.2f} / {mt / t.mean():.2f}"
        else:
            model = ratio = "-"
        lines.append(f"| {plan} | {follower} | {len(docs)} | {s.mean():.3f} ({s.min():.3f}-{s.max():.3f}) | "
                     f"{t.mean():.3f} ({t.min():.3f}-{t.max():.3f}) | {vmax:.2f} | {model} | {ratio} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("plans", nargs="*", type=Path)
    ap.add_argument("--build", default=os.environ.get("UTM4D_PX4_SITL"), help="PX4 SITL build folder")
    ap.add_argument("--followers", nargs="+", default=list(FOLLOWERS), choices=FOLLOWERS)
    ap.add_argument("--flights", type=int, default=3, help="flights per plan and follower (default 3)")
    ap.add_argument("--first-flight", type=int, default=0, metavar="K",
                    help="number the flights K..K+FLIGHTS-1 (default 0); flight k waits the k-th boot wait of its "
                         "cell's sequence, so flights 0-2 replay the noise stretches of earlier flights 0-2 and "
                         "K=3 flies new ones")
    ap.add_argument("--jobs", type=int, default=2, help="flights at once (default 2)")
    ap.add_argument("--out", type=Path, default=Path("out/px4"))
    ap.add_argument("--follower-option", action="append", default=[], metavar="NAME=VALUE",
                    help="passed to every `utm4d fly` (one --out folder per setting)")
    ap.add_argument("--ulg", action="store_true",
                    help="PX4's .ulg logger on, each flight's log kept as OUT/<plan>_<follower>_<n>.ulg "
                         "(~8 MB per 30 s; for sitl/ulog_estimate.py, sitl/accel_error.py)")
    ap.add_argument("--boot-wait", nargs=2, type=float, default=(0.0, 60.0), metavar=("MIN", "MAX"),
                    help="s on the ground after PX4's start before each flight, spread over [MIN, MAX] by a seeded "
                         "golden-ratio sequence per plan and follower (default 0 60: SIH replays the same sensor "
                         "noise on every boot, so flights must not all start the same time after it; 0 0: none)")
    ap.add_argument("--report", action="store_true", help="print the tables from OUT's flights")
    ap.add_argument("--plans-dir", type=Path, default=ROOT / "flightplans", help="where --report finds the plans")
    ap.add_argument("--model-seeds", type=int, nargs="+", default=list(MODEL_SEEDS), metavar="SEED",
                    help="--report's model column: the mean over these seeds (default 0-19)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.plans:
        if not args.build:
            ap.error("--build (or env UTM4D_PX4_SITL) is required to fly")
        px4sitl.usable_build(args.build)
        if args.first_flight < 0 or args.flights < 1:
            ap.error("--first-flight must be >= 0 and --flights >= 1")
        jobs = [(p, f, k) for k in range(args.first_flight, args.first_flight + args.flights)
                for p in args.plans for f in args.followers]
        with concurrent.futures.ThreadPoolExecutor(args.jobs) as pool:
            futs = {pool.submit(fly_once, args.build, p, f, args.out / f"{p.stem}_{f}_{k}", args.follower_option,
                                args.ulg, boot_wait(p.stem, f, k, tuple(args.boot_wait))): (p, f, k)
                    for p, f, k in jobs if not (args.out / f"{p.stem}_{f}_{k}.json").exists()}
            for fut in concurrent.futures.as_completed(futs):
                p, f, k = futs[fut]
                try:
                    d = fut.result()
                    print(f"{p.stem} {f} #{k}: {d['status']}, space {d['space_error']['mean']:.3f} m, "
                          f"time {d['time_error']['mean']:.3f} s", flush=True)
                except Exception as e:  # one failed flight does not stop the others
                    print(f"{p.stem} {f} #{k}: FAILED: {e}", flush=True)
    if args.report or not args.plans:
        if min(args.model_seeds) < 0:
            ap.error("--model-seeds must be >= 0")
        print(report(args.out, args.plans_dir, tuple(args.model_seeds)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
