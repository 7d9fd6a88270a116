"""The simulate battery (issue 27): how fast the whole traffic flies in fast time, and what it flies.

Random straight-line traffic at the paper's density (4 UAVs / km^2, cruise 10 m/s, max 20 m/s,
its random phase and climbs), every drone airborne for the whole ``horizon`` (300 s), flown by
the batch flight core (20 Hz trajectory follower, PX4-like vehicles at 100 Hz, tracks at 2 Hz)
with its plans as filed: wall time against simulated time (the speed-up over real time), peak
memory, flight hours and the flown losses per flight hour. Each sample is a child process, so its
peak memory is its own. (The hub-in-the-loop policy is not in this battery yet.)
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from ..scenarios import ScenarioSpec, random_traffic
from .common import OK, BatteryConfig, _maxrss_mib, _median, run_budgeted

HORIZON = 300.0  # s of traffic
CHILD_BUDGET = 1800.0  # s of wall time per sample


def _task(n: int, width: float, horizon: float, seed: int, delta: float, tau: float) -> dict[str, Any]:
    from ..simulation.run import fly

    traffic = random_traffic(ScenarioSpec(n, width=width, horizon=horizon, tau=tau, random_phase=True,
                                          climb_fraction=0.3), seed)
    plans = [traffic.plan_points(k) for k in range(traffic.n_plans)]
    f = fly(plans, traffic.max_speed, list(traffic.ids), delta)
    rep = f.report()
    return {"wall_s": rep["wall_s"], "simulated_s": rep["simulated_s"], "speed_vs_real_time": rep["speed_vs_real_time"],
            "losses_s": rep["losses_s"], "peak_mib": _maxrss_mib(), "flight_hours": rep["losses"]["flight_hours"],
            "loss_events": rep["losses"]["events"], "loss_pairs": rep["losses"]["pairs"],
            "losses_per_flight_hour": rep["losses"]["per_flight_hour"], "deviation_p95_m": rep["deviation_m"]["p95"]}


def run(cfg: BatteryConfig, progress) -> tuple[list[dict], dict]:
    out = []
    for pt in cfg.points:
        samples = []
        for r in range(cfg.repeat):
            seed = cfg.seed + r
            status, got = run_budgeted(_task, (int(pt["n_uavs"]), pt["width"], pt["horizon"], seed, cfg.safety_distance,
                                               cfg.tau), CHILD_BUDGET)
            if status != OK:
                got = {"error": got} if isinstance(got, str) else {}
            samples.append({"seed": seed, "status": status, **(got or {})})
            progress.update(1)
        done = [s for s in samples if "wall_s" in s]
        summary = {k: _median(s[k] for s in done) for k in ("wall_s", "simulated_s", "speed_vs_real_time", "peak_mib",
                                                            "flight_hours", "losses_per_flight_hour", "deviation_p95_m")}
        out.append({**pt, "samples": samples, "summary": summary})
    return out, {"policy": "filed", "rate_hz": 20.0, "physics_step_s": 0.01, "sample_hz": 2.0,
                 "child_budget_s": CHILD_BUDGET}


def _f(v: Any, digits: int) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def table_rows(result: dict[str, Any]) -> list[str]:
    rows = [f"fast-time flight of random traffic at the paper's density, {HORIZON:g} s, plans as filed "
            "(20 Hz follower, 100 Hz vehicles), median over seeds",
            f"{'drones':>7} {'wall s':>8} {'sim s':>7} {'x real':>7} {'MiB':>6} {'flight h':>9} {'losses/FH':>9}"]
    for p in result["points"]:
        r = p["summary"]
        rows.append(f"{p['n_uavs']:>7} {_f(r['wall_s'], 1):>8} {_f(r['simulated_s'], 0):>7} "
                    f"{_f(r['speed_vs_real_time'], 1):>7} {_f(r['peak_mib'], 0):>6} {_f(r['flight_hours'], 1):>9} "
                    f"{_f(r['losses_per_flight_hour'], 2):>9}")
    return rows


def plot(result: dict[str, Any], save: Callable[[Any, str], None]) -> None:
    """Speed-up over real time and peak memory against the number of drones."""
    import matplotlib.pyplot as plt

    pts = result["points"]
    n = [p["n_uavs"] for p in pts]
    x = [p["summary"]["speed_vs_real_time"] or np.nan for p in pts]
    mib = [p["summary"]["peak_mib"] or np.nan for p in pts]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.loglog(n, x, "o-", color="tab:blue")
    ax.axhline(1.0, color="grey", lw=0.8)
    ax.set_xlabel("drones")
    ax.set_ylabel("simulated s per wall s")
    twin = ax.twinx()
    twin.plot(n, mib, "ks--")
    twin.set_ylabel("peak MiB")
    fig.suptitle("utm4d bench --battery simulate")
    save(fig, "bench_simulate.png")
