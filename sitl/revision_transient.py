#!/usr/bin/env python3
"""The follower's transient after a hub revision, on real PX4 SITL and on the vehicle model
(issue 25 item 2): what the hub's margin must cover besides steady tracking.

    python sitl/revision_transient.py --build ../shared/px4-sitl --flights 3 --out out/transient
    python sitl/revision_transient.py --report --out out/transient

The plan: 200 m east at 4 m/s, 10 m up (max_speed 5 m/s, tau 5 s). At plan t = ``--at`` (10 s)
the drone is sent a revision made the way the hub makes one (:func:`utm4d.hub.splice_revision`
with PX4's dynamic limits): unchanged for the freeze window (2 tau), then displaced 12.5 m
(delta 10 m + margin 2 m + clearance 0.5 m) for three samples and back, of one ``--kind``:
``lateral`` (north), ``vertical`` (up) or ``delay`` (the time stage: 5 s later from the change on).

Each flight leaves OUT/<kind>_<n>.json (its figures), .csv (the flown log) and _plan.csv (the
revision). Figures, against the plan flown (the revision), from the flown log (``utm4d.tracking.track_curve``):
``steady_max_m`` / ``steady_p95_m`` over the 8 s before the change; ``peak_m`` and
``peak_time_s`` (|time error|) from the change to the plan's end; ``settle_s``, the time from
the manoeuvre's end (the knot from which the revision flies the plan's velocity again) until the
space error last exceeds max(0.3 m, 2 x steady p95); ``min_speed`` from the
change to 5 s before the end (a stop shows as ~0). The model's figure is the mean over seeds 0-19
of :func:`utm4d.tracking.simulate` with the same revision at the same time (``swap``).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from utm4d.generator import densify  # noqa: E402
from utm4d.hub import HubConfig, splice_revision  # noqa: E402
from utm4d.plans import Origin, Plan  # noqa: E402
from utm4d.tracking import FlightLog, simulate, track_curve, write_log_csv  # noqa: E402

KINDS = ("lateral", "vertical", "delay")
TAU, FREEZE, PUSH = 5.0, 10.0, 12.5  # s, s, m
SPEED, MAX_SPEED, LENGTH, ALT = 4.0, 5.0, 200.0, 10.0
MODEL_SEEDS = range(20)


def base_plan() -> np.ndarray:
    t = np.arange(0.0, LENGTH / SPEED + 1e-9, TAU)
    return np.column_stack([SPEED * t, np.zeros_like(t), np.full_like(t, ALT), t])


def revision(kind: str, at: float) -> tuple[np.ndarray, float]:
    """(the revised plan, plan s where it starts to differ) as the hub's splice makes it."""
    wp = base_plan()
    times = wp[:, 3]
    change = at + FREEZE
    moved = (times > change + 1e-9) & (times <= change + 3 * TAU + 1e-9)
    disp = np.zeros((times.shape[0], 3))
    delay = np.zeros(times.shape[0])
    if kind == "lateral":
        disp[moved, 1] = PUSH
    elif kind == "vertical":
        disp[moved, 2] = PUSH
    elif kind == "delay":
        moved = times > change + 1e-9
        delay[moved] = 5.0
    else:
        raise ValueError(f"--kind: one of {', '.join(KINDS)}")
    cfg = HubConfig(safety_distance=10.0, tau=TAU)
    out = splice_revision(wp, times, disp, moved, TAU, delay=delay, max_speed=MAX_SPEED,
                          limits=cfg.dynamic_limits(MAX_SPEED))
    return out, change


def figures(log: FlightLog, revised: np.ndarray, change: float) -> dict[str, float]:
    curve = densify(revised)
    s, dist = track_curve(log, curve)
    t = log.t
    terr = np.array([curve.scheduled_time(si, ti) for si, ti in zip(s, t)]) - t
    before = (t >= change - 8.0) & (t < change)
    after = (t >= change) & (t <= revised[-1, 3])
    steady_p95 = float(np.percentile(dist[before], 95))
    thr = max(0.3, 2.0 * steady_p95)
    # the manoeuvre ends at the knot from which the revision flies the plan's own velocity again
    v = np.diff(revised[:, :3], axis=0) / np.diff(revised[:, 3])[:, None]
    off = np.flatnonzero(np.linalg.norm(v - np.array([SPEED, 0.0, 0.0]), axis=1) > 1e-6)
    end = float(revised[off[-1] + 1, 3]) if off.size else change
    over = np.flatnonzero(after & (dist > thr))
    speed = np.linalg.norm(log.vel, axis=1)
    moving = (t >= change) & (t <= revised[-1, 3] - 5.0)
    return {"steady_max_m": float(dist[before].max()), "steady_p95_m": steady_p95,
            "peak_m": float(dist[after].max()), "peak_time_s": float(np.abs(terr[after]).max()),
            "settle_s": max(float(t[over[-1]]) - end, 0.0) if over.size else 0.0, "threshold_m": thr,
            "manoeuvre_s": end - change,
            "min_speed": float(speed[moving].min())}


