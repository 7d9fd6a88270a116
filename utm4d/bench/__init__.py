"""Benchmarks (``utm4d bench``): the paper's scalability analysis (section 4.1) and beyond.

Batteries (random straight-line scenarios from :mod:`utm4d.scenarios`, structured traffic from
:mod:`utm4d.structured`), one module each:

- :mod:`.small` - ``uavs`` and ``horizon``: the paper's Figs. 11 and 12.
- :mod:`.scale` - ``scale``: the paper's density, 10^3 ... 10^5 UAVs, each point in a fresh process.
- :mod:`.density` - ``density``: 1x, 4x, 16x the paper's density; which resolver leaves losses of
  the flown paths, judged by an independent exact check.
- :mod:`.zones` - ``zones``: UAS geographical zones among the plans (10^3 UAVs x 100 zones,
  10^4 x 1000): zone detection beside pair detection, resolution with and without zones.
- :mod:`.structured` - ``structured``: corridors, a delivery depot and mixed speeds
  (:mod:`utm4d.structured`), the default resolution's losses left, delays, time and peak memory.
- :mod:`.simulate` - ``simulate``: the whole traffic flown in fast time (issue 27), its speed-up
  over real time, peak memory and flown losses per flight hour.

Every figure is a median over seeds ``seed, seed + 1, ...``; all raw samples are kept. Slow baselines
(exhaustive search, time shift) run in a child process with a wall-clock budget and are reported as
``exceeded_budget`` when they blow it; larger points are then skipped, never estimated.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from ..scenarios import ScenarioSpec, random_traffic
from . import density, scale, simulate, small, structured, zones
from .common import (
    BATTERIES,
    ERROR,
    EXCEEDED,
    OK,
    SKIPPED,
    UNRESOLVED,
    BatteryConfig,
    _count_set_diff,
    _median_budgeted,
    code_versions,
    continuous_pairs,
    detect_exhaustive,
    detect_grid,
    machine_info,
    make_config,
    plan_pairs,
    resolve_geometric,
    run_budgeted,
)

__all__ = [
    "BATTERIES", "ERROR", "EXCEEDED", "OK", "SKIPPED", "UNRESOLVED", "BatteryConfig", "format_table",
    "make_config", "plan_pairs", "run_battery", "run_budgeted", "write_plots", "_count_set_diff",
    "_median_budgeted",
]

_MODULES = {"uavs": small, "horizon": small, "scale": scale, "density": density, "zones": zones,
            "structured": structured, "simulate": simulate}


def _warm_up(cfg: BatteryConfig) -> None:
    """One untimed pass over a small scenario, so first-call costs do not land on the first point."""
    tr = random_traffic(ScenarioSpec(20, width=1000.0, height=cfg.height, tau=cfg.tau), 12345)
    detect_grid(tr.points, tr.owner, cfg.safety_distance, cfg.tau, cfg.cell)
    detect_exhaustive(tr.points, tr.owner, cfg.safety_distance, cfg.tau)
    resolve_geometric(tr, cfg.safety_distance, cfg.tau, cfg.cell)
    continuous_pairs(tr, cfg.safety_distance, cfg.tau, cfg.cell)


def run_battery(cfg: BatteryConfig, progress_bar: bool | None = None) -> dict[str, Any]:
    """Run one battery; returns the JSON-ready result (parameters, machine, points, extras).

    Progress on stderr (``progress_bar`` False: none): a tqdm bar on a terminal, else a line every
    10 s (``utm4d.progress.Bar``)."""
    from ..progress import Bar

    total = len(cfg.points) * cfg.repeat * (len(cfg.methods) if cfg.battery == "density" else 1)
    _warm_up(cfg)
    code = code_versions()
    t0 = time.perf_counter()
    with Bar(total, f"bench {cfg.battery}", "runs", disable=progress_bar is False) as bar:
        points, extra = _MODULES[cfg.battery].run(cfg, bar)
    params = asdict(cfg)
    params.pop("points")
    if cfg.battery not in ("structured", "simulate"):  # their generators set their own speeds
        params.update(speed=10.0, max_speed=20.0, cell_m=[cfg.cell] * 3)
    params.update(timing="time.perf_counter, median over seeds")
    return {
        "battery": cfg.battery,
        "params": params,
        "machine": machine_info(),
        "code": code,
        "points": points,
        **extra,
        "wall_s": time.perf_counter() - t0,
    }


def format_table(result: dict[str, Any]) -> str:
    """A readable table of the medians."""
    b = result["battery"]
    p = result["params"]
    lines = [f"utm4d bench --battery {b}: medians over {p['repeat']} seed{'' if p['repeat'] == 1 else 's'} "
             f"(delta {p['safety_distance']:g} m, tau {p['tau']:g} s, cells {p['cell']:g} m)"]
    lines += _MODULES[b].table_rows(result)
    m = result["machine"]
    lines.append(f"wall time {result['wall_s']:.1f} s; {m['cpu_count']} CPUs, numpy {m['numpy']}")
    return "\n".join(lines)


def write_plots(result: dict[str, Any], out_dir: str | os.PathLike) -> list[Path]:
    """``bench_<battery>.json`` plus the battery's PNG (Fig. 11 / 12 alike, scale, density)."""
    import json

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    b = result["battery"]
    written = []
    jpath = out / f"bench_{b}.json"
    tmp = jpath.with_name(f".{jpath.name}.tmp")
    tmp.write_text(json.dumps(result, indent=1))
    os.replace(tmp, jpath)
    written.append(jpath)

    def save(fig, name):
        path = out / name
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        written.append(path)

    _MODULES[b].plot(result, save)
    return written
