"""Offline tracking (paper section 4.2, Table 1, Fig. 13): fly a plan with a follower and the
PX4-like vehicle model, measure space and time errors, write CSV logs and plots.

``FlightLog`` is the common record (also built by ``utm4d fly`` from MAVSDK telemetry): arrays on
the plan's clock (s) in the plan's local ENU frame (m, m/s). ``metrics`` works on any FlightLog.

The README table of all followers on all shipped plans is made by::

    python -m utm4d.tracking --table [PLANS ...]        (default: flightplans/)
    python -m utm4d.tracking --floor PLAN ...           (what the start from rest alone costs)
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .follower import DEFAULT_FOLLOWER, FOLLOWERS
from .generator import CurveTracker, ReferenceCurve, densify
from .plans import file_mode
from .simulation.flights import ARRIVAL_TOLERANCE, PRESTART_HOLD, SETTLE_TIME, FlightBatch
from .vehicle_model import VehicleModel

CATCH_UP_TOLERANCE = 0.05  # s, "on schedule" for the end of the start-up catch-up
STARTUP_WINDOW = 2.0  # s, a start-up catch-up is a lateness that begins this soon after t0


@dataclass
class FlightLog:
    """A flight: ``t`` (N,) s on the plan's clock, ``pos``/``vel`` (N, 3) ENU m, m/s (true state in
    the simulator, the autopilot's estimate in flight), ``cmd`` (N, 3) velocity command ENU m/s."""

    t: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    cmd: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_rows(cls, rows: Sequence[Sequence[float]], **meta: Any) -> "FlightLog":
        """From rows ``t, x, y, z, vx, vy, vz, cmd_vx, cmd_vy, cmd_vz`` (the CSV layout)."""
        a = np.asarray(rows, dtype=float).reshape(-1, 10)
        return cls(a[:, 0].copy(), a[:, 1:4].copy(), a[:, 4:7].copy(), a[:, 7:10].copy(), dict(meta))

    def rows(self) -> np.ndarray:
        return np.column_stack([self.t, self.pos, self.vel, self.cmd])


def simulate(waypoints: np.ndarray, max_speed: float, follower: str = DEFAULT_FOLLOWER,
             lookahead: float | None = None, rate_hz: float = 20.0, wind_mps: float = 0.0,
             noise_m: float = 0.0, vehicle: str = "px4", seed: int = 0, settle: float = SETTLE_TIME,
             swap: tuple[float, np.ndarray] | None = None, params: Any = None,
             on_step: Any = None, hold: float = PRESTART_HOLD, **follower_kw: Any) -> FlightLog:
    """Fly ``waypoints`` (n, 4) ENU m / s offline from rest at the first waypoint: the fast-time
    flight core (:class:`utm4d.simulation.flights.FlightBatch`) with this one drone.

    The follower runs every 1/rate_hz s, on the plan clock's grid, on the vehicle's *measured*
    state (GNSS noise included); the log keeps the true state. ``vehicle``: "px4" (the
    PX4-calibrated model) or "ideal" (the velocity follows the command instantly). ``swap``: (time
    s, new waypoints) to exercise a mid-flight plan revision. ``params``: a
    ``vehicle_model.PX4Params`` (default: PX4's defaults). ``on_step``: called with the plan time
    (s) at every follower step from t0 on (progress; must be cheap). ``hold`` (s): before its
    follower starts the drone holds the first waypoint under an offboard position setpoint, as
    ``utm4d fly`` does after its arrival there (PX4 wanders while holding; 0: start exactly on it);
    a follower with a ``prestart`` then flies the last of it itself.
    """
    wp = np.asarray(waypoints, dtype=float)
    fb = FlightBatch([wp], [max_speed], follower=follower, lookahead=lookahead, rate_hz=rate_hz, params=params,
                     wind_mps=wind_mps, noise_m=noise_m, seed=seed, vehicle=vehicle, hold=hold, settle=settle,
                     log=True, **follower_kw)
    swapped = swap is None
    while not fb.finished:
        main = fb.k >= fb.k_main[0]
        if not swapped and main and fb.t >= swap[0] - 1e-9:
            fb.revise({0: swap[1]})
            swapped = True
        fb.tick()
        if on_step is not None and main:
            on_step(fb.t)
    t_log, pos, vel, cmd = fb.logs[0].arrays()
    meta = {"follower": follower, "lookahead": fb.lookahead, "rate_hz": rate_hz, "wind_mps": wind_mps,
            "noise_m": noise_m, "vehicle": vehicle, "seed": seed, "max_speed": max_speed}
    return FlightLog(t_log, pos, vel, cmd, meta)


