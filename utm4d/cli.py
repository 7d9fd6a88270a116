"""The ``utm4d`` command line: one ``cmd_<name>(args) -> int`` per subcommand.

Exit codes: 0 ok, 1 failure at run time, 2 bad input (one line on stderr naming file, plan, field,
index; also for bad options), 3 vehicle not found / not armable in time, 130 interrupted (Ctrl-C),
141 stdout closed early (``utm4d detect ... | head``: quiet, as for any Unix tool killed by SIGPIPE).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .kinematics import traffic_over_limits
from .plans import PlanError, Scenario, load_plans

EXIT_OK, EXIT_FAIL, EXIT_BAD_INPUT, EXIT_NO_VEHICLE = 0, 1, 2, 3
EXIT_INTERRUPTED, EXIT_BROKEN_PIPE = 130, 141  # 128 + SIGINT, 128 + SIGPIPE
DEFAULT_DELTA = 50.0  # m, the paper's scalability analysis
DEFAULT_TAU = 5.0  # s
TRACK_PROGRESS_DELAY = 3.0  # s: `track` shows progress only for runs longer than this
MAVSDK_SCHEMES = ("udpin", "udpout", "udp", "tcpin", "tcpout", "tcp", "serial")


class UsageError(Exception):
    """Bad option value: reported as one line, exit code 2."""


def fail(message: str, code: int = EXIT_BAD_INPUT) -> int:
    print(f"utm4d: error: {message}", file=sys.stderr)
    return code


def load(paths: Sequence[str]) -> Scenario:
    return load_plans(paths)


def print_json(obj: Any) -> None:
    json.dump(obj, sys.stdout, separators=(",", ":"))
    sys.stdout.write("\n")


def _number(kind: str, *, minimum: float | None = 0.0, strict: bool = True) -> Callable[[str], float]:
    """An argparse ``type``: a finite float (``nan`` / ``inf`` refused), ``> minimum`` (strict) or ``>=``."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}") from None
        if not math.isfinite(v) or (minimum is not None and (v <= minimum if strict else v < minimum)):
            raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}")
        return v

    parse.__name__ = kind
    return parse


POSITIVE_M = _number("a positive number of metres")
POSITIVE_S = _number("a positive number of seconds")
POSITIVE = _number("a positive number")
NONNEGATIVE = _number("a number >= 0", strict=False)


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return v


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit 2): ``utm4d: error: utm4d detect: argument --tau: ...``."""

    def error(self, message: str) -> Any:  # type: ignore[override]
        self.exit(EXIT_BAD_INPUT, f"utm4d: error: {self.prog}: {message} (see {self.prog} --help)\n")


def parse_cell(text: str | None) -> tuple[float, float, float] | None:
    """``--cell 100`` or ``--cell DX,DY,DZ`` (m)."""
    if text is None:
        return None
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise UsageError(f"--cell: expected a number or DX,DY,DZ, got {text!r}") from None
    if len(vals) == 1:
        vals *= 3
    if len(vals) != 3:
        raise UsageError(f"--cell: expected 1 or 3 values, got {len(vals)}")
    if not all(math.isfinite(v) and v > 0 for v in vals):
        raise UsageError(f"--cell: expected positive numbers of metres, got {text!r}")
    return (vals[0], vals[1], vals[2])


def parse_origin(text: str | None) -> Any:
    """``--origin LAT,LON[,ALT]`` (WGS-84 degrees, metres) as a :class:`utm4d.plans.Origin`."""
    if text is None:
        return None
    from .plans import Origin

    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) not in (2, 3) or not all(math.isfinite(v) for v in vals) \
            or not (-90 <= vals[0] <= 90 and -180 <= vals[1] <= 180):
        raise UsageError(f"--origin: expected LAT,LON[,ALT] (degrees, metres), got {text!r}")
    return Origin(lat=vals[0], lon=vals[1], alt=vals[2] if len(vals) == 3 else 0.0)


def parse_instant(text: str | None, option: str) -> Any:
    """An ISO 8601 instant (``Z`` or an offset; naive = UTC) as an aware datetime."""
    if text is None:
        return None
    from datetime import datetime, timezone

    try:
        dt = datetime.fromisoformat(text.strip().replace("Z", "+00:00"))
    except ValueError:
        raise UsageError(f"{option}: expected an ISO time such as 2026-12-15T10:00:00Z, got {text!r}") from None
    return dt if dt.tzinfo is not None else dt.replace(tzinfo=timezone.utc)


def monitoring_params(args: argparse.Namespace, scenario: Scenario) -> tuple[float, float, Any]:
    """safety_distance (m), tau (s), cell: command line first, then the scenario's params, then defaults."""
    p = scenario.params
    delta = args.delta if args.delta is not None else (p.delta or DEFAULT_DELTA)
    tau = args.tau if args.tau is not None else (p.tau or DEFAULT_TAU)
    cell = parse_cell(args.cell) if args.cell is not None else p.cell
    if isinstance(cell, (int, float)):
        cell = (float(cell),) * 3
    elif isinstance(cell, list):
        cell = parse_cell(",".join(map(str, cell)))
    for name, v, unit in (("--delta", delta, "metres"), ("--tau", tau, "seconds")):
        if not (math.isfinite(v) and v > 0):
            raise UsageError(f"{name}: expected a positive number of {unit}, got {v!r}")
    return float(delta), float(tau), cell


PLANS_HELP = ("plan files (.yaml, .yml, .json: one plan, or a scenario with plans: [...]) or directories "
              "of them; all given are one airspace, so ids must be unique")
PLAN_HELP = "one plan file (.yaml, .yml or .json) holding one plan"


def _add_monitoring_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("plans", nargs="+", metavar="PLANS", help=PLANS_HELP)
    p.add_argument("--delta", type=POSITIVE_M, default=None,
                   help=f"safety distance, m (default: the scenario's params.delta, else {DEFAULT_DELTA:g})")
    p.add_argument("--tau", type=POSITIVE_S, default=None,
                   help=f"inter-waypoint period, s (default: the scenario's params.tau, else {DEFAULT_TAU:g})")
    p.add_argument("--cell", default=None, help="cell size DX or DX,DY,DZ, m (default max(delta, tau*v_max))")
    p.add_argument(
        "--mode", choices=["continuous", "waypoint", "exhaustive"], default=None,
        help="continuous (default): the exact closest approach of the flown (linearly interpolated) "
             "paths; waypoint: the paper's rule on the waypoint samples only (for comparison: it misses "
             "losses between samples); exhaustive: the waypoint rule over every pair (test oracle)",
    )
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")


def _add_log_level(p: argparse.ArgumentParser, default: str) -> None:
    p.add_argument("--log-level", default=default, choices=["debug", "info", "warning", "error"],
                   help="log level on stderr (default %(default)s)")


def _add_status_every(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--status-every", type=POSITIVE_S, default=None, metavar="S",
                   help=f"a status line ({what}) every S seconds; on a terminal one live line, "
                        "redrawn every 0.5 s (default 5)")


def _altitude(text: str) -> float | None:
    """``--min-altitude`` / ``--max-altitude`` value: metres of ENU z, or ``none`` for no bound."""
    if text.strip().lower() == "none":
        return None
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected metres or 'none', got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite altitude, got {text!r}")
    return v


def _add_altitude_options(p: argparse.ArgumentParser) -> None:
    from .deconfliction import DEFAULT_MIN_ALTITUDE

    p.add_argument("--min-altitude", type=_altitude, default=DEFAULT_MIN_ALTITUDE, metavar="M|none",
                   help="revisions keep waypoints at or above this ENU z, m (default 0: the plans' origin "
                        "altitude; a waypoint already below is never moved further down)")
    p.add_argument("--max-altitude", type=_altitude, default=None, metavar="M|none",
                   help="revisions keep waypoints at or below this ENU z, m (default none)")


def _band(lo: float | None, hi: float | None) -> str:
    """The altitude band in words, for log lines."""
    if lo is None and hi is None:
        return "unbounded"
    if hi is None:
        return f">= {lo:g} m"
    return f"<= {hi:g} m" if lo is None else f"{lo:g}-{hi:g} m"


def _add_zone_options(p: argparse.ArgumentParser, resolve: bool = False) -> None:
    p.add_argument("--zones", action="append", metavar="FILE", default=None,
                   help="UAS geographical zones, EUROCAE ED-269 JSON or GeoJSON (repeatable; a directory: its "
                        ".json/.geojson files): PROHIBITED zones are infringements, REQ_AUTHORISATION and "
                        "CONDITIONAL notices")
    p.add_argument("--origin", default=None, metavar="LAT,LON[,ALT]",
                   help="geodetic origin for plans that have none (--zones, --geojson)")
    p.add_argument("--geoid-height", type=float, default=0.0, metavar="M",
                   help="mean sea level above the WGS-84 ellipsoid at the origin, m, for zone limits in AMSL "
                        "(default 0)")
    if resolve:
        p.add_argument("--zone-buffer", type=float, default=None, metavar="M",
                       help="revised plans keep this far from prohibited zones (outline, floor and ceiling), m "
                            "(default delta + margin)")


def zone_setup(args: argparse.Namespace, plans: Sequence[Any]) -> tuple[Any, np.ndarray] | None:
    """(ZoneIndex in the plans' ENU frame, plan start times as UTC epoch s) for ``--zones``, or None."""
    if not getattr(args, "zones", None):
        return None
    from .zones import ZoneIndex, common_origin, load_zones, plan_starts

    zones = load_zones(args.zones)
    origin = parse_origin(args.origin)
    if not math.isfinite(args.geoid_height):
        raise UsageError("--geoid-height must be a finite number of metres")
    try:
        frame = common_origin(plans, origin)
    except ValueError as e:
        raise UsageError(f"--zones: {e}") from None
    return ZoneIndex.from_zones(zones, frame, args.geoid_height), plan_starts(plans)


