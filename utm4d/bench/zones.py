"""The zones battery: UAS geographical zones at scale (issue 16).

Random straight-line plans at the paper's density (as the scale battery: random phases, 30 %
climbing) and random prohibited zones in the same box (half circles, half polygons, radius
50-400 m, from the ground to 50-150 m). Per seed, side by side in one process: the zones' ENU
index build, the exact zone detection, the exact pair detection (continuous) for scale; then the
default resolution without and with the zones, each result checked afterwards by an independent
zone detection and flown-path check (infringements and losses left, the fastest segment / its
max_speed).
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from .. import monitoring
from ..deconfliction import resolve_continuous
from ..deconfliction.zones import ZoneStage
from ..scenarios import ScenarioSpec, random_traffic
from ..zones import ZoneIndex, detect_zones
from ..zones.synthetic import random_zones
from .common import BatteryConfig, _fmt, _median

ORIGIN = (37.41, -6.0, 0.0)


def _speed_ratio(tr: Any) -> float:
    p = tr.points
    same = tr.owner[1:] == tr.owner[:-1]
    v = np.linalg.norm(np.diff(p[:, :3], axis=0), axis=1) / np.diff(p[:, 3])
    return float((v[same] / tr.max_speed[tr.owner[1:]][same]).max(initial=0.0))


def _sample(spec: ScenarioSpec, n_zones: int, seed: int, cfg: BatteryConfig) -> dict[str, Any]:
    d, tau = cfg.safety_distance, cfg.tau
    traffic = random_traffic(spec, seed)
    zones = random_zones(n_zones, spec.width, ORIGIN, seed + 7919)
    starts = np.full(traffic.n_plans, np.nan)  # every zone is permanent: no start needed
    t0 = time.perf_counter()
    index = ZoneIndex.from_zones(zones, ORIGIN)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    zd = detect_zones(traffic.points, traffic.owner, traffic.offsets, starts, index)
    zone_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    losses = monitoring.detect_continuous(traffic.points, traffic.owner, traffic.offsets, d, tau)
    pair_s = time.perf_counter() - t0
    out: dict[str, Any] = {"seed": seed, "n_waypoints": int(traffic.points.shape[0]), "build_s": build_s,
                           "zone_detect_s": zone_s, "pair_detect_s": pair_s,
                           "infringements": len(zd.infringements), "losses": len(losses),
                           "candidates": int(zd.stats["n_candidates"])}
    for name, stage in (("plain", None), ("zones", ZoneStage(index, starts, d))):
        t0 = time.perf_counter()
        res = resolve_continuous(traffic, d, tau, altitude_limits=(0.0, None), zones=stage)
        sec = time.perf_counter() - t0
        rv = res.revised(traffic)
        left_z = detect_zones(rv.points, rv.owner, rv.offsets, starts, index)
        left_l = monitoring.detect_continuous(rv.points, rv.owner, rv.offsets, d, tau)
        out[name] = {"seconds": sec, "rounds": int(res.iterations), "infringements_left": len(left_z.infringements),
                     "losses_left": len(left_l), "unresolved": len(res.unresolved),
                     "zone_unresolved": sum(1 for u in res.unresolved if u.zone),
                     # a plan that takes off or lands inside a zone is reported, never moved
                     "zone_unresolved_ends": sum(1 for u in res.unresolved if u.zone and "waypoint is inside" in u.reason),
                     "max_speed_ratio": _speed_ratio(rv), "stages": dict(res.stages or {})}
    return out


def run(cfg: BatteryConfig, progress) -> tuple[list[dict], dict]:
    _sample(ScenarioSpec(50, width=1500.0, tau=cfg.tau, random_phase=True, climb_fraction=0.3), 10, 12345, cfg)
    out = []
    for pt in cfg.points:
        spec = ScenarioSpec(int(pt["n_uavs"]), width=pt["width"], height=cfg.height, horizon=pt["horizon"], tau=cfg.tau,
                            random_phase=True, climb_fraction=0.3)
        samples = []
        for r in range(cfg.repeat):
            samples.append(_sample(spec, int(pt["n_zones"]), cfg.seed + r, cfg))
            progress.update(1)
        summary = {k: _median([s[k] for s in samples]) for k in ("build_s", "zone_detect_s", "pair_detect_s",
                                                                 "infringements", "losses")}
        for name in ("plain", "zones"):
            summary[name] = {
                "seconds_median": _median([s[name]["seconds"] for s in samples]),
                "infringements_left_max": max(s[name]["infringements_left"] for s in samples),
                "losses_left_max": max(s[name]["losses_left"] for s in samples),
                "zone_unresolved_max": max(s[name]["zone_unresolved"] for s in samples),
                "zone_unresolved_ends_max": max(s[name]["zone_unresolved_ends"] for s in samples),
                "zone_unresolved_other_max": max(s[name]["zone_unresolved"] - s[name]["zone_unresolved_ends"]
                                                 for s in samples),
                "max_speed_ratio": max(s[name]["max_speed_ratio"] for s in samples),
            }
        summary["zone_over_pair_detect"] = _median([s["zone_detect_s"] / s["pair_detect_s"] for s in samples])
        out.append({**pt, "samples": samples, "summary": summary})
    return out, {}


def table_rows(result: dict[str, Any]) -> list[str]:
    lines = ["random prohibited zones (half circles, half polygons, r 50-400 m) among random plans at the paper's "
             "density; medians over seeds, 'left': the worst seed (independent check after), 'ends': plans taking off or "
             "landing inside a zone (reported, never moved)",
             f"{'UAVs':>6} {'zones':>5} {'box km':>6} {'index':>8} {'zone det':>9} {'pair det':>9} {'ratio':>6} "
             f"{'infr':>5} {'resolve':>9} {'+zones':>9} {'infr left (ends)':>16} {'loss left':>9} {'v/vmax':>6}"]
    for p in result["points"]:
        s = s0 = p["summary"]
        z = s["zones"]
        lines.append(
            f"{p['n_uavs']:>6} {p['n_zones']:>5} {p['width'] / 1e3:>6.1f} {s['build_s'] * 1e3:>6.1f}ms "
            f"{s['zone_detect_s'] * 1e3:>7.1f}ms {s['pair_detect_s'] * 1e3:>7.1f}ms {s['zone_over_pair_detect']:>6.2f} "
            f"{_fmt(s0['infringements']):>5} {s['plain']['seconds_median']:>8.3f}s {z['seconds_median']:>8.3f}s "
            f"{str(z['infringements_left_max']) + ' (' + str(z['zone_unresolved_ends_max']) + ')':>16} "
            f"{z['losses_left_max']:>9} {z['max_speed_ratio']:>6.3f}")
    return lines


def plot(result: dict[str, Any], save: Callable[[Any, str], None]) -> None:
    """(a) detection seconds: zones vs pairs; (b) resolution seconds without / with zones."""
    import matplotlib.pyplot as plt

    pts = result["points"]
    labels = [f"{p['n_uavs']} UAVs\n{p['n_zones']} zones" for p in pts]
    x = np.arange(len(pts))
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ax[0].bar(x - 0.2, [p["summary"]["zone_detect_s"] * 1e3 for p in pts], 0.4, label="zone detection (exact)")
    ax[0].bar(x + 0.2, [p["summary"]["pair_detect_s"] * 1e3 for p in pts], 0.4, label="pair detection (continuous)")
    ax[0].set_ylabel("ms (median)")
    ax[0].set_title("detection")
    ax[1].bar(x - 0.2, [p["summary"]["plain"]["seconds_median"] for p in pts], 0.4, label="resolve, no zones")
    ax[1].bar(x + 0.2, [p["summary"]["zones"]["seconds_median"] for p in pts], 0.4, label="resolve with zones")
    ax[1].set_ylabel("s (median)")
    ax[1].set_title("resolution to nothing left")
    for a in ax:
        a.set_xticks(x, labels)
        a.legend()
        a.grid(axis="y", alpha=0.3)
    save(fig, "bench_zones.png")
