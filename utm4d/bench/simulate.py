"""The simulate battery (issue 27): how fast the whole traffic flies in fast time, and what it flies.

Random straight-line traffic at the paper's density (4 UAVs / km^2, cruise 10 m/s, max 20 m/s,
its random phase and climbs), every drone airborne for the whole ``horizon`` (300 s), flown by
the batch flight core (20 Hz trajectory follower, PX4-like vehicles at 100 Hz, tracks at 2 Hz), each
drone entering at its plan's start already cruising (``--entry inflight``, as ``utm4d simulate``).
The paper's box starts at the ground (z in [0, H]); flown by vehicles that have a ground, its
lowest plans would skim it, so the battery lifts every plan by FLOOR m and gives the hub that
floor (its ``min_altitude``).

Two parts:

* **speed**: wall time against simulated time (the speed-up over real time), peak memory, with
  the plans as filed and with the hub in the loop;
* **safety**: at 1x, 4x and 16x the paper's density, with nominal perturbations (take-off delay
  U(0, 10 s), wind 5 m/s with gusts, a 20 % vehicle parameter spread), the same traffic and seed
  flown under every policy (filed, resolved before take-off, hub in the loop, both): flown
  losses of separation, in all and during the plans (see :class:`utm4d.simulation.losses.FlownLosses`).

Each sample is a child process, so its peak memory is its own.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from ..hub.config import HubConfig
from ..plans import Plan, Scenario
from ..scenarios import ScenarioSpec, random_traffic
from ..simulation.hub_loop import HubInTheLoop, LinkFaults
from ..simulation.run import WITH_HUB, Perturbations, fly, policy_plans
from .common import OK, BatteryConfig, _maxrss_mib, _median, run_budgeted

HORIZON = 300.0  # s of traffic
CHILD_BUDGET = 1800.0  # s of wall time per sample
FLOOR = 20.0  # m the paper's box is lifted by (and the hub's floor)
NOMINAL = dict(takeoff_delay=10.0, wind_mps=5.0, spread=0.2)  # the nominal perturbations
ENTRY = "inflight"  # the traffic is in the air: each drone enters cruising at its plan's start (utm4d simulate's default)


def _scenario(n: int, width: float, horizon: float, seed: int, tau: float) -> Scenario:
    traffic = random_traffic(ScenarioSpec(n, width=width, horizon=horizon, tau=tau, random_phase=True,
                                          climb_fraction=0.3), seed)
    plans = []
    for k in range(traffic.n_plans):
        wp = traffic.plan_points(k).copy()
        wp[:, 2] += FLOOR
        plans.append(Plan(id=traffic.ids[k], priority=int(traffic.priority[k]), max_speed=float(traffic.max_speed[k]),
                          waypoints=wp))
    return Scenario(plans)


def _task(part: str, policy: str, n: int, width: float, horizon: float, seed: int, delta: float,
          tau: float) -> dict[str, Any]:
    scenario = _scenario(n, width, horizon, seed, tau)
    ids = [p.id for p in scenario.plans]
    vmax = np.array([p.max_speed for p in scenario.plans])
    filed = [p.waypoints for p in scenario.plans]
    flown, extra = policy_plans(policy, scenario, delta, tau)
    pert = Perturbations(seed=seed, **(NOMINAL if part == "safety" else {}))
    hub = None
    if policy in WITH_HUB:
        cfg = HubConfig(safety_distance=delta, tau=tau, min_altitude=FLOOR)
        prio = [p.priority for p in scenario.plans]
        hub = lambda fb: HubInTheLoop(flown, ids, prio, vmax, cfg, LinkFaults(seed=seed), start=fb.t)  # noqa: E731
    f = fly(flown, vmax, ids, delta, filed, policy=policy, perturbations=pert, hub=hub, entry=ENTRY)
    rep = f.report()
    lo = rep["losses"]
    out = {"wall_s": rep["wall_s"], "simulated_s": rep["simulated_s"], "speed_vs_real_time": rep["speed_vs_real_time"],
           "losses_s": rep["losses_s"], "peak_mib": _maxrss_mib(), "flight_hours": lo["flight_hours"],
           "loss_events": lo["events"], "loss_pairs": lo["pairs"], "losses_per_flight_hour": lo["per_flight_hour"],
           "min_distance_m": lo["min_distance_m"], "in_plan": lo["in_plan"], "outside_plans": lo["outside_plans"],
           "deviation_p95_m": rep["deviation_m"]["p95"], "arrival_delay_p95_s": rep["arrival_delay_s"]["p95"],
           "resolve_s": extra.get("resolve_s"), "left_unresolved": extra.get("left_unresolved"),
           "drones_finished": rep["drones_finished"], "entry": ENTRY}
    if "hub" in rep:
        h = rep["hub"]
        out.update(hub_cycles=h["cycles"], hub_cycle_p50_s=h["cycle_wall_s"]["p50"],
                   hub_cycle_max_s=h["cycle_wall_s"]["max"], revisions=h["revisions_issued"],
                   drones_revised=h["drones_revised"], revisions_per_drone_max=h["revisions_per_drone"]["max"],
                   telemetry_received=rep["link"]["telemetry_received"],
                   slot_waits=h["takeoff_slots"]["drones_waited"], never_took_off=h["takeoff_slots"]["never_took_off"])
    return out


SUMMARY_KEYS = ("wall_s", "simulated_s", "speed_vs_real_time", "peak_mib", "flight_hours", "loss_events",
                "losses_per_flight_hour", "min_distance_m", "deviation_p95_m", "arrival_delay_p95_s",
                "hub_cycle_p50_s", "hub_cycle_max_s", "revisions", "drones_revised", "drones_finished", "slot_waits",
                "never_took_off")


def run(cfg: BatteryConfig, progress) -> tuple[list[dict], dict]:
    out = []
    for pt in cfg.points:
        samples = []
        for r in range(cfg.repeat):
            seed = cfg.seed + r
            status, got = run_budgeted(_task, (pt["part"], pt["policy"], int(pt["n_uavs"]), pt["width"], pt["horizon"],
                                               seed, cfg.safety_distance, cfg.tau), CHILD_BUDGET)
            if status != OK:
                got = {"error": got} if isinstance(got, str) else {}
            samples.append({"seed": seed, "status": status, **(got or {})})
            progress.update(1)
        done = [s for s in samples if "wall_s" in s]
        summary = {k: _median(s[k] for s in done if s.get(k) is not None) for k in SUMMARY_KEYS}
        for part in ("in_plan", "outside_plans"):
            summary[f"{part}_events"] = _median(s[part]["events"] for s in done)
            summary[f"{part}_per_flight_hour"] = _median(s[part]["per_flight_hour"] for s in done)
            summary[f"{part}_min_m"] = _median(s[part]["min_distance_m"] for s in done if s[part]["min_distance_m"] is not None)
        out.append({**pt, "samples": samples, "summary": summary})
    return out, {"rate_hz": 20.0, "physics_step_s": 0.01, "sample_hz": 2.0, "floor_m": FLOOR, "entry": ENTRY,
                 "safety_perturbations": NOMINAL, "child_budget_s": CHILD_BUDGET}


def _f(v: Any, digits: int) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def table_rows(result: dict[str, Any]) -> list[str]:
    speed = [p for p in result["points"] if p["part"] == "speed"]
    safety = [p for p in result["points"] if p["part"] == "safety"]
    rows = [f"fast-time flight of random traffic at the paper's density, {HORIZON:g} s (20 Hz follower, 100 Hz "
            "vehicles), median over seeds",
            f"{'policy':>7} {'drones':>7} {'wall s':>8} {'sim s':>7} {'x real':>7} {'MiB':>6} {'cycle p50 s':>11} "
            f"{'flight h':>9} {'losses/FH':>9}"]
    for p in speed:
        r = {k: None for k in SUMMARY_KEYS} | p["summary"]
        rows.append(f"{p['policy']:>7} {p['n_uavs']:>7} {_f(r['wall_s'], 1):>8} {_f(r['simulated_s'], 0):>7} "
                    f"{_f(r['speed_vs_real_time'], 1):>7} {_f(r['peak_mib'], 0):>6} {_f(r['hub_cycle_p50_s'], 3):>11} "
                    f"{_f(r['flight_hours'], 1):>9} {_f(r['losses_per_flight_hour'], 2):>9}")
    if safety:
        rows += ["", "flown losses of separation, nominal perturbations (take-off delay <= 10 s, wind 5 m/s with gusts, "
                 "20 % vehicle spread): all, and during both drones' plans",
                 f"{'density':>7} {'policy':>12} {'events':>6} {'per FH':>7} {'min m':>6} {'in plan':>7} {'per FH':>7} "
                 f"{'min m':>6} {'revisions':>9} {'dev p95 m':>9} {'late p95 s':>10} {'wall s':>7}"]
        for p in safety:
            r = {k: None for k in (*SUMMARY_KEYS, "in_plan_events", "in_plan_per_flight_hour", "in_plan_min_m")} | p["summary"]
            rows.append(f"{p['density_multiple']:>6g}x {p['policy']:>12} {_f(r['loss_events'], 0):>6} "
                        f"{_f(r['losses_per_flight_hour'], 2):>7} {_f(r['min_distance_m'], 1):>6} "
                        f"{_f(r['in_plan_events'], 0):>7} {_f(r['in_plan_per_flight_hour'], 2):>7} "
                        f"{_f(r['in_plan_min_m'], 1):>6} {_f(r['revisions'], 0):>9} {_f(r['deviation_p95_m'], 1):>9} "
                        f"{_f(r['arrival_delay_p95_s'], 1):>10} {_f(r['wall_s'], 1):>7}")
    return rows


def plot(result: dict[str, Any], save: Callable[[Any, str], None]) -> None:
    """Speed-up over real time against the number of drones (per policy); flown losses per flight
    hour against density (per policy)."""
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4))
    for policy, style in (("filed", "o-"), ("hub", "s-")):
        pts = [p for p in result["points"] if p["part"] == "speed" and p["policy"] == policy]
        if pts:
            ax.loglog([p["n_uavs"] for p in pts], [p["summary"]["speed_vs_real_time"] or np.nan for p in pts], style,
                      label=policy)
    ax.axhline(1.0, color="grey", lw=0.8)
    ax.set_xlabel("drones")
    ax.set_ylabel("simulated s per wall s")
    ax.legend()
    ax.set_title("speed")
    for policy, style in (("filed", "o-"), ("resolved", "^-"), ("hub", "s-"), ("resolved+hub", "d-")):
        pts = [p for p in result["points"] if p["part"] == "safety" and p["policy"] == policy]
        if pts:
            bx.plot([p["density_multiple"] for p in pts], [p["summary"]["losses_per_flight_hour"] or 0.0 for p in pts],
                    style, label=f"{policy} (all)")
            bx.plot([p["density_multiple"] for p in pts], [p["summary"]["in_plan_per_flight_hour"] or 0.0 for p in pts],
                    style, alpha=0.4, label=f"{policy} (in plan)")
    bx.set_xscale("log", base=2)
    bx.set_xlabel("density, x the paper's")
    bx.set_ylabel("flown losses per flight hour")
    bx.legend(fontsize=7)
    bx.set_title("safety, nominal perturbations")
    fig.suptitle("utm4d bench --battery simulate")
    fig.tight_layout()
    save(fig, "bench_simulate.png")