def _zone_lines(infringements: list[dict[str, Any]], notices: list[dict[str, Any]], unchecked: list[str],
                n_zones: int, seconds: float | None = None) -> list[str]:
    """The text report of zone entries (detect, resolve)."""
    lines = []
    rows = [(r["plan"], r["zone"], r.get("restriction", "PROHIBITED"), f"{r['t_enter']:.2f}", f"{r['t_exit']:.2f}")
            for r in infringements + notices]
    if rows:
        head = ("plan", "zone", "restriction", "t_enter_s", "t_exit_s")
        widths = [max(len(h), *(len(r[k]) for r in rows)) for k, h in enumerate(head)]
        lines.append("  ".join(h.ljust(w) for h, w in zip(head, widths)).rstrip())
        lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip() for r in rows]
    took = f", {seconds * 1e3:.1f} ms" if seconds is not None else ""
    lines.append(f"{_n(len(infringements), 'infringement')} of active prohibited zones, {_n(len(notices), 'notice')} "
                 f"(authorisation or conditions); {_n(n_zones, 'zone')}{took}")
    if unchecked:
        lines.append(f"plans without a start time, checked against the zones that always apply only: {', '.join(unchecked)}")
    return lines


def altitude_limits(args: argparse.Namespace) -> tuple[float | None, float | None]:
    lo, hi = args.min_altitude, args.max_altitude
    if lo is not None and hi is not None and not lo < hi:
        raise UsageError(f"--min-altitude {lo:g} must be below --max-altitude {hi:g}")
    return lo, hi


# ---------------------------------------------------------------------------------------------
# Subcommands (each owned by the module it wraps)


