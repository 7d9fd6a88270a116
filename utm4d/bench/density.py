"""The density battery (issue 11): does a resolution leave any loss of separation of the flown paths?

``--uavs`` UAVs (default 2000) in a square sized for 1x, 4x and 16x the paper's density (4 UAVs per
km^2: 22.4, 11.2 and 5.6 km for 2000), straight lines at 10 m/s (v_max 20), T 100 s, delta 50 m,
tau 5 s, 100 m cells, random phases (start times uniform in [0, tau)) and 30 % of the plans
climbing or descending. Per seed and method: losing plan pairs before and after, judged by
:func:`flown_losses`, an exact check of the flown (linearly interpolated) paths that shares no code
with the resolvers' detectors; the minimum distance left, mean deviation, added delay, the fastest
segment relative to its plan's max_speed, seconds.

Methods: ``waypoint`` (the paper's rule, :func:`~utm4d.deconfliction.resolve_geometric`),
``timeshift`` (the paper's baseline), ``alternating`` (the continuous mode of 2026-12-13) and
``continuous`` (the default). The last two and the time shift run in a child process with a
wall-clock budget.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from ..deconfliction import (
    mean_deviation,
    resolve_alternating,
    resolve_continuous,
    resolve_geometric,
    resolve_timeshift,
)
from ..kinematics import traffic_over_limits
from ..plans import Traffic
from ..scenarios import ScenarioSpec, random_traffic
from .common import EXCEEDED, OK, BatteryConfig, _cell3, _fmt, _median, run_budgeted

# ----------------------------------------------------------------------------------------------
# The independent check of the flown paths


def _plan_boxes(points: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, 4) minimum and maximum of x, y, z, t per plan (plans non-empty)."""
    starts = offsets[:-1]
    return np.minimum.reduceat(points, starts, axis=0), np.maximum.reduceat(points, starts, axis=0)


