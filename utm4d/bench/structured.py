"""The structured battery (issue 26): traffic the way operators fly it.

Corridors (4 lines crossing at the centre, both ways, 8-12 m/s), a delivery depot (one pad, a
departure every ~6 s, each climbing out and landing back) and mixed cruise speeds (2-18 m/s,
random legs in a 4 km box: 2000 of them make ~7 800 losing pairs), from :mod:`utm4d.structured`, at two sizes each; delta 50 m,
tau 5 s. Each sample is the default ``utm4d resolve`` (continuous, with its time budget) in a
child process, so that its peak memory is its own: losing plan pairs before and after by the
independent flown-path check (:func:`.density.flown_losses`), the closest distance left, ground
holds and airborne delays, mean deviation, seconds, peak MiB, plans over max speed and PX4's
limits, and why pairs were left (budget, pad capacity, boxed in).

The generators were developed on seeds 0-3; the battery's default seeds start at 100.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from ..deconfliction import mean_deviation, resolve_continuous
from ..kinematics import traffic_over_limits
from ..structured import corridor_traffic, depot_traffic, mixed_speed_traffic
from .common import OK, BatteryConfig, _maxrss_mib, _median, run_budgeted
from .density import flown_losses

RESOLVE_BUDGET = 45.0  # s: utm4d resolve's default --budget
CHILD_BUDGET = 150.0  # s of wall time per sample (generation, check, resolution) before it is killed


def make_traffic(kind: str, n: int, seed: int):
    """(traffic, pads) of one structured point."""
    if kind == "corridor":
        return corridor_traffic(n, seed), None
    if kind == "depot":
        tr, pad = depot_traffic(n, seed)
        return tr, [pad]
    if kind == "mixed":
        return mixed_speed_traffic(n, seed), None
    raise ValueError(f"unknown structured traffic {kind!r} (corridor, depot, mixed)")


def _task(kind: str, n: int, seed: int, delta: float, tau: float, budget: float) -> dict[str, Any]:
    traffic, pads = make_traffic(kind, n, seed)
    before, _ = flown_losses(traffic.points, traffic.offsets, delta)
    t0 = time.perf_counter()
    res = resolve_continuous(traffic, delta, tau, pads=pads, budget=budget)
    seconds = time.perf_counter() - t0
    rev = res.revised(traffic)
    left, left_d = flown_losses(rev.points, rev.offsets, delta)
    delay = res.delay if res.delay is not None else np.zeros(traffic.n_plans)
    hold = res.hold if res.hold is not None else np.zeros(traffic.n_plans)
    air = delay - hold
    over_speed, over_dyn = traffic_over_limits(rev.points, rev.offsets, rev.max_speed, reference=traffic.points)
    reasons: dict[str, int] = {}
    for u in res.unresolved:
        key = ("time budget" if "time budget" in u.reason else "pad capacity" if "pad " in u.reason
               else "boxed in" if "no push" in u.reason else "frozen" if "freeze" in u.reason else "other")
        reasons[key] = reasons.get(key, 0) + 1
    return {
        "seed": seed, "n_waypoints": int(traffic.points.shape[0]), "losing_before": int(before.shape[0]),
        "losing_after": int(left.shape[0]), "min_distance_left_m": float(left_d.min()) if left_d.size else None,
        "held_plans": int(np.count_nonzero(hold > 1e-9)), "max_hold_s": float(hold.max(initial=0.0)),
        "median_hold_s": float(np.median(hold[hold > 1e-9])) if (hold > 1e-9).any() else 0.0,
        "delayed_in_air": int(np.count_nonzero(air > 1e-9)), "max_air_delay_s": float(air.max(initial=0.0)),
        "p90_air_delay_s": float(np.percentile(air[air > 1e-9], 90)) if (air > 1e-9).any() else 0.0,
        "mean_deviation_m": mean_deviation(traffic, res), "seconds": seconds, "peak_mib": _maxrss_mib(),
        "plans_over_max_speed": int(over_speed.sum()), "plans_over_dynamic_limits": int(over_dyn.sum()),
        "unresolved_reasons": reasons, "stages": dict(res.stages or {}), "rounds": int(res.iterations),
        "pads": [r.as_dict() for r in res.pads or []],
    }


def run(cfg: BatteryConfig, progress) -> tuple[list[dict], dict]:
    out = []
    for pt in cfg.points:
        samples = []
        for r in range(cfg.repeat):
            seed = cfg.seed + r
            status, got = run_budgeted(_task, (pt["kind"], int(pt["n_uavs"]), seed, cfg.safety_distance, cfg.tau,
                                               RESOLVE_BUDGET), CHILD_BUDGET)
            if status not in (OK, "unresolved"):
                got = {"error": got} if isinstance(got, str) else {}
            samples.append({"seed": seed, "status": status, **(got or {})})
            progress.update(1)
        out.append({**pt, "samples": samples, "summary": _summarise(samples)})
    return out, {"resolve_budget_s": RESOLVE_BUDGET, "child_budget_s": CHILD_BUDGET,
                 "check": "flown_losses (independent of utm4d.monitoring)"}


def _summarise(samples: list[dict]) -> dict[str, Any]:
    done = [s for s in samples if "losing_after" in s]

    def med(k: str) -> float | None:
        return _median(s.get(k) for s in done)

    def mx(k: str) -> float | None:
        vals = [s[k] for s in done if s.get(k) is not None]
        return max(vals) if vals else None

    return {"runs": len(samples), "answered": len(done), "losing_before": med("losing_before"),
            "losing_after": med("losing_after"), "losing_after_max": mx("losing_after"),
            "left_share": _median(s["losing_after"] / max(s["losing_before"], 1) for s in done),
            "min_distance_left_m": min((s["min_distance_left_m"] for s in done if s["min_distance_left_m"] is not None),
                                       default=None),
            "max_hold_s": mx("max_hold_s"), "max_air_delay_s": mx("max_air_delay_s"),
            "mean_deviation_m": med("mean_deviation_m"), "seconds": med("seconds"), "seconds_max": mx("seconds"),
            "peak_mib_max": mx("peak_mib"), "plans_over_max_speed_max": mx("plans_over_max_speed"),
            "plans_over_dynamic_limits": med("plans_over_dynamic_limits")}


def _f(v: Any, digits: int) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def table_rows(result: dict[str, Any]) -> list[str]:
    rows = ["structured traffic, default utm4d resolve (budget "
            f"{result.get('resolve_budget_s', RESOLVE_BUDGET):g} s); losing plan pairs of the flown paths "
            "(independent check), median (max) over seeds",
            f"{'traffic':>14} {'before':>7} {'left':>11} {'share':>6} {'min m':>6} {'hold max':>8} "
            f"{'air max':>8} {'dev m':>7} {'s':>11} {'MiB':>6} {'>v':>3}"]
    for p in result["points"]:
        r = p["summary"]
        rows.append(
            f"{p['kind'] + ' ' + str(p['n_uavs']):>14} {_f(r['losing_before'], 0):>7} "
            f"{_f(r['losing_after'], 0) + ' (' + _f(r['losing_after_max'], 0) + ')':>11} "
            f"{_f(r['left_share'] * 100 if r['left_share'] is not None else None, 1) + '%':>6} "
            f"{_f(r['min_distance_left_m'], 1):>6} {_f(r['max_hold_s'], 0):>8} {_f(r['max_air_delay_s'], 0):>8} "
            f"{_f(r['mean_deviation_m'], 1):>7} {_f(r['seconds'], 2) + ' (' + _f(r['seconds_max'], 1) + ')':>11} "
            f"{_f(r['peak_mib_max'], 0):>6} {_f(r['plans_over_max_speed_max'], 0):>3}")
    return rows


def plot(result: dict[str, Any], save: Callable[[Any, str], None]) -> None:
    """(a) share of losing pairs left, (b) seconds and peak MiB, per traffic."""
    import matplotlib.pyplot as plt

    pts = result["points"]
    names = [f"{p['kind']}\n{p['n_uavs']}" for p in pts]
    share = [100 * (p["summary"]["left_share"] or 0.0) for p in pts]
    secs = [p["summary"]["seconds"] or np.nan for p in pts]
    mib = [p["summary"]["peak_mib_max"] or np.nan for p in pts]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ax[0].bar(names, share, color="tab:red")
    ax[0].set_ylabel("losing pairs left, % of before (median)")
    ax[1].bar(names, secs, color="tab:blue")
    ax[1].set_ylabel("resolve s (median)")
    twin = ax[1].twinx()
    twin.plot(names, mib, "ko-")
    twin.set_ylabel("peak MiB (max)")
    fig.suptitle("utm4d bench --battery structured")
    save(fig, "bench_structured.png")
