"""The vehicle model's calibration data: what PX4 SITL measured, and the model's own values of it.

Kept apart from :mod:`utm4d.vehicle_model` (the pure model, which imports nothing of utm4d) because
checking the calibration flies followers through :mod:`utm4d.tracking`, which itself flies the
model: imports flow one way, vehicle_model <- tracking <- calibration.
``python -m utm4d.calibration`` prints the model's figures next to SITL's.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from .plans import load_plans
from .tracking import metrics, simulate
from .vehicle_model import PX4Params, VehicleModel, quiet, response_lag, step_metrics, step_response

#: PX4 SITL (SIH quad, default parameters, MAVSDK offboard velocity-NED steps) figures the default
#: model is calibrated to: name -> (low, high, what it is). Measured on the prebuilt SIH build on
#: 2026-12-15 with ``python sitl/px4_steps.py --repeat 2`` (2 runs; the ranges take both and the
#: earlier SITL runs of issue 3 where those were wider); the low-drag and lag figures are issue 3's.
SITL_FIGURES: dict[str, tuple[float, float, str]] = {
    "xy_dead_time": (0.3, 0.4, "s, horizontal 2 m/s step: first 5 % of the final value (0.31 s)"),
    "xy_t63": (0.75, 1.4, "s, to 63 % of the final value (0.78-0.88 s)"),
    "xy_t90": (1.7, 4.2, "s, to 90 % of the final value (1.97-3.02 s)"),
    "xy_overshoot": (0.0, 0.09, "fraction over the final value (0.05-0.08 with the hover wander; issue 3: none)"),
    "xy_v_at_5s": (1.6, 1.8, "m/s after 5 s of the 2 m/s command (drag creep; 1.64-1.72)"),
    "z_dead_time": (0.1, 0.25, "s, vertical +-1 m/s step (0.11 s)"),
    "z_t63": (0.25, 0.5, "s (0.26-0.37 s)"),
    "z_overshoot": (0.01, 0.15, "fraction (0.05-0.13)"),
    "lowdrag_t63": (0.7, 0.9, "s, SIH_KDV 0.2 horizontal 2 m/s step (0.8 s, issue 3)"),
    "lowdrag_t90": (1.05, 1.35, "s (1.2 s, issue 3)"),
    "lowdrag_overshoot": (0.02, 0.09, "fraction (issue 3)"),
    "xy_lag": (0.5, 0.7, "s, velocity behind a smooth random command, horizontal (issue 3)"),
    "z_lag": (0.12, 0.35, "s, same, vertical (issue 3: 0.25-0.35; today's faster z steps: less)"),
    "xy_jitter_drop": (0.15, 0.4, "m/s, 3.5 m/s east for 10 s from hover: how much slower over its last "
                       "3 s with the vertical setpoint alternating +-0.5 m/s every 50 ms (2026-12-21, "
                       "sitl/px4_cruise_steps.py, 2 runs each: 3.17 / 3.27 steady, 2.98 / 2.89 jittered)"),
}


def calibration_report(params: PX4Params | None = None) -> dict[str, float]:
    """The model's own values of :data:`SITL_FIGURES` (the vertical ones are the worse of +-1 m/s)."""
    par = params or PX4Params()
    t, v = step_response("x", 2.0, 5.0, par)
    h = step_metrics(t, v, 2.0)
    zs = [step_metrics(*step_response("z", a, 3.0, par), a) for a in (1.0, -1.0)]
    lo = step_metrics(*step_response("x", 2.0, 5.0, replace(par, SIH_KDV=0.2)), 2.0)
    return {
        "xy_dead_time": h["dead_time"], "xy_t63": h["t63"], "xy_t90": h["t90"],
        "xy_overshoot": h["overshoot"], "xy_v_at_5s": float(np.interp(5.0, t, v)),
        "z_dead_time": max(z["dead_time"] for z in zs), "z_t63": max(z["t63"] for z in zs),
        "z_overshoot": min(z["overshoot"] for z in zs),
        "lowdrag_t63": lo["t63"], "lowdrag_t90": lo["t90"], "lowdrag_overshoot": lo["overshoot"],
        "xy_lag": float(np.median([response_lag("x", 30.0, par, seed=s) for s in range(3)])),
        "z_lag": float(np.median([response_lag("z", 30.0, par, seed=s) for s in range(3)])),
        "xy_jitter_drop": jitter_cruise(par, 0.0) - jitter_cruise(par, 0.5),
    }