def model_figures(kind: str, at: float) -> dict[str, float]:
    rev, change = revision(kind, at)
    runs = [figures(simulate(base_plan(), MAX_SPEED, swap=(at, rev), seed=s), rev, change) for s in MODEL_SEEDS]
    return {k: float(np.mean([r[k] for r in runs])) for k in runs[0]}


async def fly_px4(build: str, kind: str, at: float, n: int, out: Path | None = None) -> dict:
    from utm4d import px4sitl
    from utm4d.flight import fly

    rev, change = revision(kind, at)
    origin = Origin(lat=37.41, lon=-6.0, alt=0.0)
    plan = Plan(id=f"transient_{kind}_{n}", priority=0, max_speed=MAX_SPEED, waypoints=base_plan(), origin=origin)
    updates: asyncio.Queue = asyncio.Queue()
    sent = False

    def on_sample(sample) -> None:
        nonlocal sent
        if not sent and sample.t >= at:
            updates.put_nowait(rev)
            sent = True

    with tempfile.TemporaryDirectory(prefix="utm4d-transient-") as tmp:
        inst = await asyncio.to_thread(px4sitl.start, build, home=(37.41, -6.0, 0.0), run_root=Path(tmp))
        try:
            start = datetime.now(timezone.utc) + timedelta(seconds=40.0)
            r = await fly(plan, inst.url, start_at=start, connect_timeout_s=60.0, plan_updates=updates,
                          on_sample=on_sample, name=plan.id)
        finally:
            await asyncio.to_thread(inst.stop)
    if out is not None:  # the flown log (plan clock) and the revision, to look at afterwards
        write_log_csv(r.log, out / f"{kind}_{n}.csv")
        np.savetxt(out / f"{kind}_{n}_plan.csv", rev, delimiter=",", header="x,y,z,t", comments="")
    if r.status != "completed":
        return {"kind": kind, "flight": n, "status": r.status}
    return {"kind": kind, "flight": n, "status": r.status, **figures(r.log, rev, change)}


async def fly_all(args) -> None:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(k, n) for n in range(args.first_flight, args.first_flight + args.flights) for k in args.kinds]
    sem = asyncio.Semaphore(args.jobs)

    async def one(kind: str, n: int) -> None:
        async with sem:
            res = await fly_px4(args.build, kind, args.at, n, out)
        (out / f"{kind}_{n}.json").write_text(json.dumps(res, indent=1) + "\n")
        print(json.dumps(res), flush=True)

    async with asyncio.TaskGroup() as tg:
        for k, n in jobs:
            tg.create_task(one(k, n))


def report(args) -> str:
    rows = [json.loads(p.read_text()) for p in sorted(Path(args.out).glob("*.json"))]
    keys = ("steady_max_m", "peak_m", "peak_time_s", "settle_s", "min_speed", "manoeuvre_s")
    lines = ["| kind | flights | " + " | ".join(f"{k} PX4 (range) / model" for k in keys) + " |",
             "|---" * (len(keys) + 2) + "|"]
    for kind in KINDS:
        done = [r for r in rows if r["kind"] == kind and r["status"] == "completed"]
        if not done:
            continue
        m = model_figures(kind, args.at)
        cells = []
        for k in keys:
            v = [r[k] for r in done]
            cells.append(f"{np.mean(v):.2f} ({min(v):.2f}-{max(v):.2f}) / {m[k]:.2f}")
        lines.append(f"| {kind} | {len(done)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build", help="PX4 SITL build folder (fly; without it: --report or --model)")
    ap.add_argument("--out", default="out/transient")
    ap.add_argument("--flights", type=int, default=3)
    ap.add_argument("--first-flight", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--at", type=float, default=10.0, help="plan s the revision is sent (default 10)")
    ap.add_argument("--kinds", nargs="+", choices=KINDS, default=list(KINDS))
    ap.add_argument("--report", action="store_true", help="the table from the flights in --out, next to the model")
    ap.add_argument("--model", action="store_true", help="the model's figures only")
    args = ap.parse_args(argv)
    if args.flights < 1 or args.jobs < 1:
        ap.error("--flights and --jobs must be >= 1")
    if args.model:
        for k in args.kinds:
            print(k, json.dumps(model_figures(k, args.at)))
        return 0
    if args.report:
        print(report(args))
        return 0
    if not args.build:
        ap.error("--build DIR is needed to fly (or --report / --model)")
    asyncio.run(fly_all(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())