def cmd_detect(args: argparse.Namespace) -> int:
    """``utm4d detect PLANS...``: report conflicts; exit 0 whether or not any are found, 2 on bad input.

    Plans are resampled to tau first. With ``--json`` stdout is one object
    ``{"conflicts": [...], "stats": {...}}``. Modes ``waypoint`` (4D grid) and ``exhaustive``
    (all pairs, identical result): one entry per conflicting waypoint pair ``{"a": id, "ia": int,
    "b": id, "ib": int, "ta": s, "tb": s, "distance": m}`` (ia/ib index the resampled waypoints).
    Mode ``continuous``: one entry per loss of separation of the interpolated plans ``{"a": id,
    "b": id, "t_start": s, "t_min": s, "t_end": s, "distance": m (minimum), "ia": int, "ib": int}``
    (ia/ib: the resampled waypoints starting the segments where the minimum occurs).
    """
    from .monitoring import detect
    from .plans import Traffic

    scenario = load(args.plans)
    delta, tau, cell = monitoring_params(args, scenario)
    geo_origin = _check_geojson_out(args, scenario)
    mode = args.mode or "continuous"
    traffic = Traffic.from_plans(scenario.plans, tau)
    try:
        result = detect(traffic, delta, tau, cell, mode)
    except ValueError as e:
        where = ("--cell: " if args.cell is not None else "params.cell: ") if "cell" in str(e) else ""
        raise UsageError(f"{where}{e}") from None
    records = result.records(traffic)
    zones = zone_setup(args, scenario.plans)
    zone_out: dict[str, Any] = {}  # with --zones only: absent means not checked, not "none found"
    if zones is not None:
        from .zones import detect_zones

        zd = detect_zones(traffic.points, traffic.owner, traffic.offsets, zones[1], zones[0])
        zone_out["zone_infringements"], zone_out["zone_notices"] = zd.records(traffic)
        zone_out["zone_unchecked_plans"] = [traffic.ids[k] for k in zd.unchecked.tolist()]
        result.stats["zones"] = zd.stats
    if args.geojson:
        _write_conflicts_geojson(args.geojson, records, traffic, scenario.plans, geo_origin)
    if args.json:
        print_json({"conflicts": records, **zone_out, "stats": result.stats})
        return EXIT_OK
    st = result.stats
    if mode == "continuous":
        head = ("a", "b", "t_start_s", "t_min_s", "t_end_s", "min_dist_m")
        rows = [(r["a"], r["b"], f"{r['t_start']:.2f}", f"{r['t_min']:.2f}", f"{r['t_end']:.2f}",
                 f"{r['distance']:.2f}") for r in records]
        what = f"{_n(len(records), 'loss')} of separation"
    else:
        head = ("a", "ia", "b", "ib", "ta_s", "tb_s", "dist_m")
        rows = [(r["a"], str(r["ia"]), r["b"], str(r["ib"]), f"{r['ta']:.2f}", f"{r['tb']:.2f}",
                 f"{r['distance']:.2f}") for r in records]
        what = (f"{_n(len(records), 'conflicting waypoint pair')} (the paper's waypoint rule: samples only, "
                "not the flown distance)")
    if rows:
        widths = [max(len(h), *(len(r[k]) for r in rows)) for k, h in enumerate(head)]
        print("  ".join(h.ljust(w) for h, w in zip(head, widths)).rstrip())
        for r in rows:
            print("  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip())
    cell_txt = "x".join(f"{c:g}" for c in st["cell"])
    print(
        f"{what} between {_n(st['n_plan_pairs'], 'plan pair')}; {_n(st['n_plans'], 'plan')}, "
        f"{_n(st['n_points'], 'waypoint')}, mode {st['mode']}, delta {delta:g} m, tau {tau:g} s, "
        f"cell {cell_txt} m, {st['seconds'] * 1e3:.1f} ms" + (f"; wrote {args.geojson}" if args.geojson else "")
    )
    if zones is not None:
        for line in _zone_lines(zone_out["zone_infringements"], zone_out["zone_notices"],
                                zone_out["zone_unchecked_plans"], st["zones"]["n_zones"], st["zones"]["seconds"]):
            print(line)
    return EXIT_OK


def _check_geojson_out(args: argparse.Namespace, scenario: Scenario) -> Any:
    """``detect --geojson OUT``: refuse a directory or plans without an origin before any output."""
    origin = parse_origin(getattr(args, "origin", None))
    if getattr(args, "geojson", None):
        from pathlib import Path

        from . import geojson

        if Path(args.geojson).is_dir():
            raise UsageError(f"--geojson: {args.geojson} is a directory; expected a file such as conflicts.geojson")
        geojson.require_origins(scenario.plans, origin)
    return origin


def _write_conflicts_geojson(out: str, records: list, traffic: Any, plans: Sequence[Any], origin: Any) -> None:
    from . import geojson
    from .plans import atomic_write

    features = [geojson.plan_feature(p, origin) for p in plans]
    features += geojson.conflict_features(records, traffic, plans, origin)
    try:
        atomic_write({out: geojson.dumps(geojson.collection(features))})
    except OSError as e:
        raise UsageError(f"--geojson: cannot write {out}: {e.strerror or e}") from None


def _n(count: int, noun: str) -> str:
    """'1 plan', '3 plans', '2 losses'."""
    return f"{count} {noun}" if count == 1 else f"{count} {noun}{'es' if noun.endswith('s') else 's'}"


def cmd_resolve(args: argparse.Namespace) -> int:
    """Resolve conflicts and write ``OUT_DIR/<id>.yaml`` for every plan (resampled to tau, revised).

    Default (``--mode continuous``): every loss of separation of the flown paths (the exact
    closest approach of the interpolated plans) through the resolver chain of
    :mod:`utm4d.deconfliction.continuous` (pushes, then delays of lower-priority plans).
    ``--mode waypoint`` / ``exhaustive`` and ``--method timeshift``: the paper's rule and baseline,
    for comparison. Whatever the mode, the revised plans are checked on the flown paths.
    Prints (``--json``: exactly) ``{"mode", "method", "iterations", "initial_conflicts",
    "remaining_conflicts", "flown_losses", "closest_approach", "mean_deviation", "delayed_plans",
    "mean_delay", "max_delay", "seconds", "unresolved", "plans_over_max_speed",
    "plans_over_dynamic_limits"}`` and, continuous mode, ``{"held_plans", "max_hold", "mean_hold",
    "pads", "stages", "budget_s", "budget_exhausted"}`` (ground holds at shared pads, the stages'
    counts, the time budget). All input is validated before anything is
    written. Exit 0 when the flown paths keep the separation and the chosen rule has nothing left,
    1 otherwise (the plans are written all the same), 2 bad input.
    """
    import time
    from pathlib import Path

    from . import deconfliction as dc
    from . import monitoring
    from .plans import Traffic, write_plans

    scenario = load(args.plans)
    delta, tau, cell = monitoring_params(args, scenario)
    margin = float(scenario.params.margin or 0.0)
    if args.method == "timeshift" and args.mode == "continuous":
        raise UsageError("--method timeshift is the paper's waypoint-rule baseline: use it with --mode waypoint")
    mode = args.mode or ("waypoint" if args.method == "timeshift" else "continuous")
    rounds = args.max_iterations if args.max_iterations is not None else (
        dc.DEFAULT_ROUNDS if mode == "continuous" else 100)
    if rounds < 0:
        raise UsageError(f"--max-iterations must be >= 0, got {rounds}")
    if not (args.clearance >= 0 and math.isfinite(args.clearance)):
        raise UsageError(f"--clearance must be a finite number of metres >= 0, got {args.clearance:g}")
    if args.layers < 0 or args.layers == 1:
        raise UsageError(f"--layers must be 0 (off) or a whole number >= 2, got {args.layers}")
    out_dir = Path(args.out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"{out_dir}: -o OUT_DIR exists and is not a directory")
    traffic = Traffic.from_plans(scenario.plans, tau)
    try:  # the same cell checks as detect: below delta (+ margin) or tau * v_max is refused
        monitoring.cell_size(delta + margin, tau, traffic.max_speed, cell)
    except ValueError as e:
        raise UsageError(f"--cell: {e}") from None
    detector = monitoring.detect_exhaustive if mode == "exhaustive" else None
    limits = altitude_limits(args)
    zones = zone_setup(args, scenario.plans)
    stage = None
    if zones is not None:
        from .deconfliction.zones import ZoneStage

        if mode != "continuous":
            raise UsageError("--zones: resolution around zones needs the default --mode continuous")
        buffer = delta + margin if args.zone_buffer is None else args.zone_buffer
        if not (buffer >= 0 and math.isfinite(buffer)):
            raise UsageError(f"--zone-buffer must be a finite number of metres >= 0, got {buffer:g}")
        stage = ZoneStage(zones[0], zones[1], buffer, clearance=args.clearance)
    t0 = time.perf_counter()
    if args.method == "timeshift":
        res = dc.resolve_timeshift(traffic, delta + margin, tau, cell, rounds, detector)
    elif mode == "continuous":
        from .deconfliction.pads import Pad
        from .progress import StatusLine, is_tty

        pads = [Pad(p.name, p.x, p.y, p.z, p.radius, p.capacity) for p in scenario.pads] or None
        line = StatusLine(sys.stderr) if is_tty(sys.stderr) else None

        def progress(k: int, pieces: int) -> None:
            if line is not None:
                line.update(f"resolve: round {k}, {pieces} loss pieces, {time.perf_counter() - t0:.1f} s "
                            f"of {args.budget:g} s")

        try:
            res = dc.resolve_continuous(
                traffic, delta, tau, cell, args.direction, rounds, margin=margin, altitude_limits=limits,
                clearance=args.clearance, zones=stage, layers=args.layers,
                pads=pads if args.max_hold > 0 else False, max_hold=args.max_hold, budget=args.budget,
                progress=progress, dynamics=dc.PX4_DYNAMICS if args.dynamics == "px4" else None,
            )
        finally:
            if line is not None:
                line.close()
    else:
        res = dc.resolve_geometric(
            traffic, delta, tau, cell, args.direction, rounds, detector, margin=margin, altitude_limits=limits,
        )
    seconds = time.perf_counter() - t0
    revised = res.revised(traffic)
    plans = [p.with_waypoints(revised.plan_points(k)) for k, p in enumerate(scenario.plans)]
    # the flown paths of the result, whatever the rule the resolution used
    separation = delta + margin
    flown = monitoring.detect_continuous(revised.points, revised.owner, revised.offsets, separation, tau)
    near = monitoring.loss_pieces(revised.points, revised.owner, revised.offsets, 2 * separation, tau)
    try:
        write_plans(plans, out_dir)
    except OSError as e:
        return fail(f"{out_dir}: cannot write plans: {e.strerror or e}", EXIT_FAIL)
    delay = (revised.points[revised.offsets[1:] - 1, 3] - traffic.points[traffic.offsets[1:] - 1, 3]
             if traffic.n_plans else np.zeros(0))
    late = delay[delay > 1e-9]
    # plans written over max_speed, or over PX4's acceleration / jerk limits where the filed plan
    # (resampled) was within them (utm4d.kinematics)
    over_speed, over_dyn = traffic_over_limits(revised.points, revised.offsets, revised.max_speed, reference=(
        traffic.points if revised.points.shape == traffic.points.shape else None))
    summary = {
        "mode": mode,
        "method": args.method,
        "iterations": int(res.iterations),
        "initial_conflicts": int(res.initial_conflicts),
        "remaining_conflicts": int(res.remaining.shape[0]),
        "flown_losses": len(flown),
        "closest_approach": float(near.distance.min()) if len(near) else None,
        "mean_deviation": dc.mean_deviation(traffic, res),
        "delayed_plans": int(late.size),
        "mean_delay": float(late.mean()) if late.size else 0.0,
        "max_delay": float(late.max()) if late.size else 0.0,
        "seconds": seconds,
        "unresolved": [u.as_dict() for u in res.unresolved],
        "plans_over_max_speed": int(over_speed.sum()),
        "plans_over_dynamic_limits": int(over_dyn.sum()),
        "dynamics": args.dynamics if mode == "continuous" else "max-speed",  # the paper's rule: max_speed only
    }
    if mode == "continuous" and res.hold is not None:  # issue 26: ground holds at pads, the stages
        held = res.hold[res.hold > 1e-9]
        summary |= {
            "held_plans": int(held.size), "max_hold": float(held.max()) if held.size else 0.0,
            "mean_hold": float(held.mean()) if held.size else 0.0,
            "pads": [r.as_dict() for r in res.pads or []], "stages": dict(res.stages or {}),
            "budget_s": args.budget, "budget_exhausted": any("time budget" in u.reason for u in res.unresolved),
        }
    ok = summary["remaining_conflicts"] == 0 and summary["flown_losses"] == 0
    if zones is not None:  # the revised plans against the zones as published (not grown)
        from .zones import detect_zones

        zd = detect_zones(revised.points, revised.owner, revised.offsets, zones[1], zones[0])
        summary["zone_infringements"], summary["zone_notices"] = zd.records(revised)
        summary["zone_unchecked_plans"] = [revised.ids[k] for k in zd.unchecked.tolist()]
        ok = ok and not summary["zone_infringements"]
    if args.json:
        print_json(summary)
        return EXIT_OK if ok else EXIT_FAIL
    how = args.method + (f", {args.direction}" if args.method == "geometric" else "")
    params = f"delta {delta:g} m" + (f" + margin {margin:g} m" if margin else "") + f", tau {tau:g} s"
    if mode == "continuous":
        print(f"{_n(len(plans), 'plan')}, {_n(res.initial_conflicts, 'loss')} of separation of the flown paths "
              f"(exact closest approach; {params}); resolved in {_n(res.iterations, 'round')}, "
              f"{seconds:.3f} s")
    else:
        print(f"{_n(len(plans), 'plan')}, {_n(res.initial_conflicts, 'conflicting waypoint pair')} (the paper's "
              f"waypoint rule, mode {mode}: samples only, not the flown distance; {params}); resolved by {how} "
              f"in {_n(res.iterations, 'iteration')}, {seconds:.3f} s")
        print(f"remaining waypoint conflicts: {summary['remaining_conflicts']}")
    closest = summary["closest_approach"]
    closest_txt = f"closest approach {closest:.2f} m" if closest is not None else f"closest approach > {2 * separation:g} m"
    print(f"flown paths after: {_n(len(flown), 'loss')} of separation, {closest_txt}; "
          f"mean deviation {summary['mean_deviation']:.3f} m; {_n(late.size, 'plan')} delayed"
          + (f" (mean {late.mean():.1f} s, max {late.max():.1f} s)" if late.size else "")
          + f"; wrote {_n(len(plans), 'plan')} to {out_dir}/")
    for r in res.pads or [] if mode == "continuous" else []:
        print(f"pad {r.pad}: {_n(r.uses, 'plan')}, {len(r.held)} held on the ground"
              + (f" (max {max(r.held.values()):.0f} s)" if r.held else "")
              + f"; take-offs filed {r.filed_spacing:.0f} s apart need {r.takeoff_spacing:.0f} s, landings "
              f"{r.landing_spacing:.0f} s" + (f"; {len(r.not_held)} not held (over --max-hold)" if r.not_held else ""))
    if mode != "continuous" and len(flown):
        print(f"  the waypoint rule left {_n(len(flown), 'loss')} of separation between the samples: "
              "the default --mode continuous removes them")
    if zones is not None:
        print("zones after resolution:")
        for line in _zone_lines(summary["zone_infringements"], summary["zone_notices"],
                                summary["zone_unchecked_plans"], zones[0].n_zones):
            print(f"  {line}")
    for u in res.unresolved:
        where = f"{u.plan}[{u.index}]" + (f" / {u.other}[{u.other_index}]" if u.other else "")
        print(f"  unresolved: {where}: {u.reason} ({u.count} {'event' if u.count == 1 else 'events'})")
    return EXIT_OK if ok else EXIT_FAIL


def cmd_generate(args: argparse.Namespace) -> int:
    """Write a structured traffic scenario (:mod:`utm4d.structured`) to a YAML or JSON file, atomically."""
    from . import structured
    from .scenarios import write_scenario

    if args.n < 1:
        raise UsageError(f"N must be a whole number >= 1, got {args.n}")
    pads = None
    if args.kind == "corridor":
        traffic = structured.corridor_traffic(args.n, args.seed)
    elif args.kind == "depot":
        traffic, pad = structured.depot_traffic(args.n, args.seed)
        pads = [pad]
    else:
        traffic = structured.mixed_speed_traffic(args.n, args.seed)
    params = {"delta": 50.0, "tau": 5.0}
    try:
        path = write_scenario(traffic, args.out, params, pads)
    except OSError as e:
        return fail(f"{args.out}: cannot write: {e.strerror or e}", EXIT_FAIL)
    print(f"wrote {_n(traffic.n_plans, 'plan')} ({args.kind}, seed {args.seed}) to {path}")
    return EXIT_OK


def cmd_simulate(args: argparse.Namespace) -> int:
    """Fly every plan of a traffic in fast time under each policy; the flown losses (issue 27)."""
    from . import progress
    from .hub.config import HubConfig
    from .simulation import run as sim
    from .simulation.hub_loop import HubInTheLoop, LinkFaults

    scenario = load([args.traffic])
    delta, tau, _ = monitoring_params(args, scenario)
    if args.spread >= 1:
        raise UsageError(f"--spread: expected a number >= 0 and < 1, got {args.spread!r}")
    if args.sample > args.rate:
        raise UsageError(f"--sample: at most the follower rate ({args.rate:g} Hz), got {args.sample:g}")
    pert = sim.Perturbations(takeoff_delay=args.takeoff_delay, wind_mps=args.wind, spread=args.spread, seed=args.seed)
    faults = LinkFaults(loss=args.telemetry_loss, latency=args.latency, dropout=args.dropout,
                        ignore=args.ignore_revisions, offplan=args.off_plan, seed=args.seed)
    try:
        faults.check()
    except ValueError as e:
        name = str(e).split(":")[0]
        flag = {"loss": "--telemetry-loss", "ignore": "--ignore-revisions", "offplan": "--off-plan"}.get(name, f"--{name}")
        raise UsageError(f"{flag}: {str(e).split(': ', 1)[1]}") from None
    hub_cfg = HubConfig(safety_distance=delta, tau=tau, **({"margin": args.margin} if args.margin is not None else {}))
    plans = scenario.plans
    ids = [p.id for p in plans]
    filed = [p.waypoints for p in plans]
    max_speed = np.array([p.max_speed for p in plans])
    policies = list(sim.POLICIES) if args.policy == "all" else [args.policy]
    out_dir = Path(args.out) if args.out else None
    reports = []
    interrupted = False
    for policy in policies:
        flown, extra = sim.policy_plans(policy, scenario, delta, tau)
        span = max(w[-1, 3] for w in flown) - min(w[0, 3] for w in flown)
        hub = None
        if policy in sim.WITH_HUB:  # the drones file the plans they fly (as filed, or resolved)
            priority = [p.priority for p in plans]
            hub = lambda fb, w=flown: HubInTheLoop(w, ids, priority, max_speed, hub_cfg, faults, start=fb.t)  # noqa: E731
        with progress.bar(span, f"simulate {policy}", "s", delay=1.0) as bar:
            f = sim.fly(flown, max_speed, ids, delta, filed, policy=policy, perturbations=pert, rate_hz=args.rate,
                        sample_hz=args.sample, progress=lambda done, total: bar.set(min(done, span)), hub=hub,
                        entry=args.entry)
        rep = {**f.report(), **extra, "safety_distance": delta, "tau": tau}
        reports.append(rep)
        if not f.complete:
            interrupted = True
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            tracks = out_dir / f"tracks_{policy}.npz"
            tmp = tracks.with_suffix(".tmp.npz")
            np.savez_compressed(tmp, t=f.tracks.t, pos=f.tracks.pos, air=f.tracks.air, ids=np.array(ids))
            os.replace(tmp, tracks)
        if interrupted:
            break  # Ctrl-C: what was flown so far is written, marked incomplete
    doc = {"traffic": args.traffic, "complete": not interrupted, "policies": reports}
    if out_dir is not None:
        _write_json_atomic(out_dir / "simulate.json", doc)
    if args.json:
        print_json(doc)
        return EXIT_INTERRUPTED if interrupted else EXIT_OK
    print(f"{args.traffic}: {_n(len(plans), 'plan')}, delta {delta:g} m; perturbations {vars(pert)}")
    print(f"{'policy':12} {'flight h':>8} {'pairs':>6} {'events':>7} {'per FH':>8} {'min m':>7} {'in plan':>7} "
          f"{'min m':>7} {'in loss s':>9} {'dev p95 m':>9} {'late p95 s':>10} {'wall s':>7} {'x real':>7}")
    for r in reports:
        lo = r["losses"]
        ip = lo.get("in_plan", {})
        print(f"{r['policy']:12} {lo['flight_hours']:8.2f} {lo['pairs']:6d} {lo['events']:7d} "
              f"{(lo['per_flight_hour'] or 0):8.2f} {_fmt(lo['min_distance_m'], '7.1f')} {ip.get('events', 0):7d} "
              f"{_fmt(ip.get('min_distance_m'), '7.1f')} {lo['time_in_loss_s']:9.1f} "
              f"{_fmt(r['deviation_m']['p95'], '9.1f')} {_fmt(r['arrival_delay_s']['p95'], '10.1f')} {r['wall_s']:7.1f} "
              f"{r['speed_vs_real_time']:7.1f}")
        if "hub" in r:
            h, lk = r["hub"], r["link"]
            print(f"{'':12} hub: {h['cycles']} cycles (p50 {_fmt(h['cycle_wall_s']['p50'], '.3f')} s, max "
                  f"{_fmt(h['cycle_wall_s']['max'], '.3f')} s), {h['revisions_issued']} revisions to "
                  f"{h['drones_revised']} drones, {len(h['refused'])} refused; telemetry lost "
                  f"{lk['telemetry_lost']}/{lk['telemetry_sent']}, links dropped {lk['links_dropped']}")
            sl = h["takeoff_slots"]
            if sl["drones_waited"]:
                print(f"{'':12} {sl['drones_waited']} drones ready late waited on the ground for a new take-off slot "
                      f"(median {_fmt(sl['wait_s']['p50'], '.1f')} s, max {_fmt(sl['wait_s']['max'], '.1f')} s); "
                      f"{sl['never_took_off']} never got one")
            if lk["drones_off_plan"]:
                rt, lw = lk["reaction_s"], lk["losses_with_off_plan_drones"]
                print(f"{'':12} {lk['drones_off_plan']} drones left their plans: {lw['events']} loss events with them "
                      f"(closest {_fmt(lw['min_distance_m'], '.1f')} m); first revision of a neighbour after "
                      f"{_fmt(rt['p50'], '.1f')} s (median of {rt['n']}, max {_fmt(rt['max'], '.1f')} s)")
    if interrupted:
        print("interrupted: the figures are of what was flown until then (incomplete)", file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_OK


def _fmt(v: float | None, spec: str) -> str:
    return format(v, spec) if v is not None else format("-", spec[:-2] if spec.endswith("f") else spec)


def _write_json_atomic(path: Path, doc: Any) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, path)


def cmd_bench(args: argparse.Namespace) -> int:
    """Run one benchmark battery: a table (or ``--json``) on stdout; ``--plot DIR`` writes JSON + PNGs."""
    from . import bench

    for name in ("timeshift_budget", "exhaustive_budget"):
        v = getattr(args, name)
        if v is not None and not v > 0:
            raise UsageError(f"--{name.replace('_', '-')} must be positive")
    if args.max_uavs is not None and args.max_uavs < 1:
        raise UsageError("--max-uavs must be >= 1")
    if args.density is not None and not args.density > 0:
        raise UsageError("--density must be positive")
    try:
        densities = None if args.densities is None else [float(v) for v in args.densities.split(",")]
    except ValueError:
        raise UsageError(f"--densities: expected numbers like 1,4,16, got {args.densities!r}") from None
    methods = None if args.methods is None else [m.strip() for m in args.methods.split(",") if m.strip()]
    try:
        cfg = bench.make_config(
            args.battery,
            repeat=args.repeat,
            seed=args.seed,
            quick=args.quick,
            max_uavs=args.max_uavs,
            timeshift_budget=args.timeshift_budget,
            exhaustive_budget=args.exhaustive_budget,
            density=args.density,
            uavs=args.uavs,
            densities=densities,
            methods=methods,
        )
    except ValueError as e:
        raise UsageError(str(e)) from None
    result = bench.run_battery(cfg)
    if args.plot:
        bench.write_plots(result, args.plot)
    if args.json:
        print_json(result)
    else:
        print(bench.format_table(result))
    return EXIT_OK


def cmd_track(args: argparse.Namespace) -> int:
    from . import tracking

    if args.lookahead is not None and not args.lookahead > 0:
        raise UsageError(f"--lookahead: must be positive, got {args.lookahead:g}")
    if not args.rate > 0:
        raise UsageError(f"--rate: must be positive, got {args.rate:g}")
    if not args.wind >= 0 or not args.noise >= 0:
        raise UsageError("--wind and --noise must be >= 0")
    from .follower import parse_follower_options

    try:
        options = parse_follower_options(args.follower, args.follower_option)
    except ValueError as e:
        raise UsageError(str(e)) from None
    plans = load([args.plan]).plans
    if len(plans) != 1:
        raise UsageError(f"{args.plan}: holds {len(plans)} plans; track flies one plan file")
    plan = plans[0]
    from . import progress
    from .generator import DEFAULT_SPACING
    from .plans import check_flight_size

    from .simulation.flights import MAX_OVERTIME, SETTLE_TIME

    check_flight_size(plan, DEFAULT_SPACING, args.rate, SETTLE_TIME + MAX_OVERTIME)
    t0, t1 = float(plan.waypoints[0, 3]), float(plan.waypoints[-1, 3]) + SETTLE_TIME
    # long inputs only: nothing is shown for a run shorter than TRACK_PROGRESS_DELAY s
    with progress.bar(t1 - t0, f"track {plan.id}: reference curve", "s", delay=TRACK_PROGRESS_DELAY) as bar:
        flying = False

        def on_step(t: float) -> None:
            nonlocal flying
            if not flying:
                flying = True
                bar.set_description(f"track {plan.id}: flying")
            bar.set(min(t - t0, t1 - t0))

        log = tracking.simulate(plan.waypoints, plan.max_speed, args.follower, lookahead=args.lookahead,
                                **options, rate_hz=args.rate, wind_mps=args.wind, noise_m=args.noise,
                                vehicle=args.vehicle, seed=args.seed, smooth=args.smooth, on_step=on_step)
        bar.set_description(f"track {plan.id}: errors")
        m = tracking.metrics(log, plan.waypoints, smooth=args.smooth)
    m = {"plan": plan.id, **m}
    if args.log:
        tracking.write_log_csv(log, args.log)
    if args.plot:
        tracking.plot_flight(log, plan.waypoints, args.plot, smooth=args.smooth, prefix=plan.id)
    if args.json:
        print_json(m)
    else:
        print(f"plan {plan.id}: follower {m['follower']} (look-ahead {m['lookahead']:g} m, "
              f"{m['rate_hz']:g} Hz), vehicle {m['vehicle']}, wind {m['wind_mps']:g} m/s, "
              f"noise {m['noise_m']:g} m, seed {m['seed']}")
        print(tracking.format_metrics(m))
    return EXIT_OK


def cmd_sim(args: argparse.Namespace) -> int:
    """Mocked PX4 quadrotors over MAVLink/UDP (``utm4d.mock_vehicle``) until Ctrl-C."""
    from . import mock_vehicle

    plans = load(args.plans).plans if args.plans else []
    try:
        return mock_vehicle.cli_sim(args, plans)
    except ValueError as e:
        raise UsageError(str(e)) from None


def check_connect_url(url: str) -> None:
    """``--connect``: a MAVSDK connection URL (udpin://HOST:PORT, tcpout://HOST:PORT, serial:///dev/X[:BAUD])."""
    m = re.fullmatch(r"([a-z]+)://(.*)", url.strip())
    scheme, rest = (m.group(1), m.group(2)) if m else (None, "")
    if scheme not in MAVSDK_SCHEMES:
        raise UsageError(f"--connect: {url!r} is not a MAVSDK connection URL: expected udpin://HOST:PORT "
                         f"(e.g. udpin://0.0.0.0:14540 for PX4 SITL), udpout://, tcpin://, tcpout:// or serial:///dev/PORT[:BAUD]")
    if scheme != "serial":
        hp = re.fullmatch(r"(\[[0-9a-fA-F:]+\]|[^:/\s]*):(\d{1,5})", rest)
        if hp is None or not 0 < int(hp.group(2)) <= 65535:
            raise UsageError(f"--connect: {url!r}: expected {scheme}://HOST:PORT with a port 1-65535")
    elif not rest.startswith("/"):
        raise UsageError(f"--connect: {url!r}: expected serial:///dev/PORT[:BAUD]")


def cmd_fly(args: argparse.Namespace) -> int:
    """One plan through MAVSDK offboard control (``utm4d.flight``); exit 3 if no vehicle."""
    from . import flight

    check_connect_url(args.connect)
    plans = load([args.plan]).plans
    if len(plans) != 1:
        raise UsageError(f"{args.plan}: holds {len(plans)} plans; fly flies one plan file")
    from .generator import DEFAULT_SPACING
    from .plans import check_flight_size

    check_flight_size(plans[0], DEFAULT_SPACING, flight.FOLLOWER_RATE_HZ)
    try:
        return flight.cli_fly(args, plans[0])
    except ValueError as e:
        raise UsageError(str(e)) from None


SERVE_EXPECTED = {  # what `serve` option values must be, for the one-line error
    "--delta": "expected a positive number of metres", "--tau": "expected a positive number of seconds",
    "--horizon": "expected seconds >= --tau", "--freeze": "expected seconds >= 0",
    "--margin": "expected metres >= 0", "--port": "expected a TCP port 0-65535",
    "--clearance": "expected metres >= 0 and below --margin (the hub re-resolves below delta + margin - clearance)",
    "--lost-after": "expected a positive number of seconds",
    "--conformance-distance": "expected a positive number of metres",
    "--conformance-offset": "expected a positive number of seconds",
    "--rate-limit": "expected a positive number of frames per second",
    "--read-token": "expected at least 8 characters",
}


def cmd_serve(args: argparse.Namespace) -> int:
    """The UTM hub (``utm4d.hub``): drone link, monitoring every tau, read API, journal."""
    import asyncio
    import logging
    import os

    from . import hub as hubmod

    if not args.add_drone and (args.priority is not None or args.max_speed is not None):
        raise UsageError("--priority / --max-speed: only with --add-drone ID (the tokens file holds the ranks)")
    if args.add_drone:
        if len(args.add_drone) > 1 and (args.priority is not None or args.max_speed is not None):
            raise UsageError("--priority / --max-speed: give one --add-drone ID with them")
        if args.max_speed is not None and not 0 < args.max_speed <= 300:
            raise UsageError(f"--max-speed: bad value {args.max_speed!r} (m/s in (0, 300])")
        try:
            for drone_id in args.add_drone:
                token = hubmod.add_drone(args.tokens, drone_id, args.priority, args.max_speed)
                print(f"{drone_id}: {token}")
        except ValueError as e:
            return fail(str(e))
        print(f"tokens in {args.tokens} (mode 0600); give each drone its token (--token or UTM4D_TOKEN)",
              file=sys.stderr)
        return EXIT_OK
    delta = args.delta if args.delta is not None else DEFAULT_DELTA
    tau = args.tau if args.tau is not None else DEFAULT_TAU
    if args.margin is None:
        args.margin = hubmod.DEFAULT_MARGIN
    for name, v, ok in (("--delta", delta, delta > 0), ("--tau", tau, tau > 0), ("--horizon", args.horizon, args.horizon >= tau),
                        ("--freeze", args.freeze, args.freeze is None or args.freeze >= 0),
                        ("--margin", args.margin, args.margin >= 0), ("--port", args.port, 0 <= args.port <= 65535),
                        ("--clearance", args.clearance, args.clearance is None or 0 <= args.clearance < args.margin)):
        if not ok or (isinstance(v, float) and not math.isfinite(v)):
            raise UsageError(f"{name}: {SERVE_EXPECTED.get(name, 'bad value')}, got {v!r}")
    cell = parse_cell(args.cell)
    if cell is not None:
        from .monitoring import cell_size

        try:
            cell_size(delta + args.margin, tau, 0.0, cell)
        except ValueError as e:
            raise UsageError(f"--cell: {e} (the hub separates to --delta + --margin)") from None
    read_token = args.read_token if args.read_token is not None else os.environ.get("UTM4D_READ_TOKEN") or None
    for name, v, ok in (("--lost-after", args.lost_after, args.lost_after > 0),
                        ("--conformance-distance", args.conformance_distance,
                         args.conformance_distance is None or args.conformance_distance > 0),
                        ("--conformance-offset", args.conformance_offset,
                         args.conformance_offset is None or args.conformance_offset > 0),
                        ("--rate-limit", args.rate_limit, args.rate_limit > 0),
                        ("--retention", args.retention, args.retention >= 0),
                        ("--read-token", "<hidden>", read_token is None or len(read_token) >= 8)):
        if not ok or (isinstance(v, float) and not math.isfinite(v)):
            raise UsageError(f"{name}: {SERVE_EXPECTED.get(name, 'bad value')}, got {v!r}")
    min_altitude, max_altitude = altitude_limits(args)
    config = hubmod.HubConfig(safety_distance=delta, tau=tau, horizon=args.horizon, cell=cell, freeze=args.freeze,
                              margin=args.margin, clearance=args.clearance, mode=args.mode, direction=args.direction,
                              min_altitude=min_altitude, max_altitude=max_altitude, lost_after=args.lost_after,
                              conformance_distance=args.conformance_distance,
                              conformance_offset=args.conformance_offset, rate_limit=args.rate_limit,
                              rate_burst=max(int(2 * args.rate_limit), 4), read_token=read_token,
                              max_declared_priority=args.max_declared_priority, retention=args.retention,
                              zone_buffer=args.zone_buffer)
    if args.zone_buffer is not None and not (args.zone_buffer >= 0 and math.isfinite(args.zone_buffer)):
        raise UsageError(f"--zone-buffer must be a finite number of metres >= 0, got {args.zone_buffer:g}")
    if args.bus is not None or args.role is not None:
        if args.zones:
            raise UsageError("--zones: not supported with --bus yet (the cluster's monitors take no zones)")
        return _serve_role(args, config)
    from .hub.zones import HubZones

    zones = HubZones(args.zones or ())  # bad zone files: one line, exit 2, before anything starts
    journal = hubmod.Journal(args.db)
    try:  # a journal that cannot be created at start is bad input; one failing later is a fault
        journal.create()
    except Exception as e:  # noqa: BLE001 - sqlite3 or OS error: one line, exit 2
        return fail(f"--db {args.db}: cannot open the journal: {getattr(e, 'strerror', None) or e}")

    try:
        created = hubmod.ensure_tokens_file(args.tokens)
        tokens = hubmod.TokenStore(args.tokens)
    except (OSError, ValueError) as e:
        return fail(str(e))
    logging.basicConfig(level=getattr(logging, args.log_level.upper()), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if created:
        print(f"utm4d: created tokens file {args.tokens} (mode 0600, no drones yet): add drones with "
              f"`utm4d serve --tokens {args.tokens} --add-drone ID`", file=sys.stderr)
    else:
        print(f"utm4d: tokens file {args.tokens} ({_n(len(tokens), 'drone')})", file=sys.stderr)
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"utm4d: warning: listening on {args.host}, not loopback: use TLS in front of it", file=sys.stderr)

    async def run() -> None:
        hub = hubmod.Hub(config, tokens, journal, zones=zones)
        server = hubmod.HubServer(hub, args.host, args.port, log_level=args.log_level.lower())
        try:
            server.bind()
        except OSError as e:
            raise UsageError(f"--host/--port: cannot listen on {args.host}:{args.port}: {e.strerror}") from None

        def started(server: hubmod.HubServer) -> None:
            print(f"utm4d hub on {server.url} (read API /traffic /conflicts /plans/ID, docs {server.url}/docs, "
                  f"drone link {server.url.replace('http', 'ws', 1)}/ws/drone); journal {args.db}; "
                  f"delta {delta:g} m + margin {args.margin:g} m, tau {tau:g} s, horizon {args.horizon:g} s, "
                  f"freeze {config.freeze_s:g} s; {config.mode} mode"
                  + (f" (resolves below {config.trigger_m:g} m, to {config.trigger_m + 2 * config.clearance_m:g} m)"
                     if config.mode == "continuous" else "")
                  + f", {config.direction} pushes, "
                  f"altitude {_band(config.min_altitude, config.max_altitude)}"
                  + ("; read API needs the read token" if read_token else "")
                  + (f"; {_n(len(zones.zones), 'zone')} from {zones.source} (watched; PUT /zones replaces them)"
                     if zones.zones else ""),
                  file=sys.stderr, flush=True)
            covers, text = hubmod.margin_report(args.margin)
            print(f"utm4d hub: {'' if covers else 'warning: '}{text}", file=sys.stderr, flush=True)

        await server.serve_forever(started)

    asyncio.run(run())
    return EXIT_OK


def _check_cluster_options(args: argparse.Namespace) -> None:
    for name, v, ok, want in (
            ("--tile-size", args.tile_size, args.tile_size > 0, "a positive number of metres"),
            ("--block", args.block, args.block >= 1, "a whole number of tiles >= 1"),
            ("--cluster-max-speed", args.cluster_max_speed, 0 < args.cluster_max_speed <= 300, "m/s in (0, 300]"),
            ("--lease", args.lease, args.lease is None or args.lease > 0, "a positive number of seconds"),
            ("--replicas", args.replicas, args.replicas in (1, 3, 5), "1, 3 or 5")):
        if not ok or (isinstance(v, float) and not math.isfinite(v)):
            raise UsageError(f"{name}: expected {want}, got {v!r}")


def _serve_role(args: argparse.Namespace, config: Any) -> int:
    """``serve --bus URL --role gateway|monitor``: one component of a cluster (``utm4d.cluster``)."""
    if args.bus is None or args.role is None:
        raise UsageError("--bus and --role go together: --bus nats://HOST:PORT --role gateway|monitor")
    if not all(u.strip().startswith(("nats://", "tls://")) for u in args.bus.split(",")):
        raise UsageError(f"--bus: expected nats://HOST:PORT[,nats://HOST:PORT...], got {args.bus!r}")
    if args.id is not None and not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", args.id):
        raise UsageError(f"--id: expected [A-Za-z0-9_-]+ (at most 64), got {args.id!r}")
    _check_cluster_options(args)
    from .cluster.launcher import serve_role

    return serve_role(args, config)


def cmd_cluster(args: argparse.Namespace) -> int:
    """``utm4d cluster``: NATS + gateways + monitors on this machine (``utm4d.cluster.launcher``)."""
    from .cluster.launcher import run_cluster

    for name, v, ok, want in (("--delta", args.delta, args.delta > 0, "a positive number of metres"),
                              ("--tau", args.tau, args.tau > 0, "a positive number of seconds"),
                              ("--horizon", args.horizon, args.horizon >= args.tau, "seconds >= --tau"),
                              ("--gateways", args.gateways, args.gateways >= 1, "at least 1"),
                              ("--monitors", args.monitors, args.monitors >= 1, "at least 1"),
                              ("--port", args.port, 1 <= args.port <= 65535 - args.gateways + 1, "a TCP port"),
                              ("--nats-port", args.nats_port, 0 <= args.nats_port <= 65535, "a TCP port (0: free)"),
                              ("--lost-after", args.lost_after, args.lost_after > 0, "a positive number of seconds")):
        if not ok or (isinstance(v, float) and not math.isfinite(v)):
            raise UsageError(f"{name}: expected {want}, got {v!r}")
    _check_cluster_options(args)
    if args.replicas != 1:
        raise UsageError("--replicas: a one-machine cluster has one NATS server (replicas 1); see docs/cluster.md "
                         "for a 3-node NATS cluster")
    return run_cluster(args)


def _add_cluster_options(p: argparse.ArgumentParser) -> None:
    from .cluster.tiles import DEFAULT_MAX_SPEED, DEFAULT_TILE_SIZE

    p.add_argument("--tile-size", type=float, default=DEFAULT_TILE_SIZE, metavar="M",
                   help=f"side of the airspace tiles the monitors share out, m (default {DEFAULT_TILE_SIZE:g})")
    p.add_argument("--block", type=int, default=1, metavar="B",
                   help="tiles per side of an ownership block (default 1; larger: fewer halo tiles per monitor)")
    p.add_argument("--cluster-max-speed", type=float, default=DEFAULT_MAX_SPEED, metavar="V",
                   help=f"the fastest drone the cluster admits, m/s: sizes the monitors' halo (default {DEFAULT_MAX_SPEED:g})")
    p.add_argument("--lease", type=float, default=None, metavar="S",
                   help="s a member's heartbeat holds its tiles (default min(tau/2, 2.5)): a dead monitor's "
                        "tiles are taken over within about 1.2 lease")
    p.add_argument("--replicas", type=int, default=1, metavar="R",
                   help="JetStream replicas of the shared state (default 1; 3 on a 3-node NATS cluster)")


def cmd_demo(args: argparse.Namespace) -> int:
    """``utm4d demo``: hub + mocked PX4s + flights in one process, the paper's in-flight tests (``utm4d.demo``).

    Live lines (stdout; stderr with ``--json``), then the table or one JSON object. Exit 0 when every
    drone completed its plan and (scenarios 1, 2, 4) no pair came closer than delta in flight, 1
    otherwise, 2 bad option, 130 after Ctrl-C (the drones land first).
    """
    from . import demo

    try:
        return demo.cli_demo(args)
    except ValueError as e:
        raise UsageError(str(e)) from None


def cmd_import(args: argparse.Namespace) -> int:
    """``utm4d import MISSION.plan -o PLAN.yaml``: a QGroundControl mission as a utm4d plan (``utm4d.qgc``)."""
    from pathlib import Path

    from . import qgc
    from .plans import atomic_write, dump_yaml

    out = Path(args.out)
    if not out.is_dir() and out.suffix not in (".yaml", ".yml", ".json"):
        raise UsageError(f"-o: expected a .yaml, .yml or .json file (or a directory), got {args.out!r}")
    start = parse_instant(args.start, "--start")
    plan = qgc.read_mission(args.mission, plan_id=args.id, priority=args.priority, max_speed=args.max_speed,
                            speed=args.speed, start=start)
    dest = out / f"{plan.id}.yaml" if out.is_dir() else out
    d = plan.to_dict()
    text = json.dumps(d, indent=1) + "\n" if dest.suffix == ".json" else dump_yaml(d)
    try:
        atomic_write({dest: text})
    except OSError as e:
        return fail(f"{dest}: cannot write the plan: {e.strerror or e}", EXIT_FAIL)
    wp = plan.waypoints
    length = float(np.linalg.norm(np.diff(wp[:, :3], axis=0), axis=1).sum())
    print(f"{args.mission}: plan {plan.id}: {_n(wp.shape[0], 'waypoint')}, {length:.1f} m in "
          f"{wp[-1, 3] - wp[0, 3]:.2f} s, max_speed {plan.max_speed:g} m/s, priority {plan.priority}; wrote {dest}")
    return EXIT_OK


def cmd_export(args: argparse.Namespace) -> int:
    """``utm4d export PLANS --format qgc|geojson -o OUT``: plans for QGroundControl or GIS tools."""
    from pathlib import Path

    from . import geojson, qgc
    from .plans import atomic_write

    plans = load(args.plans).plans
    origin = parse_origin(args.origin)
    out = Path(args.out)
    if args.format == "qgc":
        if len(plans) > 1 and (out.suffix == ".plan" or (out.exists() and not out.is_dir())):
            raise UsageError(f"-o: {_n(len(plans), 'plan')} make one .plan each: give a directory, not {args.out!r}")
        if len(plans) == 1 and out.suffix not in ("", ".plan") and not out.is_dir():
            raise UsageError(f"-o: expected OUT.plan or a directory, got {args.out!r}")
        try:
            files = qgc.write_mission(plans, out, origin)
        except OSError as e:
            return fail(f"{out}: cannot write: {e.strerror or e}", EXIT_FAIL)
    else:
        if out.is_dir():
            raise UsageError(f"-o: {args.out} is a directory; expected a file such as plans.geojson")
        fc = geojson.collection([geojson.plan_feature(p, origin) for p in plans])
        try:
            files = atomic_write({out: geojson.dumps(fc)})
        except OSError as e:
            return fail(f"{out}: cannot write: {e.strerror or e}", EXIT_FAIL)
    names = ", ".join(str(f) for f in files[:3]) + (", ..." if len(files) > 3 else "")
    print(f"wrote {_n(len(files), 'file')} ({args.format}, {_n(len(plans), 'plan')}): {names}")
    return EXIT_OK


# ---------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = Parser(
        prog="utm4d", description="U-space tactical conflict management with 4D trajectories",
        epilog="Exit codes: 0 ok, 1 failed at run time, 2 bad input or option (one line on stderr), "
               "3 no vehicle (fly), 130 interrupted; `utm4d COMMAND --help` for each command.",
    )
    parser.add_argument("--version", action="version", version=f"utm4d {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name: str, handler: Callable[[argparse.Namespace], int], help: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help, description=help)
        p.set_defaults(handler=handler)
        return p

    # -- detect / resolve / bench (core) -------------------------------------------------------
    p = add("detect", cmd_detect, "detect conflicts between 4D plans (exit 0 whether or not any are found)")
    _add_monitoring_options(p)
    p.add_argument("--geojson", metavar="OUT", default=None,
                   help="also write the plans and the conflict points (distance, time) as GeoJSON (WGS-84)")
    _add_zone_options(p)

    p = add("resolve", cmd_resolve, "detect and resolve conflicts; write revised plans")
    _add_monitoring_options(p)
    p.add_argument("--direction", choices=["joint", "horizontal", "vertical"], default="joint",
                   help="pushes allowed (default joint: along the joining line, then across the relative "
                        "motion, horizontally, vertically; horizontal/vertical: only those)")
    _add_altitude_options(p)
    _add_zone_options(p, resolve=True)
    p.add_argument("--method", choices=["geometric", "timeshift"], default="geometric",
                   help="geometric (default); timeshift: the paper's baseline [22] (waypoint rule)")
    p.add_argument("--clearance", type=NONNEGATIVE, default=0.5, metavar="M",
                   help="continuous mode: revisions aim this far beyond delta + margin, m (default 0.5)")
    p.add_argument("--max-iterations", type=int, default=None,
                   help="resolution rounds at most (default 200 continuous, 100 waypoint rule)")
    p.add_argument("--budget", type=POSITIVE_S, default=45.0, metavar="S",
                   help="continuous mode: stop after S s of resolving (the default keeps the whole command within a minute), "
                        "write the best plans so far and report "
                        "every pair still in loss (default %(default)g)")
    p.add_argument("--layers", type=int, default=4, metavar="N",
                   help="continuous mode: altitude layers by heading for crossing and head-on flows, N sectors "
                        "(default %(default)s; 0 off)")
    p.add_argument("--max-hold", type=NONNEGATIVE, default=3600.0, metavar="S",
                   help="continuous mode: longest ground hold that sequences take-offs and landings at a shared "
                        "pad (the scenario's pads:, else found), s (default %(default)g; 0: no ground holds)")
    p.add_argument("--dynamics", choices=["px4", "max-speed"], default="px4",
                   help="continuous mode: what a push may ask of a drone: px4 (default): within max_speed and "
                        "PX4's climb and descent rates (80 %%), acceleration and jerk limits (MPC_*, defaults), "
                        "plans a multicopter flies as planned; max-speed: the paper's rule, max_speed only")
    p.add_argument("-o", "--out", dest="out_dir", required=True, metavar="OUT_DIR",
                   help="output directory: OUT_DIR/<id>.yaml per plan (created; written only if all input is valid)")

    p = add("generate", cmd_generate, "write structured traffic: corridors, a delivery depot, mixed speeds")
    p.add_argument("kind", choices=["corridor", "depot", "mixed"],
                   help="corridor: 4 crossing corridors, both ways, 8-12 m/s; depot: deliveries from one pad, one "
                        "every ~6 s; mixed: random legs at 2-18 m/s in a 4 km box (delta 50 m, tau 5 s)")
    p.add_argument("n", type=int, metavar="N", help="number of plans")
    p.add_argument("--seed", type=int, default=0, help="random seed (default %(default)s)")
    p.add_argument("-o", "--out", required=True, metavar="FILE", help="scenario file to write (.yaml or .json)")

    p = add("simulate", cmd_simulate, "fly a whole traffic in fast time (batch follower and PX4-like vehicles) and "
                                      "count the flown losses of separation, per policy")
    p.add_argument("traffic", metavar="TRAFFIC", help="scenario file (plans, params: delta, tau), e.g. from utm4d generate")
    p.add_argument("--policy", choices=["filed", "resolved", "hub", "resolved+hub", "all"], default="all",
                   help="filed: plans as filed; resolved: utm4d resolve's plans, before take-off; hub: the hub "
                        "(utm4d serve's service, on a virtual clock) in the loop; resolved+hub: both; all (default)")
    p.add_argument("--delta", type=POSITIVE_M, default=None, help="safety distance, m (default: the scenario's)")
    p.add_argument("--tau", type=POSITIVE_S, default=None, help="tau, s (default: the scenario's)")
    p.add_argument("--cell", default=None, help=argparse.SUPPRESS)
    p.add_argument("--takeoff-delay", type=NONNEGATIVE, default=0.0, metavar="S",
                   help="each drone ready U(0, S) s late (default 0)")
    p.add_argument("--wind", type=NONNEGATIVE, default=0.0, metavar="M/S", help="mean wind with gusts (default 0)")
    p.add_argument("--spread", type=NONNEGATIVE, default=0.0, metavar="F",
                   help="vehicles' response parameters each x U(1-F, 1+F) (default 0)")
    p.add_argument("--seed", type=int, default=0, help="perturbations' and vehicles' random seed (default 0)")
    p.add_argument("--telemetry-loss", type=NONNEGATIVE, default=0.0, metavar="F",
                   help="hub policy: fraction of telemetry frames lost (default 0)")
    p.add_argument("--latency", type=NONNEGATIVE, default=0.0, metavar="S",
                   help="hub policy: one-way link latency, every message (default 0)")
    p.add_argument("--dropout", type=NONNEGATIVE, default=0.0, metavar="F",
                   help="hub policy: fraction of drones whose link goes down for good mid-flight (default 0)")
    p.add_argument("--ignore-revisions", type=NONNEGATIVE, default=0.0, metavar="F",
                   help="hub policy: fraction of non-conforming drones that ignore every revision (default 0)")
    p.add_argument("--off-plan", type=NONNEGATIVE, default=0.0, metavar="F",
                   help="hub policy: fraction of drones that leave their plan mid-flight and fly straight on, "
                        "deaf to revisions (default 0)")
    p.add_argument("--margin", type=NONNEGATIVE, default=None, metavar="M",
                   help="hub policy: the hub's tracking margin, m (default: utm4d serve's)")
    p.add_argument("--entry", choices=["inflight", "hover"], default="inflight",
                   help="inflight (default): each drone enters at its plan's start already cruising its first "
                        "segment, and leaves past its last waypoint (traffic in the air); hover: as utm4d fly, it "
                        "holds its first waypoint, flies a flying start (outside its plan) and hovers at the end")
    p.add_argument("--rate", type=POSITIVE, default=20.0, metavar="HZ", help="follower rate (default 20 Hz)")
    p.add_argument("--sample", type=POSITIVE, default=2.0, metavar="HZ",
                   help="tracks recorded at this rate, the losses' input (default 2 Hz)")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="write DIR/simulate.json and DIR/tracks_<policy>.npz (t, pos, air, ids: the true tracks)")
    p.add_argument("--json", action="store_true", help="the report as JSON on stdout")

    p = add("bench", cmd_bench, "scalability benchmark (paper section 4.1)")
    p.add_argument("--battery", choices=["uavs", "horizon", "scale", "density", "zones", "structured", "simulate"],
                   default="uavs",
                   help="uavs / horizon: the paper's Figs. 11-12; scale: 10^3-10^5 UAVs at the paper's density; "
                        "density: 1x, 4x, 16x that density, which resolver leaves losses of the flown paths; "
                        "zones: 10^3 UAVs x 100 and 10^4 x 1000 prohibited zones; structured: corridors, a "
                        "delivery depot, mixed speeds; simulate: the traffic flown in fast time (default uavs)")
    p.add_argument("--repeat", "--seeds", dest="repeat", type=_positive_int, default=None,
                   help="seeds (runs) per point, median reported (default 20 uavs/horizon, 3 scale, 5 density/zones)")
    p.add_argument("--seed", type=int, default=None, help="first random seed (default 0; structured 100)")
    p.add_argument("--quick", action="store_true", help="fewer and smaller points: a smoke test of a few seconds")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout (every raw sample)")
    p.add_argument("--plot", metavar="DIR", default=None, help="write PNG plots and the JSON here")
    p.add_argument("--max-uavs", type=int, default=None, help="skip points above N UAVs (scale: >= 1000000 adds a 500 km point)")
    p.add_argument("--density", type=POSITIVE, default=None,
                   help="scale battery: UAVs per km^2 (default 4, the paper's 100 UAVs in 5 km x 5 km)")
    p.add_argument("--uavs", type=_positive_int, default=None, help="density battery: UAVs per scenario (default 2000)")
    p.add_argument("--densities", default=None, metavar="M,M,...",
                   help="density battery: multiples of the paper's density (default 1,4,16)")
    p.add_argument("--methods", default=None, metavar="NAME,...",
                   help="density battery: resolvers compared (default waypoint,timeshift,alternating,continuous)")
    p.add_argument("--timeshift-budget", type=POSITIVE_S, default=None,
                   help="wall-clock budget per time-shift run, s (default 20; scale 60; --quick 10 / 5)")
    p.add_argument("--exhaustive-budget", type=POSITIVE_S, default=None,
                   help="wall-clock budget per exhaustive detection, s (default 60; scale 120; --quick 10)")

    # -- track (follower, offline) ---------------------------------------------------------------
    p = add("track", cmd_track, "fly a plan offline with the 4D follower and a PX4-like vehicle model")
    p.add_argument("plan", metavar="PLAN", help=PLAN_HELP)
    from .follower import DEFAULT_FOLLOWER, FOLLOWERS

    p.add_argument("--follower", choices=FOLLOWERS, default=DEFAULT_FOLLOWER,
                   help=f"trajectory follower (default {DEFAULT_FOLLOWER})")
    p.add_argument("--lookahead", type=POSITIVE_M, default=None, help="look-ahead distance, m (default 1.5)")
    p.add_argument("--follower-option", action="append", default=None, metavar="NAME=VALUE",
                   help="a numeric option of the follower (repeatable; e.g. drag=0.5 for trajectory on "
                        "another airframe; the class docstrings in utm4d/follower.py list them)")
    p.add_argument("--rate", type=POSITIVE, default=20.0, help="follower rate, Hz (default 20)")
    p.add_argument("--wind", type=NONNEGATIVE, default=0.0, help="mean wind with gusts, m/s (default 0)")
    p.add_argument("--noise", type=NONNEGATIVE, default=0.0, help="GNSS position noise std, m (default 0)")
    p.add_argument("--vehicle", choices=["px4", "ideal"], default="px4",
                   help="PX4-calibrated model (default) or an instant velocity response")
    p.add_argument("--seed", type=int, default=0, help="random seed for drift, gusts and noise (default 0)")
    p.add_argument("--smooth", action="store_true", help="smooth (cubic Hermite) reference curve")
    p.add_argument("--log", metavar="CSV", default=None, help="write t,x,y,z,vx,vy,vz,cmd_vx,cmd_vy,cmd_vz")
    p.add_argument("--plot", metavar="DIR", default=None, help="write PNG plots like the paper's Fig. 13")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")

    # -- sim / fly (vehicles) ----------------------------------------------------------------------
    p = add("sim", cmd_sim, "mocked PX4 multicopters speaking MAVLink over UDP")
    p.add_argument("plans", nargs="*", metavar="PLANS",
                   help="plan files or directories: one vehicle per plan, at its first waypoint (none: --count vehicles)")
    p.add_argument("--count", type=int, default=None, help="vehicles without plans (default 1)")
    p.add_argument("--base-port", type=int, default=14540, help="instance i sends to 127.0.0.1:BASE+i (default 14540)")
    p.add_argument("--home", default=None, metavar="LAT,LON,ALT", help="home without plans (default PX4's)")
    p.add_argument("--wind", type=NONNEGATIVE, default=0.0, help="mean wind with gusts, m/s (default 0)")
    p.add_argument("--noise", type=NONNEGATIVE, default=0.0, help="GNSS position noise std, m (default 0)")
    p.add_argument("--seed", type=int, default=None, help="random seed (vehicle i uses SEED+i; default: random)")
    p.add_argument("--armable-after", type=NONNEGATIVE, default=1.0, help="s before pre-arm checks pass (default 1)")
    p.add_argument("--param", action="append", default=None, metavar="NAME=VALUE",
                   help="a PX4 parameter of every vehicle, e.g. MPC_LAND_SPEED=1.5 (repeatable; default PX4's)")
    p.add_argument("--print-homes", action="store_true", help="print 'instance port sysid lat lon alt' and exit")
    _add_log_level(p, "info")

    p = add("fly", cmd_fly, "fly one plan through MAVSDK offboard control")
    p.add_argument("plan", metavar="PLAN", help=PLAN_HELP)
    p.add_argument("--connect", default="udpin://0.0.0.0:14540",
                   help="MAVSDK connection URL (default udpin://0.0.0.0:14540, PX4 SITL instance 0)")
    p.add_argument("--hub", default=None, metavar="URL", help="UTM hub to register with")
    p.add_argument("--token", default=None, help="this drone's hub token (default: env UTM4D_TOKEN)")
    p.add_argument("--clearance-timeout", type=float, default=None, metavar="S",
                   help="with --hub: s to wait for the hub to accept the plan before take-off (default 30; "
                        "then exit 4, never airborne); a rejected plan exits 4 at once")
    p.add_argument("--start-at", default=None, metavar="ISO|+SECONDS",
                   help="plan t = 0 at this instant (default: the plan's start, else at the first waypoint)")
    p.add_argument("--follower", choices=FOLLOWERS, default=DEFAULT_FOLLOWER,
                   help=f"trajectory follower (default {DEFAULT_FOLLOWER})")
    p.add_argument("--lookahead", type=POSITIVE_M, default=None, help="look-ahead distance, m (default 1.5)")
    p.add_argument("--follower-option", action="append", default=None, metavar="NAME=VALUE",
                   help="a numeric option of the follower (repeatable; e.g. drag=0.5 for trajectory on "
                        "another airframe; the class docstrings in utm4d/follower.py list them)")
    p.add_argument("--connect-timeout", type=POSITIVE_S, default=30.0,
                   help="s to wait for a healthy, armable vehicle (default 30; then exit 3)")
    p.add_argument("--log", metavar="CSV", default=None, help="write t,x,y,z,vx,vy,vz,cmd_vx,cmd_vy,cmd_vz")
    p.add_argument("--plot", metavar="DIR", default=None, help="write PNG plots like the paper's Fig. 13")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    _add_status_every(p, "phase, plan time, time error; on stderr")
    _add_log_level(p, "info")

    # -- serve / demo (hub) ------------------------------------------------------------------------
    p = add("serve", cmd_serve, "run the UTM hub")
    p.add_argument("--host", default="127.0.0.1", help="listen address (default loopback)")
    p.add_argument("--port", type=int, default=8765, help="TCP port (default 8765)")
    p.add_argument("--delta", type=POSITIVE_M, default=None, help="safety distance, m (default 50)")
    p.add_argument("--tau", type=POSITIVE_S, default=None, help="monitoring period and waypoint spacing, s (default 5)")
    p.add_argument("--horizon", type=float, default=60.0, help="monitoring horizon, s (default 60)")
    p.add_argument("--cell", default=None, help="cell size DX or DX,DY,DZ, m (default max(delta+margin, tau*v_max))")
    p.add_argument("--freeze", type=float, default=None, help="never move waypoints closer in time than this, s (default 2 tau)")
    p.add_argument("--margin", type=float, default=None, help="tracking margin added to delta when resolving, m (default 2)")
    p.add_argument("--clearance", type=float, default=None, metavar="M",
                   help="hysteresis: resolve pairs predicted below delta + margin - M, to delta + margin + M "
                        "(default min(0.5, margin / 4))")
    p.add_argument("--mode", choices=["continuous", "waypoint"], default="continuous",
                   help="continuous (default): keep the interpolated plans apart between waypoints too; "
                        "waypoint: the paper's waypoint rule only")
    p.add_argument("--direction", choices=["joint", "horizontal", "vertical"], default="joint",
                   help="how revisions push waypoints apart (default joint: along the line joining them)")
    _add_altitude_options(p)
    p.add_argument("--db", default="utm4d-hub.sqlite", help="SQLite journal (default ./utm4d-hub.sqlite)")
    p.add_argument("--tokens", default="utm4d-tokens.yaml",
                   help="YAML `drone_id: token` or `drone_id: {token, priority, max_speed}`, the authority "
                        "(default ./utm4d-tokens.yaml, created if missing)")
    p.add_argument("--add-drone", action="append", metavar="ID", help="add a drone to the tokens file, print its token, exit")
    p.add_argument("--priority", type=int, default=None,
                   help="with --add-drone: the priority the authority grants it (default: as declared, capped)")
    p.add_argument("--max-speed", type=float, default=None, metavar="V",
                   help="with --add-drone: the max speed (m/s) the authority allows it (default: as declared)")
    p.add_argument("--max-declared-priority", type=int, default=0, metavar="P",
                   help="cap on the priority a drone declares when its tokens entry gives none (default 0)")
    p.add_argument("--retention", type=float, default=300.0, metavar="S",
                   help="s a drone whose plan is over and whose link is gone stays in memory (default 300; "
                        "the journal keeps everything)")
    p.add_argument("--read-token", default=None, metavar="TOKEN",
                   help="require `Authorization: Bearer TOKEN` on the read API (or env UTM4D_READ_TOKEN)")
    p.add_argument("--lost-after", type=float, default=3.0, metavar="S",
                   help="a drone silent this long is lost: monitored on its extrapolated plan, never revised (default 3)")
    p.add_argument("--conformance-distance", type=float, default=None, metavar="M",
                   help="non-conforming beyond this distance from its plan, m (default max(2 margin, delta/2))")
    p.add_argument("--conformance-offset", type=float, default=None, metavar="S",
                   help="non-conforming beyond this schedule offset, s (default 2 tau)")
    p.add_argument("--rate-limit", type=float, default=20.0, metavar="N",
                   help="frames/s per drone link; a flood of 2N dropped frames closes it (default 20)")
    p.add_argument("--zones", action="append", metavar="FILE", default=None,
                   help="UAS geographical zones, ED-269 JSON or GeoJSON (repeatable), watched: an edited file "
                        "replaces them (so does PUT /zones); revisions keep out of active prohibited ones")
    p.add_argument("--zone-buffer", type=float, default=None, metavar="M",
                   help="revisions keep this far from prohibited zones, m (default delta + margin)")
    p.add_argument("--bus", default=None, metavar="nats://HOST:PORT",
                   help="run as one component of a cluster over NATS JetStream (with --role; see docs/cluster.md)")
    p.add_argument("--role", choices=["gateway", "monitor"], default=None,
                   help="with --bus: gateway (drone links, read API, live page) or monitor (tiles, the cycle)")
    p.add_argument("--id", default=None, help="with --bus: this member's id, unique in the cluster (default host-pid)")
    _add_cluster_options(p)
    _add_log_level(p, "info")

    p = add("cluster", cmd_cluster, "run a cluster on this machine: NATS JetStream, gateways and monitors")
    p.add_argument("--data-dir", default="utm4d-cluster", metavar="DIR",
                   help="NATS store, logs and cluster.json (default ./utm4d-cluster)")
    p.add_argument("--gateways", type=int, default=2, metavar="G", help="gateways on --port, --port+1, ... (default 2)")
    p.add_argument("--monitors", type=int, default=2, metavar="M", help="monitors (default 2)")
    p.add_argument("--host", default="127.0.0.1", help="gateways' listen address (default loopback)")
    p.add_argument("--port", type=int, default=8765, help="first gateway's TCP port (default 8765)")
    p.add_argument("--nats-port", type=int, default=0, help="NATS client port on loopback (default 0: a free one)")
    p.add_argument("--delta", type=float, default=DEFAULT_DELTA, help=f"safety distance, m (default {DEFAULT_DELTA:g})")
    p.add_argument("--tau", type=float, default=DEFAULT_TAU, help=f"monitoring period, s (default {DEFAULT_TAU:g})")
    p.add_argument("--horizon", type=float, default=60.0, help="monitoring horizon, s (default 60)")
    p.add_argument("--margin", type=float, default=None, help="tracking margin, m (default 2)")
    p.add_argument("--freeze", type=float, default=None, help="freeze window, s (default 2 tau)")
    p.add_argument("--mode", choices=["continuous", "waypoint"], default="continuous", help="as for serve (default continuous)")
    p.add_argument("--direction", choices=["joint", "horizontal", "vertical"], default="joint", help="as for serve (default joint)")
    p.add_argument("--lost-after", type=float, default=3.0, metavar="S", help="as for serve (default 3)")
    p.add_argument("--tokens", default="utm4d-tokens.yaml", help="the authority's tokens file, shared by the gateways "
                   "(default ./utm4d-tokens.yaml; add drones with `utm4d serve --tokens FILE --add-drone ID`)")
    _add_cluster_options(p)
    _add_log_level(p, "info")

    p = add("demo", cmd_demo, "hub + three mocked PX4 drones in one process: the paper's in-flight tests")
    p.add_argument("--scenario", type=int, choices=[1, 2, 3, 4], default=2,
                   help="1: two drones (Fig. 14); 2: three drones (Fig. 15, default); "
                        "3: uav0 at constant speed, no re-resolution (Fig. 16); "
                        "4: the ring, eight drones through one point at one instant (flightplans/ring.yaml)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout (live lines on stderr)")
    p.add_argument("--plot", metavar="DIR", default=None, help="write Fig. 14-16 like PNGs, the JSON and flight CSVs here")
    p.add_argument("--seed", type=int, default=0, help="mock vehicles' random seed (default 0)")
    p.add_argument("--follower", choices=FOLLOWERS, default=None,
                   help=f"the 4D follower of the drones (default {DEFAULT_FOLLOWER}; scenario 3's uav0 flies constant)")
    p.add_argument("--serve", action="store_true",
                   help="print the live page's URL and keep the hub up after the run (replay) until Ctrl-C")
    p.add_argument("--px4", metavar="DIR", default=None,
                   help="fly real PX4 SITL SIH instances from this build folder (bin/px4, etc/) instead of the mock")
    _add_status_every(p, "each drone's phase, time error, nearest drone; with the live lines")
    _add_log_level(p, "warning")

    # -- import / export (interop) -----------------------------------------------------------------
    from .qgc import MAX_SPEED_FACTOR

    p = add("import", cmd_import, "make a utm4d plan from a QGroundControl mission (.plan)")
    p.add_argument("mission", metavar="MISSION.plan", help="a QGroundControl plan file (JSON, fileType Plan)")
    p.add_argument("-o", "--out", dest="out", required=True, metavar="PLAN.yaml",
                   help="the plan file to write (.yaml, .yml or .json; a directory: DIR/<id>.yaml)")
    p.add_argument("--id", default=None, help="plan id (default: the utm4d block of a file utm4d exported, "
                   "else the mission file's name made into an id)")
    p.add_argument("--priority", type=int, default=None, help="plan priority, larger wins (default 0)")
    p.add_argument("--max-speed", type=POSITIVE, default=None, metavar="V",
                   help=f"the drone's max speed, m/s (default {MAX_SPEED_FACTOR:g} x the fastest leg)")
    p.add_argument("--speed", type=POSITIVE, default=None, metavar="V",
                   help="speed of the legs before any DO_CHANGE_SPEED, m/s (default: the mission's hoverSpeed)")
    p.add_argument("--start", default=None, metavar="ISO",
                   help="absolute time of plan t = 0, e.g. 2026-12-15T10:00:00Z (default: none)")

    p = add("export", cmd_export, "write plans for QGroundControl (.plan) or GIS tools (GeoJSON)")
    p.add_argument("plans", nargs="+", metavar="PLANS", help=PLANS_HELP)
    p.add_argument("--format", choices=["qgc", "geojson"], required=True,
                   help="qgc: one QGroundControl .plan per plan; geojson: one FeatureCollection, a "
                        "LineString per plan with its times (WGS-84)")
    p.add_argument("-o", "--out", dest="out", required=True, metavar="OUT",
                   help="qgc: OUT.plan (one plan) or a directory (OUT/<id>.plan); geojson: OUT.geojson")
    p.add_argument("--origin", default=None, metavar="LAT,LON[,ALT]",
                   help="geodetic origin for plans that have none (default: refuse such plans)")
    return parser


def _stdout_closed() -> int:
    """stdout's reader went away (``| head``): no traceback, no "Exception ignored" at exit."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):
        pass
    return EXIT_BROKEN_PIPE


def main(argv: Sequence[str] | None = None) -> int:
    from .arrays import tune_allocator

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version (0) or a bad option (2, one line already printed)
        return e.code if isinstance(e.code, int) else EXIT_BAD_INPUT
    tune_allocator()  # large numpy temporaries without page-fault storms (see its docstring)
    try:
        rc = int(args.handler(args) or 0)
        sys.stdout.flush()
        return rc
    except BrokenPipeError:
        return _stdout_closed()
    except PlanError as e:
        return fail(str(e))
    except UsageError as e:
        return fail(str(e))
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