def track_curve(log: FlightLog, curve: ReferenceCurve, window: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """Closest-point arc length s (m) and normal distance (m) of every log sample, with the same
    windowed monotone search as the followers (so self-crossing paths are measured on the right
    pass). Sequential by nature; this is post-processing, not the monitoring hot path."""
    tr = CurveTracker(curve, window=window)
    tr.anchor(log.pos[0], 0.0, min(curve.length, 3.0 * window))
    s = np.empty(log.t.shape[0])
    d = np.empty(log.t.shape[0])
    for i, p in enumerate(log.pos):
        s[i] = tr.update(p)
        d[i] = tr.distance
    return s, d


def _stats(x: np.ndarray) -> dict[str, float]:
    a = np.abs(x)
    if a.size == 0:  # None, not NaN: the JSON output must stay valid JSON
        return {k: None for k in ("min", "mean", "max", "std", "var")}
    return {"min": float(a.min()), "mean": float(a.mean()), "max": float(a.max()),
            "std": float(a.std()), "var": float(a.var())}


def metrics(log: FlightLog, waypoints: np.ndarray, *, smooth: bool = False,
            curve: ReferenceCurve | None = None) -> dict[str, Any]:
    """Table-1 statistics over the plan's duration (t0 ... last waypoint time):

    * space error: normal distance (m) to the dense reference curve;
    * time error: scheduled time of the closest reference point minus now (s; negative = behind);
    each as min/mean/max/std/var of the absolute values; plus, per waypoint, the arrival time (the
    closest point passes the waypoint; for the final one, comes within ARRIVAL_TOLERANCE m of it)
    and its error (actual - scheduled, s; positive = late), and the finish time (s).
    """
    wp = np.asarray(waypoints, dtype=float)
    c = curve if curve is not None else densify(wp, smooth=smooth)
    s, dist = track_curve(log, c)
    t = log.t
    t_sched = np.array([c.scheduled_time(si, ti) for si, ti in zip(s, t)])
    terr = t_sched - t
    inside = (t >= c.t0 - 1e-9) & (t <= c.t_end + 1e-9)
    wps = c.waypoint_s.copy()
    wps[-1] = max(wps[-1] - ARRIVAL_TOLERANCE, 0.0)
    arrivals = []
    smax = np.maximum.accumulate(s)
    for k, target in enumerate(wps):
        i = int(np.searchsorted(smax, target - 1e-9, side="left"))
        if k == 0:
            ta = float(t[0])
        elif i >= s.shape[0]:
            ta = float("nan")
        elif i == 0:
            ta = float(t[0])
        else:
            s0, s1 = smax[i - 1], smax[i]
            frac = (target - s0) / (s1 - s0) if s1 > s0 else 1.0
            ta = float(t[i - 1] + frac * (t[i] - t[i - 1]))
        sched = float(wp[k, 3])
        arrivals.append({"index": k, "scheduled": sched, "actual": ta,
                         "error": ta - sched if math.isfinite(ta) else None})
    finish = arrivals[-1]["actual"]
    # start-up catch-up: from rest the drone is behind until it first reaches the schedule; that part
    # is bounded by the vehicle's response and the speed cap, not by the follower
    behind = np.flatnonzero(inside & (terr < -CATCH_UP_TOLERANCE))
    if behind.size == 0 or t[behind[0]] > c.t0 + STARTUP_WINDOW:  # not behind right from the start
        catch_up = float(c.t0)
    else:
        later = np.flatnonzero((np.arange(t.shape[0]) > behind[0]) & (terr >= -CATCH_UP_TOLERANCE))
        catch_up = float(t[later[0]]) if later.size else None
    after = inside & (t >= catch_up) if catch_up is not None else np.zeros_like(inside)
    return {
        "space_error": _stats(dist[inside]),
        "time_error": _stats(terr[inside]),
        "catch_up_time": catch_up,
        "space_error_after_catch_up": _stats(dist[after]),
        "time_error_after_catch_up": _stats(terr[after]),
        "arrivals": arrivals,
        "finish_time": finish if math.isfinite(finish) else None,
        "scheduled_finish": float(wp[-1, 3]),
        "samples": int(inside.sum()),
        "max_speed_flown": float(np.linalg.norm(log.vel[inside], axis=1).max()) if inside.any() else None,
        "length_m": c.length,
        **{k: v for k, v in log.meta.items()},
    }


def format_metrics(m: dict[str, Any]) -> str:
    """Human-readable Table 1 plus the arrival errors and the finish time."""
    lines = [f"{'':16}{'Min':>8}{'Mean':>8}{'Max':>8}{'Std':>8}{'Var':>8}"]
    for key, label in (("space_error", "Space Error (m)"), ("time_error", "Time Error (s)")):
        st = m[key]
        lines.append(f"{label:16}" + "".join(f"{st[k]:8.3f}" for k in ("min", "mean", "max", "std", "var")))
    cu = m.get("catch_up_time")
    if cu is not None:
        st_s, st_t = m["space_error_after_catch_up"], m["time_error_after_catch_up"]
        lines.append(f"after the start-up catch-up (on schedule from t = {cu:.2f} s): space mean "
                     f"{st_s['mean']:.3f} / max {st_s['max']:.3f} m, time mean {st_t['mean']:.3f} / max "
                     f"{st_t['max']:.3f} s")
    lines.append("")
    lines.append("waypoint  scheduled (s)  arrival (s)  error (s)")
    for a in m["arrivals"]:
        act = f"{a['actual']:11.2f}" if a["error"] is not None else f"{'never':>11}"
        err = f"{a['error']:+9.2f}" if a["error"] is not None else f"{'-':>9}"
        lines.append(f"{a['index']:8d}  {a['scheduled']:13.2f}  {act}  {err}")
    fin = m["finish_time"]
    lines.append(f"finish time {fin:.2f} s (scheduled {m['scheduled_finish']:.2f} s)" if fin is not None
                 else f"finish: not reached (scheduled {m['scheduled_finish']:.2f} s)")
    return "\n".join(lines)


def write_log_csv(log: FlightLog, path: str | os.PathLike) -> None:
    """CSV ``t,x,y,z,vx,vy,vz,cmd_vx,cmd_vy,cmd_vz`` (plan clock s, ENU m, m/s), written atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, file_mode())  # as open() would (mkstemp makes 0600)
        with os.fdopen(fd, "w") as fh:
            fh.write("t,x,y,z,vx,vy,vz,cmd_vx,cmd_vy,cmd_vz\n")
            np.savetxt(fh, log.rows(), fmt="%.4f", delimiter=",")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_log_csv(path: str | os.PathLike) -> FlightLog:
    """Inverse of :func:`write_log_csv`."""
    a = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return FlightLog.from_rows(a)


def plot_flight(log: FlightLog, waypoints: np.ndarray, out_dir: str | os.PathLike, *,
                smooth: bool = False, prefix: str = "track") -> list[Path]:
    """PNGs like the paper's Fig. 13: (a) 3D path, (b) commanded and actual speed, (c) normal
    distance, (d) time difference. Returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    wp = np.asarray(waypoints, dtype=float)
    c = densify(wp, smooth=smooth)
    s, dist = track_curve(log, c)
    terr = np.array([c.scheduled_time(si, ti) for si, ti in zip(s, log.t)]) - log.t
    terr[log.t > c.t_end + 1e-9] = np.nan  # the time difference means nothing after the plan
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = []

    fig = plt.figure(figsize=(7, 5))
    ax = fig.add_subplot(projection="3d")
    ax.plot(*c.points.T, "-", lw=1, label="reference")
    ax.plot(*log.pos.T, "-", lw=1, label="flown")
    ax.scatter(*wp[:, :3].T, color="k", s=12, label="waypoints")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_zlabel("z up (m)")
    ax.legend()
    ax.set_title("(a) 3D path")
    files.append(out / f"{prefix}_path3d.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    for name, title, ylabel, series in (
        ("speed", "(b) commanded and actual speed", "speed (m/s)",
         [(np.linalg.norm(log.cmd, axis=1), "commanded"), (np.linalg.norm(log.vel, axis=1), "actual")]),
        ("distance", "(c) normal distance to the reference", "distance (m)", [(dist, "normal distance")]),
        ("time", "(d) time difference (scheduled - now; < 0 behind)", "time (s)", [(terr, "time difference")]),
    ):
        fig, ax = plt.subplots(figsize=(7, 3.2))
        for y, label in series:
            ax.plot(log.t, y, lw=1, label=label)
        ax.axvline(c.t_end, color="grey", ls=":", lw=1)
        ax.set_xlabel("t (s)")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        files.append(out / f"{prefix}_{name}.png")
        fig.savefig(files[-1], dpi=110)
        plt.close(fig)
    return files


# ---------------------------------------------------------------------------------------------- table

TABLE_CONDITIONS = (("calm", 0.0, 0.0), ("wind 3 m/s", 3.0, 0.0), ("noise 0.3 m", 0.0, 0.3),
                    ("wind 3 + noise 0.3", 3.0, 0.3))


def table(paths: Sequence[str], seed: int = 0) -> str:
    """Markdown table: every follower x every plan x (calm, wind, noise, both), PX4 model, 20 Hz.
    Each file is loaded on its own; multi-plan scenario files (hub/resolve inputs) are skipped."""
    from .plans import _expand, load_plans

    plans = []
    for path in _expand(paths):
        sc_file = load_plans([path])
        if len(sc_file.plans) == 1:
            plans.append(sc_file.plans[0])
    head = ("| plan | follower | condition | space mean (m) | space max (m) | time mean (s) "
            "| time max (s) | finish (s) / scheduled |")
    lines = [head, "|" + "---|" * 8]
    for plan in plans:
        for fol in FOLLOWERS:
            for label, wind, noise in TABLE_CONDITIONS:
                log = simulate(plan.waypoints, plan.max_speed, fol, wind_mps=wind, noise_m=noise, seed=seed)
                m = metrics(log, plan.waypoints)
                fin = f"{m['finish_time']:.2f}" if m["finish_time"] is not None else "never"
                lines.append(
                    f"| {plan.id} | {fol} | {label} | {m['space_error']['mean']:.3f} | "
                    f"{m['space_error']['max']:.3f} | {m['time_error']['mean']:.3f} | "
                    f"{m['time_error']['max']:.3f} | {fin} / {m['scheduled_finish']:.2f} |")
    return "\n".join(lines)


#: the seeds the model's prediction of a real-PX4 figure averages over (sitl/px4_flights.py
#: --report, sitl/model_table.py; 20 keep the prediction's own noise well below PX4's spread)
MODEL_SEEDS: tuple[int, ...] = tuple(range(20))


def seed_figures(waypoints: np.ndarray, max_speed: float, follower: str, seeds: Sequence[int] = MODEL_SEEDS,
                 params: Any = None) -> np.ndarray:
    """(len(seeds), 2): the space and time error means (m, s) of the model flying the plan once
    per seed (:func:`simulate`, :func:`metrics`)."""
    return np.array([(m["space_error"]["mean"], m["time_error"]["mean"])
                     for m in (metrics(simulate(waypoints, max_speed, follower, seed=s, params=params), waypoints)
                               for s in seeds)], dtype=float).reshape(-1, 2)


def predicted_figures(waypoints: np.ndarray, max_speed: float, follower: str,
                      seeds: Sequence[int] = MODEL_SEEDS, params: Any = None) -> tuple[float, float]:
    """The model's prediction of a real-PX4 cell's figures, the mean over flights of the space and
    time error means (m, s): the mean over ``seeds`` of the model's own. A mean, like PX4's: the
    per-seed figures are right-skewed on some plans (a corner met with an unlucky drift), so their
    median would predict low (until 2026-12-23 the median of seeds 0-9)."""
    s, t = seed_figures(waypoints, max_speed, follower, seeds, params).mean(axis=0)
    return float(s), float(t)


def catch_up_floor(waypoints: np.ndarray, max_speed: float, *, seed: int = 0, vehicle: str = "px4",
                   rate_hz: float = 20.0, params: Any = None,
                   command_speed: float | None = None) -> dict[str, float]:
    """How much time error the start from rest costs a follower whose setpoints are capped at
    ``command_speed`` (default ``max_speed``: the carrot's rule), a lower-bound estimate.

    From rest at the first waypoint at t0, the vehicle model is commanded ``command_speed`` along
    the curve until the drone first reaches the schedule;
    the time error is then counted as zero. Returns the catch-up time (s after t0) and the mean of
    |time error| over the plan's duration (s) that this catch-up alone contributes, to compare with
    the Table-1 time error of a real follower.
    """
    wp = np.asarray(waypoints, dtype=float)
    c = densify(wp)
    model = VehicleModel(params, position=tuple(wp[0, :3]), seed=seed, ideal=(vehicle == "ideal"))
    tracker = CurveTracker(c, window=1.5)
    tracker.anchor(model.position, 0.0, min(c.length, 4.5))
    period = 1.0 / rate_hz
    t, area = float(c.t0), 0.0
    while t < c.t_end:
        s_now = tracker.update(model.position)
        err = c.scheduled_time(s_now, t) - t
        if err >= 0.0 and t > c.t0:  # on schedule again (at t0 it is, trivially)
            break
        area += -err * period
        ahead = c.position_at_s(min(s_now + 1.5, c.length))
        d = ahead - model.position
        v_cmd = d / max(float(np.linalg.norm(d)), 1e-9) * (command_speed or max_speed)
        model.advance(period, velocity_sp=v_cmd)
        t += period
    duration = float(c.t_end - c.t0)
    return {"catch_up_time": t - float(c.t0), "time_error_mean_floor": area / duration}


def _main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m utm4d.tracking", description=__doc__.splitlines()[0])
    ap.add_argument("--table", action="store_true", help="markdown table of all followers on the plans")
    ap.add_argument("--floor", action="store_true",
                    help="time error that the catch-up from rest alone costs (max speed until on schedule)")
    ap.add_argument("plans", nargs="*", default=["flightplans"])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if not (args.table or args.floor):
        ap.error("nothing to do (use --table or --floor; single flights: utm4d track PLAN)")
    from .plans import PlanError, load_plans

    try:
        if args.floor:
            from .follower import DEFAULT_OVERDRIVE as od

            for p in load_plans(args.plans).plans:
                f = catch_up_floor(p.waypoints, p.max_speed, seed=args.seed)
                g = catch_up_floor(p.waypoints, p.max_speed, seed=args.seed, command_speed=(1 + od) * p.max_speed)
                m = metrics(simulate(p.waypoints, p.max_speed, seed=args.seed), p.waypoints)
                print(f"{p.id}: catch-up from rest with setpoints at max speed {f['catch_up_time']:.2f} s, costing a "
                      f"time-error mean of {f['time_error_mean_floor']:.3f} s over the plan; at {1 + od:.2f} x max "
                      f"speed {g['catch_up_time']:.2f} s, {g['time_error_mean_floor']:.3f} s; {DEFAULT_FOLLOWER}: "
                      f"{m['time_error']['mean']:.3f} s ({m['time_error_after_catch_up']['mean']:.3f} s after its "
                      f"catch-up at {m['catch_up_time']:.2f} s)")
        if args.table:
            print(table(args.plans, args.seed))
    except PlanError as e:
        print(f"utm4d: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(_main())