def _candidate_plan_pairs(lo: np.ndarray, hi: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """Plan pairs (a < b) whose boxes, grown by delta in space, overlap on every axis (a sweep on x)."""
    order = np.argsort(lo[:, 0], kind="stable")
    xs = lo[order, 0]
    stop = np.searchsorted(xs, hi[order, 0] + delta, side="right")
    count = stop - np.arange(order.shape[0]) - 1
    i = np.repeat(np.arange(order.shape[0]), count)
    j = np.arange(i.shape[0]) - np.repeat(np.cumsum(count) - count, count) + i + 1
    a, b = order[i], order[j]
    grow = np.array([delta, delta, delta, 0.0])
    ok = np.all((lo[a] <= hi[b] + grow) & (lo[b] <= hi[a] + grow), axis=1)
    a, b = a[ok], b[ok]
    return np.minimum(a, b), np.maximum(a, b)


def _positions(points: np.ndarray, offsets: np.ndarray, plan: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Positions of plans ``plan`` at times ``t`` (inside each plan's span), linear interpolation."""
    out = np.empty((plan.shape[0], 3))
    pt = points[:, 3]
    n_rows = offsets[plan + 1] - offsets[plan]
    for n in np.unique(n_rows).tolist():  # plans of one length at a time: a rectangular search
        k = np.flatnonzero(n_rows == n)
        rows = offsets[plan[k]][:, None] + np.arange(n)[None, :]
        times = pt[rows]
        seg = np.clip((times <= t[k, None]).sum(axis=1) - 1, 0, n - 2)
        r0 = rows[np.arange(k.shape[0]), seg]
        t0, t1 = pt[r0], pt[r0 + 1]
        f = np.clip((t[k] - t0) / (t1 - t0), 0.0, 1.0)
        out[k] = points[r0, :3] + f[:, None] * (points[r0 + 1, :3] - points[r0, :3])
    return out


def flown_losses(points: np.ndarray, offsets: np.ndarray, delta: float, chunk: int = 200_000) -> tuple[np.ndarray, np.ndarray]:
    """Plan pairs (K, 2) whose linearly interpolated paths come closer than ``delta`` (m) at a common
    time, and their minimum distance (K,) m.

    Independent of :mod:`utm4d.monitoring`: candidate plan pairs from their bounding boxes, then for
    each pair the union of both plans' waypoint times over their common span; between two
    consecutive times both move linearly, so the closest approach there is exact.
    """
    points = np.asarray(points, dtype=float)
    offsets = np.asarray(offsets, dtype=np.int64)
    if offsets.shape[0] < 3:
        return np.empty((0, 2), dtype=np.int64), np.empty(0)
    lo, hi = _plan_boxes(points, offsets)
    ca, cb = _candidate_plan_pairs(lo, hi, delta)
    out_pairs, out_d = [], []
    n_rows = offsets[1:] - offsets[:-1]
    per = n_rows[ca] + n_rows[cb] + 2
    start = 0
    while start < ca.shape[0]:
        stop = start + max(1, int(np.searchsorted(np.cumsum(per[start:]), chunk)))
        a, b = ca[start:stop], cb[start:stop]
        t_lo = np.maximum(points[offsets[a], 3], points[offsets[b], 3])
        t_hi = np.minimum(points[offsets[a + 1] - 1, 3], points[offsets[b + 1] - 1, 3])
        live = np.flatnonzero(t_lo <= t_hi)
        a, b, t_lo, t_hi = a[live], b[live], t_lo[live], t_hi[live]
        if a.size:
            # every waypoint time of either plan inside the common span, plus its two ends
            m = n_rows[a] + n_rows[b]
            pair = np.repeat(np.arange(a.shape[0]), m)
            local = np.arange(pair.shape[0]) - np.repeat(np.cumsum(m) - m, m)
            from_a = local < n_rows[a][pair]
            row = np.where(from_a, offsets[a][pair] + local, offsets[b][pair] + local - n_rows[a][pair])
            t = np.clip(points[row, 3], t_lo[pair], t_hi[pair])
            pair = np.concatenate([pair, np.arange(a.shape[0]), np.arange(a.shape[0])])
            t = np.concatenate([t, t_lo, t_hi])
            o = np.lexsort((t, pair))
            pair, t = pair[o], t[o]
            rel = _positions(points, offsets, a[pair], t) - _positions(points, offsets, b[pair], t)
            same = pair[1:] == pair[:-1]
            r0, r1 = rel[:-1][same], rel[1:][same]
            w = r1 - r0
            ww = np.einsum("ij,ij->i", w, w)
            s = np.where(ww > 0, np.clip(-np.einsum("ij,ij->i", r0, w) / np.where(ww > 0, ww, 1.0), 0.0, 1.0), 0.0)
            closest = r0 + s[:, None] * w
            d = np.sqrt(np.einsum("ij,ij->i", closest, closest))
            best = np.full(a.shape[0], np.inf)
            np.minimum.at(best, pair[:-1][same], d)
            hit = np.flatnonzero(best < delta)
            out_pairs.append(np.stack([a[hit], b[hit]], axis=1))
            out_d.append(best[hit])
        start = stop
    if not out_pairs:
        return np.empty((0, 2), dtype=np.int64), np.empty(0)
    return np.concatenate(out_pairs).astype(np.int64), np.concatenate(out_d)


# ----------------------------------------------------------------------------------------------
# One method on one scenario


def _resolve(method: str, traffic: Traffic, delta: float, tau: float, cell: float):
    if method == "waypoint":
        return resolve_geometric(traffic, delta, tau, cell=_cell3(cell))
    if method == "timeshift":
        return resolve_timeshift(traffic, delta, tau, cell=_cell3(cell))
    if method == "alternating":
        return resolve_alternating(traffic, delta, tau, cell=_cell3(cell))
    return resolve_continuous(traffic, delta, tau, cell=_cell3(cell))


def _method_task(method: str, traffic: Traffic, delta: float, tau: float, cell: float) -> dict[str, Any]:
    """Resolve with ``method`` (timed), then judge the result on the flown paths."""
    t0 = time.perf_counter()
    res = _resolve(method, traffic, delta, tau, cell)
    seconds = time.perf_counter() - t0
    offsets = traffic.offsets if res.offsets is None else res.offsets
    pts = res.points
    pairs, dist = flown_losses(pts, offsets, delta)
    last_new = pts[offsets[1:] - 1, 3]
    last_old = traffic.points[traffic.offsets[1:] - 1, 3]
    delay = last_new - last_old
    owner = np.repeat(np.arange(traffic.n_plans), np.diff(offsets))
    same = owner[1:] == owner[:-1]
    v = np.linalg.norm(np.diff(pts[:, :3], axis=0), axis=1)[same] / np.diff(pts[:, 3])[same]
    late = delay[delay > 1e-9]
    same_rows = pts.shape == traffic.points.shape and np.array_equal(offsets, traffic.offsets)
    over_speed, over_dyn = traffic_over_limits(pts, offsets, traffic.max_speed,
                                               reference=traffic.points if same_rows else None)
    return {
        "seconds": seconds,
        "iterations": int(res.iterations),
        "left": int(pairs.shape[0]),
        "min_distance_left_m": float(dist.min()) if dist.size else None,
        "reported_left": int(np.asarray(res.remaining).reshape(-1, 2).shape[0]),
        "unresolved": len(res.unresolved),
        "mean_deviation_m": float(mean_deviation(traffic, res)),
        "delayed_plans": int(late.size),
        "mean_delay_s": float(delay.mean()),
        "mean_delay_of_delayed_s": float(late.mean()) if late.size else 0.0,
        "max_delay_s": float(late.max()) if late.size else 0.0,
        "max_speed_ratio": float((v / traffic.max_speed[owner[:-1][same]]).max()) if v.size else 0.0,
        # plans the resolution left over max_speed, or over PX4's acceleration / jerk limits where
        # the filed plan was within them (utm4d.kinematics)
        "plans_over_max_speed": int(over_speed.sum()),
        "plans_over_dynamic_limits": int(over_dyn.sum()),
    }


# ----------------------------------------------------------------------------------------------
# The battery


def run(cfg: BatteryConfig, progress) -> tuple[list[dict], dict]:
    d, tau, cell = cfg.safety_distance, cfg.tau, cfg.cell
    out = []
    for pt in cfg.points:
        spec = ScenarioSpec(int(pt["n_uavs"]), width=pt["width"], height=cfg.height, horizon=pt["horizon"], tau=tau,
                            random_phase=cfg.random_phase, climb_fraction=cfg.climb_fraction)
        samples = []
        for r in range(cfg.repeat):
            seed = cfg.seed + r
            traffic = random_traffic(spec, seed)
            before, before_d = flown_losses(traffic.points, traffic.offsets, d)
            s: dict[str, Any] = {"seed": seed, "n_waypoints": int(traffic.points.shape[0]),
                                 "losing_before": int(before.shape[0]),
                                 "min_distance_before_m": float(before_d.min()) if before_d.size else None}
            for method in cfg.methods:
                budget = cfg.timeshift_budget if method == "timeshift" else cfg.exhaustive_budget
                if method in ("waypoint", "continuous"):
                    status, got = OK, _method_task(method, traffic, d, tau, cell)
                else:
                    status, got = run_budgeted(_method_task, (method, traffic, d, tau, cell), budget)
                s[method] = {"status": status, **(got if isinstance(got, dict) else {"error": got})}
                progress.update(1)
            samples.append(s)
        out.append({**pt, "samples": samples, "summary": _summarise(samples, cfg.methods)})
    return out, {"methods": cfg.methods, "check": "flown_losses: plan bounding boxes + exact closest approach "
                 "between merged waypoint times (independent of utm4d.monitoring)"}


def _summarise(samples: list[dict], methods: list[str]) -> dict[str, Any]:
    before = [s["losing_before"] for s in samples]
    out: dict[str, Any] = {"losing_before_median": _median(before), "losing_before_min": min(before),
                           "losing_before_max": max(before)}
    for m in methods:
        done = [s[m] for s in samples if s[m]["status"] == OK]
        row: dict[str, Any] = {"runs": len(done), "exceeded": sum(s[m]["status"] == EXCEEDED for s in samples)}
        if done:
            left = [x["left"] for x in done]
            mins = [x["min_distance_left_m"] for x in done if x["min_distance_left_m"] is not None]
            row.update(
                left_median=_median(left), left_max=max(left),
                left_share_of_before=sum(left) / max(1, sum(s["losing_before"] for s in samples if s[m]["status"] == OK)),
                clear_seeds=sum(v == 0 for v in left), clear_share=sum(v == 0 for v in left) / len(left),
                min_distance_left_m=min(mins) if mins else None,
                mean_deviation_m=_median(x["mean_deviation_m"] for x in done),
                delayed_plans=_median(x["delayed_plans"] for x in done),
                mean_delay_s=_median(x["mean_delay_s"] for x in done),
                mean_delay_of_delayed_s=_median(x["mean_delay_of_delayed_s"] for x in done),
                max_delay_s=max(x["max_delay_s"] for x in done),
                max_speed_ratio=max(x["max_speed_ratio"] for x in done),
                plans_over_max_speed=max(x["plans_over_max_speed"] for x in done),
                plans_over_dynamic_limits=max(x["plans_over_dynamic_limits"] for x in done),
                seconds_median=_median(x["seconds"] for x in done),
                seconds_max=max(x["seconds"] for x in done),
                honest=all((x["reported_left"] == 0) == (x["left"] == 0) for x in done),
            )
        out[m] = row
    return out


def table_rows(result: dict[str, Any]) -> list[str]:
    p0 = result["points"][0] if result["points"] else {"n_uavs": 0}
    lines = [f"{p0['n_uavs']} UAVs, random phases, {result['params']['climb_fraction']:.0%} climbing; losing plan "
             "pairs of the flown paths (exact, independent check); 'left' median (max) over seeds",
             f"{'density':>7} {'box km':>6} {'before':>13} {'method':>11} {'left':>10} {'clear':>5} {'min m':>6} "
             f"{'dev m':>6} {'delayed':>7} {'delay s':>7} {'v/vmax':>6} {'seconds':>9} {'honest':>6}"]
    for p in result["points"]:
        sm = p["summary"]
        before = f"{_fmt(sm['losing_before_median'])} ({sm['losing_before_min']}-{sm['losing_before_max']})"
        for k, m in enumerate(result["methods"]):
            r = sm[m]
            head = f"{p['density_multiple']:>6g}x {p['width'] / 1e3:>6.1f} {before:>13}" if k == 0 else " " * 28
            if not r["runs"]:
                lines.append(f"{head} {m:>11}  exceeded its budget on every seed")
                continue
            lines.append(
                f"{head} {m:>11} {_fmt(r['left_median']):>5} ({r['left_max']:>3}) "
                f"{r['clear_seeds']:>2}/{r['runs']:<2} {_fmt(r['min_distance_left_m']):>6} "
                f"{_fmt(r['mean_deviation_m']):>6} {_fmt(r['delayed_plans']):>7} {_fmt(r['mean_delay_of_delayed_s']):>7} "
                f"{r['max_speed_ratio']:>6.3f} {_fmt(r['seconds_median'], 's'):>9} {_fmt(r['honest']):>6}"
            )
    return lines


LABELS = {"waypoint": "waypoint rule (paper)", "timeshift": "time shift (paper's baseline)",
          "alternating": "old continuous (2026-12-13)", "continuous": "continuous chain (default)"}


def plot(result: dict[str, Any], save: Callable[[Any, str], None]) -> None:
    """(a) losing plan pairs left per density and method, (b) seconds."""
    import matplotlib.pyplot as plt

    pts, methods = result["points"], result["methods"]
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.2))
    width = 0.8 / (len(methods) + 1)
    x = np.arange(len(pts))
    before = [p["summary"]["losing_before_median"] for p in pts]
    ax[0].bar(x, [b + 1 for b in before], width, label="before", color="0.7")
    for k, m in enumerate(methods):
        left = [p["summary"][m].get("left_median") for p in pts]
        ax[0].bar(x + (k + 1) * width, [(v if v is not None else 0) + 1 for v in left], width, label=LABELS.get(m, m))
        secs = [p["summary"][m].get("seconds_median") for p in pts]
        ax[1].plot([f"{p['density_multiple']:g}x" for p in pts], [s if s is not None else np.nan for s in secs],
                   "o-", label=LABELS.get(m, m))
    ax[0].set_xticks(x + width * len(methods) / 2, [f"{p['density_multiple']:g}x" for p in pts])
    ax[0].set_yscale("log")
    ax[0].set_ylabel("losing plan pairs + 1 (median over seeds)")
    ax[0].set_xlabel("density (x the paper's 4 UAVs / km^2)")
    ax[0].set_title("(a) losses of the flown paths left")
    ax[0].legend(fontsize=8)
    ax[1].set_yscale("log")
    ax[1].set_ylabel("seconds (median)")
    ax[1].set_xlabel("density")
    ax[1].set_title("(b) resolution time")
    ax[1].legend(fontsize=8)
    fig.suptitle(f"utm4d bench --battery density ({pts[0]['n_uavs'] if pts else 0} UAVs)")
    save(fig, "bench_density.png")
