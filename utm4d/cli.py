"""The ``utm4d`` command line: one ``cmd_<name>(args) -> int`` per subcommand.

Exit codes: 0 ok, 1 failure at run time, 2 bad input (one line on stderr naming file, plan, field,
index), 3 vehicle not found / not armable in time.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Callable, Sequence

from .plans import PlanError, Scenario, load_plans

EXIT_OK, EXIT_FAIL, EXIT_BAD_INPUT, EXIT_NO_VEHICLE = 0, 1, 2, 3
DEFAULT_DELTA = 50.0  # m, the paper's scalability analysis
DEFAULT_TAU = 5.0  # s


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
    return (vals[0], vals[1], vals[2])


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
    if delta <= 0 or tau <= 0:
        raise UsageError("--delta and --tau must be positive")
    return float(delta), float(tau), cell


def _add_monitoring_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("plans", nargs="+", metavar="PLANS", help="plan files, scenario files or directories")
    p.add_argument("--delta", type=float, default=None, help="safety distance, m (default 50)")
    p.add_argument("--tau", type=float, default=None, help="inter-waypoint period, s (default 5)")
    p.add_argument("--cell", default=None, help="cell size DX or DX,DY,DZ, m (default max(delta, tau*v_max))")
    p.add_argument(
        "--mode", choices=["waypoint", "continuous", "exhaustive"], default="waypoint", help="detector"
    )
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")


# ---------------------------------------------------------------------------------------------
# Subcommands (each owned by the module it wraps)


def cmd_detect(args: argparse.Namespace) -> int:
    raise NotImplementedError("detect")


def cmd_resolve(args: argparse.Namespace) -> int:
    raise NotImplementedError("resolve")


def cmd_bench(args: argparse.Namespace) -> int:
    raise NotImplementedError("bench")


def cmd_track(args: argparse.Namespace) -> int:
    raise NotImplementedError("track")


def cmd_sim(args: argparse.Namespace) -> int:
    raise NotImplementedError("sim")


def cmd_fly(args: argparse.Namespace) -> int:
    raise NotImplementedError("fly")


def cmd_serve(args: argparse.Namespace) -> int:
    raise NotImplementedError("serve")


def cmd_demo(args: argparse.Namespace) -> int:
    raise NotImplementedError("demo")


# ---------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="utm4d", description="U-space tactical conflict management with 4D trajectories"
    )
    parser.add_argument("--version", action="version", version=f"utm4d {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name: str, handler: Callable[[argparse.Namespace], int], help: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help, description=help)
        p.set_defaults(handler=handler)
        return p

    # -- detect / resolve / bench (core) -------------------------------------------------------
    p = add("detect", cmd_detect, "detect conflicts between 4D plans")
    _add_monitoring_options(p)

    p = add("resolve", cmd_resolve, "detect and resolve conflicts; write revised plans")
    _add_monitoring_options(p)
    p.add_argument("--direction", choices=["joint", "horizontal", "vertical"], default="joint")
    p.add_argument("--method", choices=["geometric", "timeshift"], default="geometric")
    p.add_argument("--max-iterations", type=int, default=100, help="monitoring/resolution rounds")
    p.add_argument("-o", "--out", dest="out_dir", required=True, metavar="OUT_DIR", help="output directory")

    p = add("bench", cmd_bench, "scalability benchmark (paper section 4.1)")
    p.add_argument("--battery", choices=["uavs", "horizon", "scale"], default="uavs")
    p.add_argument("--repeat", type=int, default=None, help="runs per point (median reported)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="fewer and smaller points (smoke test)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plot", metavar="DIR", default=None, help="write PNG plots and the JSON here")

    # -- track (follower, offline) ---------------------------------------------------------------
    p = add("track", cmd_track, "fly a plan offline with the 4D follower and a PX4-like vehicle model")
    p.add_argument("plan", metavar="PLAN")

    # -- sim / fly (vehicles) ----------------------------------------------------------------------
    p = add("sim", cmd_sim, "mocked PX4 multicopters speaking MAVLink over UDP")

    p = add("fly", cmd_fly, "fly one plan through MAVSDK offboard control")

    # -- serve / demo (hub) ------------------------------------------------------------------------
    p = add("serve", cmd_serve, "run the UTM hub")

    p = add("demo", cmd_demo, "hub + three mocked PX4 drones in one process: the paper's in-flight tests")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except PlanError as e:
        return fail(str(e))
    except UsageError as e:
        return fail(str(e))
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