def jitter_cruise(params: PX4Params, jitter: float, speed: float = 3.5, duration: float = 10.0) -> float:
    """Mean east speed (m/s) over the last 3 s of ``duration`` s at ``speed`` m/s east from hover,
    the vertical setpoint alternating +-``jitter`` m/s every 50 ms (noise off): what
    ``sitl/px4_cruise_steps.py --jitter`` flies on PX4."""
    m = VehicleModel(quiet(params), position=(0.0, 0.0, 10.0), seed=0)
    n = int(round(duration / 0.05))
    v = np.empty(n)
    for k in range(n):
        m.step(0.05, velocity_sp=np.array([speed, 0.0, jitter if k % 2 else -jitter]))
        v[k] = m.velocity[0]
    return float(np.mean(v[-int(round(3.0 / 0.05)):]))


#: A plain carrot chaser on real PX4 SITL (the prebuilt SIH build, default parameters; look-ahead
#: 1.5 m, 20 Hz, linear curve), errors over the plan's duration (m, s), the mean of 3 flights each on
#: 2026-12-21, each fresh PX4 waiting 0-60 s on the ground first so the flights meet different
#: stretches of SIH's replayed sensor noise (``taskset -c 0 python sitl/px4_flights.py --followers
#: carrot --flights 3 PLAN``; single flights: space 0.101-0.116, time 0.077-0.395: one caught up slowly
#: from the hold; 2026-12-15 without the waits: 0.129 / 0.539 / 0.146 / 0.693 and 0.157 / 1.01 /
#: 0.179 / 0.738). A second check of the calibration, independent of the step figures: it commands
#: up to max speed from a hold at the first waypoint. plan file (flightplans/) -> figure -> SITL value
SITL_CARROT: dict[str, dict[str, float]] = {
    "single.yaml": {"space_mean": 0.108, "space_max": 0.479, "time_mean": 0.192, "time_max": 0.844},
    "turn_climb.yaml": {"space_mean": 0.179, "space_max": 1.212, "time_mean": 0.144, "time_max": 0.621},
}


def carrot_validation(plans_dir, params: PX4Params | None = None, seeds=(0, 1, 2)) -> dict[str, dict[str, float]]:
    """The model's values of :data:`SITL_CARROT`: the same carrot chaser flown offline on the
    model from rest at the first waypoint, median over ``seeds``."""
    out = {}
    for name in SITL_CARROT:
        p = load_plans([Path(plans_dir) / name]).plans[0]
        rows = []
        for seed in seeds:
            m = metrics(simulate(p.waypoints, p.max_speed, "carrot", lookahead=1.5, seed=seed,
                                 params=params), p.waypoints)
            rows.append([m["space_error"]["mean"], m["space_error"]["max"], m["time_error"]["mean"],
                         m["time_error"]["max"]])
        med = np.median(np.array(rows), axis=0)
        out[name] = dict(zip(("space_mean", "space_max", "time_mean", "time_max"), map(float, med)))
    return out


if __name__ == "__main__":  # python -m utm4d.calibration: model vs. PX4 SITL figures
    got = calibration_report()
    print(f"{'figure':18s} {'model':>8s}   {'PX4 SITL':>13s}")
    for key, (lo_, hi_, what) in SITL_FIGURES.items():
        ok = "ok" if lo_ <= got[key] <= hi_ else "OUT"
        print(f"{key:18s} {got[key]:8.3f}   {lo_:5.2f} .. {hi_:5.2f}  {ok:3s} {what}")
    plans_dir = Path(__file__).resolve().parents[1] / "flightplans"
    if all((plans_dir / n).is_file() for n in SITL_CARROT):
        print("\ncarrot chaser (look-ahead 1.5 m, 20 Hz), median of seeds 0-2   model   PX4 SITL")
        for name, got_c in carrot_validation(plans_dir).items():
            for key, ref in SITL_CARROT[name].items():
                print(f"{name:16s} {key:11s} {got_c[key]:8.3f}   {ref:8.3f}")
