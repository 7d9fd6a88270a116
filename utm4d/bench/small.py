"""The uavs and horizon batteries (paper section 4.1, Figs. 11 and 12).

5000 x 5000 x 200 m, delta 50 m, tau 5 s, 100 m cells; ``uavs``: T 100 s, N = 10 ... 100 UAVs;
``horizon``: N = 30, T = 100 ... 1000 s. Processing time to conflict-free and mean deviation of
the paper's geometric rule vs time shift; grid vs exhaustive detection; and how the waypoint rule
compares with the exact ``continuous`` detector.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any, Callable

import numpy as np

from ..plans import Traffic
from ..scenarios import ScenarioSpec, random_traffic
from .common import (
    ERROR,
    EXCEEDED,
    OK,
    SKIPPED,
    UNRESOLVED,
    BatteryConfig,
    _count_set_diff,
    _fmt,
    _median,
    _median_budgeted,
    _ratio_median,
    _timeshift_task,
    _ts,
    continuous_pairs,
    detect_exhaustive,
    detect_grid,
    mean_deviation,
    plan_pairs,
    resolve_geometric,
    revised_owner,
    run_budgeted,
)


def _sample_small(traffic: Traffic, cfg: BatteryConfig, run_timeshift: bool, seed: int) -> dict:
    d, tau, cell = cfg.safety_distance, cfg.tau, cfg.cell
    s: dict[str, Any] = {"seed": seed, "n_waypoints": int(traffic.points.shape[0])}
    t0 = time.perf_counter()
    grid = detect_grid(traffic.points, traffic.owner, d, tau, cell)
    s["grid_detect_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ex = detect_exhaustive(traffic.points, traffic.owner, d, tau)
    s["exhaustive_detect_s"] = time.perf_counter() - t0
    s["conflicts"] = int(len(grid))
    s["exhaustive_conflicts"] = int(len(ex))
    s["detectors_agree"] = bool(np.array_equal(grid, ex))
    s["conflicting_plan_pairs"] = int(len(plan_pairs(grid, traffic.owner)))

    t0 = time.perf_counter()
    res = resolve_geometric(traffic, d, tau, cell)
    s["geometric_s"] = time.perf_counter() - t0
    s["geometric_iterations"] = int(res.iterations)
    s["geometric_remaining"] = int(len(detect_exhaustive(res.points, revised_owner(traffic, res), d, tau)))  # oracle
    s["geometric_unresolved"] = len(res.unresolved)
    s["geometric_mean_deviation_m"] = mean_deviation(traffic, res)

    if run_timeshift:
        status, out = run_budgeted(_timeshift_task, (traffic, d, tau, cell), cfg.timeshift_budget)
    else:
        status, out = SKIPPED, None
    s["timeshift_status"] = status
    s["timeshift_s"] = out["seconds"] if status in (OK, UNRESOLVED) else None
    if status in (OK, UNRESOLVED):
        s["timeshift_iterations"] = out["iterations"]
        s["timeshift_remaining"] = out["remaining"]
        s["timeshift_unresolved"] = out["unresolved"]
        s["timeshift_mean_deviation_m"] = out["mean_deviation_m"]
    elif status == ERROR:
        s["timeshift_error"] = out
    return s


def _separation_sample(traffic: Traffic, cfg: BatteryConfig) -> dict:
    """Waypoint rule vs exact continuous separation on one scenario (counts of plan pairs)."""
    d, tau, cell = cfg.safety_distance, cfg.tau, cfg.cell
    wp = plan_pairs(detect_grid(traffic.points, traffic.owner, d, tau, cell), traffic.owner)
    cont = continuous_pairs(traffic, d, tau, cell)
    return {
        "waypoint_pairs": int(len(wp)),
        "continuous_pairs": int(len(cont)),
        "missed": _count_set_diff(cont, wp),  # real losses of separation the waypoint rule misses
        "false_alarms": _count_set_diff(wp, cont),  # waypoint conflicts never closer than delta
    }


def run(cfg: BatteryConfig, progress) -> tuple[list[dict], dict]:
    points_out = []
    timeshift_ok = True
    separation: dict[str, list[dict]] = {"aligned": [], "random_phase": []}
    separation_error = None
    for pt in cfg.points:
        spec = ScenarioSpec(int(pt["n_uavs"]), width=pt["width"], height=cfg.height, horizon=pt["horizon"], tau=cfg.tau)
        samples = []
        for r in range(cfg.repeat):
            seed = cfg.seed + r
            traffic = random_traffic(spec, seed)
            exceeded_here = sum(s["timeshift_status"] == EXCEEDED for s in samples)
            run_ts = timeshift_ok and exceeded_here * 2 <= cfg.repeat  # stop once the median is lost
            s = _sample_small(traffic, cfg, run_ts, seed)
            if cfg.battery == "uavs" and separation_error is None:
                for name, sp in (("aligned", spec), ("random_phase", replace(spec, random_phase=True))):
                    tr = traffic if name == "aligned" else random_traffic(sp, seed)
                    try:
                        separation[name].append({"n_uavs": spec.n_uavs, "seed": seed, **_separation_sample(tr, cfg)})
                    except (AttributeError, ImportError, NotImplementedError) as e:
                        separation_error = f"continuous detector unavailable: {type(e).__name__}: {e}"
            samples.append(s)
            progress.update(1)
        med = _summarise_small(samples, cfg)
        if med.get("timeshift_status") == EXCEEDED:
            timeshift_ok = False  # larger points are skipped, not estimated
        points_out.append({**pt, "median": med, "mean": _means_small(samples), "samples": samples})
    extra: dict[str, Any] = {}
    if cfg.battery == "uavs":
        extra["waypoint_vs_continuous"] = _summarise_separation(separation, separation_error, cfg)
    return points_out, extra


def _summarise_small(samples: list[dict], cfg: BatteryConfig) -> dict:
    keys = [
        "grid_detect_s",
        "exhaustive_detect_s",
        "conflicts",
        "conflicting_plan_pairs",
        "geometric_s",
        "geometric_iterations",
        "geometric_remaining",
        "geometric_mean_deviation_m",
    ]
    med: dict[str, Any] = {k: _median(s.get(k) for s in samples) for k in keys}
    med["geometric_remaining_max"] = max(s["geometric_remaining"] for s in samples)
    med["detectors_agree"] = all(s["detectors_agree"] for s in samples)
    med.update(_median_budgeted(samples, "timeshift", cfg.timeshift_budget))
    ok = [s for s in samples if s["timeshift_status"] == OK]
    med["timeshift_mean_deviation_m"] = _median(s["timeshift_mean_deviation_m"] for s in ok)
    done = [s for s in samples if s["timeshift_status"] in (OK, UNRESOLVED)]
    med["timeshift_remaining_max"] = max((s["timeshift_remaining"] for s in done), default=None)
    med["speedup_grid_over_exhaustive"] = _ratio_median(samples, "exhaustive_detect_s", "grid_detect_s")
    med["timeshift_ok_runs"] = len(ok)  # deviation above is over these conflict-free runs only
    # a speedup only where the median time shift run reached conflict-free
    med["speedup_geometric_over_timeshift"] = (
        _ratio_median(ok, "timeshift_s", "geometric_s") if med["timeshift_status"] == OK else None
    )
    return med


def _means_small(samples: list[dict]) -> dict:
    """Means over seeds (the paper's Figs. 11/12 plot means); time shift only if every run succeeded."""
    keys = ["grid_detect_s", "exhaustive_detect_s", "conflicts", "geometric_s", "geometric_mean_deviation_m"]
    out: dict[str, Any] = {k: float(np.mean([s[k] for s in samples])) for k in keys}
    all_ok = all(s["timeshift_status"] == OK for s in samples)
    for k in ("timeshift_s", "timeshift_mean_deviation_m"):
        out[k] = float(np.mean([s[k] for s in samples])) if all_ok else None
    return out


def _summarise_separation(sep: dict[str, list[dict]], error: str | None, cfg: BatteryConfig) -> dict:
    out: dict[str, Any] = {
        "what": (
            "plan pairs: 'missed' = pairs whose linearly interpolated plans come closer than "
            "safety_distance but have no waypoint conflict; 'false_alarms' = waypoint conflicts whose "
            "plans never come closer than safety_distance"
        ),
        "safety_distance": cfg.safety_distance,
        "tau": cfg.tau,
    }
    if error is not None:
        out["error"] = error
        return out
    for name, rows in sep.items():
        tot = {k: int(sum(r[k] for r in rows)) for k in ("waypoint_pairs", "continuous_pairs", "missed", "false_alarms")}
        tot["scenarios"] = len(rows)
        tot["missed_fraction_of_continuous"] = tot["missed"] / tot["continuous_pairs"] if tot["continuous_pairs"] else None
        tot["false_alarm_fraction_of_waypoint"] = (
            tot["false_alarms"] / tot["waypoint_pairs"] if tot["waypoint_pairs"] else None
        )
        out[name] = {"totals": tot, "samples": rows}
    return out


def table_rows(result: dict[str, Any]) -> list[str]:
    """Rows of the uavs / horizon table."""
    lines = []
    hdr = f"{'N':>5} {'T s':>5} {'wps':>6} {'confl':>6} {'grid':>9} {'exhaust':>9} {'agree':>5} " \
          f"{'ex/grid':>7} {'geometric':>10} {'it':>3} {'left':>4} {'dev m':>6} {'timeshift':>10} {'dev m':>6} {'ts/geo':>7}"
    lines.append(hdr)
    for p in result["points"]:
        m = p["median"]
        s0 = p["samples"][0]
        lines.append(
            f"{p['n_uavs']:>5} {p['horizon']:>5g} {s0['n_waypoints']:>6} {_fmt(m['conflicts']):>6} "
            f"{_fmt(m['grid_detect_s'], 's'):>9} {_fmt(m['exhaustive_detect_s'], 's'):>9} "
            f"{_fmt(m['detectors_agree']):>5} {_fmt(m['speedup_grid_over_exhaustive']):>7} "
            f"{_fmt(m['geometric_s'], 's'):>10} "
            f"{_fmt(m['geometric_iterations']):>3} {m['geometric_remaining_max']:>4} "
            f"{_fmt(m['geometric_mean_deviation_m']):>6} {_ts(m):>10} "
            f"{_fmt(m['timeshift_mean_deviation_m'] if m['timeshift_status'] == OK else None):>6} "
            f"{_fmt(m['speedup_geometric_over_timeshift']):>7}"
        )
    sep = result.get("waypoint_vs_continuous")
    if sep:
        lines.append("waypoint rule vs continuous (exact CPA) separation, plan pairs summed over all scenarios:")
        if "error" in sep:
            lines.append(f"  {sep['error']}")
        for name in ("aligned", "random_phase"):
            if name in sep:
                t = sep[name]["totals"]
                lines.append(
                    f"  {name:>12}: waypoint {t['waypoint_pairs']}, continuous {t['continuous_pairs']}, "
                    f"missed {t['missed']} ({_fmt(t['missed_fraction_of_continuous'])}), "
                    f"false alarms {t['false_alarms']} ({_fmt(t['false_alarm_fraction_of_waypoint'])})"
                )
    return lines


def plot(result: dict[str, Any], save: Callable[[Any, str], None]) -> None:
    """Fig. 11 / 12 alike: time to conflict-free and mean deviation."""
    import matplotlib.pyplot as plt

    b = result["battery"]
    pts = result["points"]
    xkey, xlabel = ("n_uavs", "number of UAVs") if b == "uavs" else ("horizon", "time horizon T (s)")
    x = [p[xkey] for p in pts]
    med = [p["median"] for p in pts]
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    series = [
        ("geometric_s", "geometric (proposed)", "o-"),
        ("timeshift_s", "time shift", "s-"),
        ("grid_detect_s", "grid detection only", "^--"),
        ("exhaustive_detect_s", "exhaustive detection only", "v--"),
    ]
    for key, label, style in series:
        xs = [xi for xi, m in zip(x, med) if m.get(key)]
        ys = [m[key] for m in med if m.get(key)]
        if ys:
            ax[0].plot(xs, ys, style, label=label)
    over = [(xi, m["timeshift_s_lower_bound"]) for xi, m in zip(x, med) if m.get("timeshift_status") == EXCEEDED]
    if over:
        ax[0].plot(*zip(*over), "r^", label="time shift > budget")
    ax[0].set_yscale("log")
    ax[0].set_xlabel(xlabel)
    ax[0].set_ylabel("processing time (s)")
    ax[0].set_title("(a) median time to conflict-free")
    ax[0].legend(fontsize=8)
    means = [p["mean"] for p in pts]
    for key, label, style in (
        ("geometric_mean_deviation_m", "geometric (proposed)", "o-"),
        ("timeshift_mean_deviation_m", "time shift", "s-"),
    ):
        xy = [(xi, m[key]) for xi, m in zip(x, means) if m.get(key)]  # log axis: zeros left out
        if xy:
            ax[1].plot(*zip(*xy), style, label=label)
    ax[1].set_yscale("log")
    ax[1].set_xlabel(xlabel)
    ax[1].set_ylabel("mean deviation per waypoint (m)")
    ax[1].set_title("(b) mean deviation (mean over seeds)")
    ax[1].legend(fontsize=8)
    fig.suptitle(f"utm4d bench --battery {b} (paper Fig. {11 if b == 'uavs' else 12})")
    save(fig, f"bench_{b}.png")
