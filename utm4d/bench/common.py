"""What every benchmark battery shares: configuration, the timed cores, budgeted child processes,
medians, the machine and code identity, number formatting."""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import platform
import resource
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from .. import deconfliction, monitoring
from ..plans import Traffic
from ..scenarios import (
    PAPER_CELL,
    PAPER_HORIZON,
    PAPER_SAFETY_DISTANCE,
    PAPER_TAU,
    PAPER_WIDTH,
    SCALE_DENSITY,
    width_for_density,
)

OK, EXCEEDED, SKIPPED, ERROR = "ok", "exceeded_budget", "skipped", "error"
UNRESOLVED = "unresolved"  # finished but conflicts are left: never reached conflict-free
BATTERIES = ("uavs", "horizon", "scale", "density", "zones", "structured", "simulate")


# ----------------------------------------------------------------------------------------------
# Battery definitions


@dataclass
class BatteryConfig:
    """What one battery runs. Budgets are wall-clock seconds per sample for the slow baselines."""

    battery: str
    points: list[dict[str, float]]  # each: n_uavs, width, horizon
    repeat: int
    seed: int = 0
    safety_distance: float = PAPER_SAFETY_DISTANCE  # m
    tau: float = PAPER_TAU  # s
    cell: float = PAPER_CELL  # m (cubic cells)
    height: float = 200.0  # m
    timeshift_budget: float = 20.0  # s per sample
    exhaustive_budget: float = 60.0  # s per sample (scale battery; in-process elsewhere)
    point_budget: float = 900.0  # s per scale point (generation + all repeats), in a child
    quick: bool = False
    random_phase: bool = False  # plans start at uniform offsets in [0, tau) (scale, density)
    climb_fraction: float = 1.0  # share of climbing/descending plans (density: 0.3)
    methods: list[str] = field(default_factory=list)  # density battery: the resolvers compared


UAVS_N = [10, 20, 30, 40, 50, 60, 70, 80, 90, 100]
ZONES_POINTS = ((1000, 100), (10000, 1000))  # zones battery: (UAVs, prohibited zones) at the paper's density


HORIZONS = [100, 200, 300, 400, 500, 600, 700, 800, 900, 1000]


SCALE_N = [1_000, 10_000, 100_000]


SCALE_N_HUGE = 1_000_000  # 500 km box at the default density: only with max_uavs >= 10^6
DENSITY_MULTIPLES = [1, 4, 16]  # x the paper's 4 UAVs / km^2
DENSITY_UAVS = 2000
DENSITY_SEEDS = 5
DENSITY_METHODS = ["waypoint", "timeshift", "alternating", "continuous"]
STRUCTURED_POINTS = (("corridor", 100), ("corridor", 400), ("depot", 50), ("depot", 200),
                     ("mixed", 500), ("mixed", 2000))
STRUCTURED_QUICK = (("corridor", 40), ("depot", 15), ("mixed", 200))
SIMULATE_N = (500, 2000, 10_000)
SIMULATE_HUB_N = (500, 2000)  # the hub in the loop at these sizes too (10 000: ~15 min, by hand)
SIMULATE_SAFETY_N = 500  # drones of the safety part, at each density multiple and policy
SIMULATE_SAFETY_DENSITIES = (1, 4, 16)
SIMULATE_SEED = 31  # first seed of the simulate battery (the cases looked into while building: seeds 11 and 21)
SIMULATE_HORIZON = 300.0  # s of traffic (issue 27: 2 000 drones, 300 s)
STRUCTURED_SEED = 100  # the structured generators were developed on seeds 0-3: report on others


def make_config(
    battery: str,
    *,
    repeat: int | None = None,
    seed: int | None = None,
    quick: bool = False,
    max_uavs: int | None = None,
    timeshift_budget: float | None = None,
    exhaustive_budget: float | None = None,
    density: float | None = None,
    uavs: int | None = None,
    densities: list[float] | None = None,
    methods: list[str] | None = None,
) -> BatteryConfig:
    """The battery's points at the paper's parameters (``quick``: a few small points, seconds).

    ``density``: the scale battery's UAVs per km^2; ``uavs``, ``densities`` (multiples of the
    paper's 4 UAVs / km^2) and ``methods``: the density battery's.
    """
    random_phase, climb, chosen = False, 1.0, []
    if seed is None:
        seed = {"structured": STRUCTURED_SEED, "simulate": SIMULATE_SEED}.get(battery, 0)
    if battery == "uavs":
        ns = [10, 30] if quick else UAVS_N
        points = [dict(n_uavs=n, width=PAPER_WIDTH, horizon=PAPER_HORIZON) for n in ns]
        rep = 2 if quick else 20
        ts_budget, ex_budget = (10.0, 10.0) if quick else (20.0, 60.0)
    elif battery == "horizon":
        hs = [100, 200] if quick else HORIZONS
        points = [dict(n_uavs=30, width=PAPER_WIDTH, horizon=float(h)) for h in hs]
        rep = 2 if quick else 20
        ts_budget, ex_budget = (10.0, 10.0) if quick else (20.0, 60.0)
    elif battery == "scale":
        ns = [100, 400] if quick else list(SCALE_N)
        if max_uavs is not None:
            ns = [n for n in ns if n <= max_uavs]
            if not quick and max_uavs >= SCALE_N_HUGE:
                ns.append(SCALE_N_HUGE)
        rho = SCALE_DENSITY if density is None else density * 1e-6  # UAVs per m^2
        points = [dict(n_uavs=n, width=width_for_density(n, rho), horizon=PAPER_HORIZON) for n in ns]
        rep = 2 if quick else 3
        ts_budget, ex_budget = (5.0, 10.0) if quick else (60.0, 120.0)
        random_phase, climb = True, 0.3
    elif battery == "density":
        n = uavs if uavs is not None else (300 if quick else DENSITY_UAVS)
        if n < 2:
            raise ValueError("--uavs must be >= 2")
        mult = densities if densities is not None else ([1, 16] if quick else DENSITY_MULTIPLES)
        if not mult or any(not (m > 0 and math.isfinite(m)) for m in mult):
            raise ValueError("--densities: positive multiples of the paper's density")
        points = [dict(n_uavs=n, width=width_for_density(n, SCALE_DENSITY * m), horizon=PAPER_HORIZON,
                       density_multiple=float(m)) for m in mult]
        rep = 2 if quick else DENSITY_SEEDS
        ts_budget, ex_budget = (10.0, 10.0) if quick else (60.0, 60.0)
        random_phase, climb = True, 0.3
        chosen = list(methods) if methods else list(DENSITY_METHODS)
        unknown = [m for m in chosen if m not in DENSITY_METHODS]
        if unknown:
            raise ValueError(f"--methods: unknown {', '.join(unknown)} (choose from {', '.join(DENSITY_METHODS)})")
    elif battery == "zones":
        pairs = [(300, 30), (1000, 100)] if quick else list(ZONES_POINTS)
        if max_uavs is not None:
            pairs = [q for q in pairs if q[0] <= max_uavs]
        points = [dict(n_uavs=n, n_zones=z, width=width_for_density(n, SCALE_DENSITY), horizon=PAPER_HORIZON)
                  for n, z in pairs]
        rep = 2 if quick else 5
        ts_budget, ex_budget = 10.0, 10.0
    elif battery == "structured":  # issue 26: corridors, a depot, mixed speeds (bench.structured)
        points = [dict(kind=k, n_uavs=n) for k, n in (STRUCTURED_QUICK if quick else STRUCTURED_POINTS)]
        rep = 1 if quick else 3
        ts_budget, ex_budget = 10.0, 10.0
    elif battery == "simulate":  # issue 27: fast-time flight of the whole traffic (bench.simulate)
        ns = (100, 300) if quick else SIMULATE_N
        hub_ns = (100,) if quick else SIMULATE_HUB_N
        if max_uavs is not None:
            ns = [n for n in ns if n <= max_uavs]
            hub_ns = [n for n in hub_ns if n <= max_uavs]
        points = [dict(part="speed", policy="filed", n_uavs=n, width=width_for_density(n, SCALE_DENSITY),
                       horizon=SIMULATE_HORIZON) for n in ns]
        points += [dict(part="speed", policy="hub", n_uavs=n, width=width_for_density(n, SCALE_DENSITY),
                        horizon=SIMULATE_HORIZON) for n in hub_ns]
        n_safe = 100 if quick else SIMULATE_SAFETY_N
        mult = densities if densities is not None else ((1, 16) if quick else SIMULATE_SAFETY_DENSITIES)
        points += [dict(part="safety", policy=pol, n_uavs=n_safe, density_multiple=float(m_),
                        width=width_for_density(n_safe, SCALE_DENSITY * m_), horizon=SIMULATE_HORIZON)
                   for m_ in mult for pol in ("filed", "resolved", "hub", "resolved+hub")]
        rep = 1
        ts_budget, ex_budget = 10.0, 10.0
    else:
        raise ValueError(f"unknown battery {battery!r}")
    if battery not in ("scale", "density", "zones", "simulate") and max_uavs is not None:
        points = [p for p in points if p["n_uavs"] <= max_uavs]
    if repeat is not None:
        if repeat < 1:
            raise ValueError("--repeat must be >= 1")
        rep = repeat
    return BatteryConfig(
        battery=battery,
        points=points,
        repeat=rep,
        seed=seed,
        timeshift_budget=ts_budget if timeshift_budget is None else float(timeshift_budget),
        exhaustive_budget=ex_budget if exhaustive_budget is None else float(exhaustive_budget),
        quick=quick,
        random_phase=random_phase,
        climb_fraction=climb,
        methods=chosen,
    )


# ----------------------------------------------------------------------------------------------
# The numeric cores under test


def _cell3(cell: float) -> tuple[float, float, float]:
    return (float(cell),) * 3


def detect_grid(points: np.ndarray, owner: np.ndarray, delta: float, tau: float, cell: float) -> np.ndarray:
    return monitoring.detect_grid(points, owner, delta, tau, _cell3(cell))


def detect_exhaustive(points: np.ndarray, owner: np.ndarray, delta: float, tau: float) -> np.ndarray:
    return monitoring.detect_exhaustive(points, owner, delta, tau)  # chunked: bounded memory


def resolve_geometric(traffic: Traffic, delta: float, tau: float, cell: float):
    return deconfliction.resolve_geometric(traffic, delta, tau, cell=_cell3(cell))


def resolve_timeshift(traffic: Traffic, delta: float, tau: float, cell: float):
    return deconfliction.resolve_timeshift(traffic, delta, tau, cell=_cell3(cell))


def mean_deviation(traffic: Traffic, resolution: Any) -> float:
    """Mean 3D distance (m) of original waypoints to the revised plans at the same times."""
    return float(deconfliction.mean_deviation(traffic, resolution))


def revised_owner(traffic: Traffic, resolution: Any) -> np.ndarray:
    """Plan index of every row of ``resolution.points`` (the time shift inserts hover rows)."""
    offsets = getattr(resolution, "offsets", None)
    if offsets is None:
        return traffic.owner
    return np.repeat(np.arange(traffic.n_plans, dtype=np.int64), np.diff(offsets))


def continuous_pairs(traffic: Traffic, delta: float, tau: float, cell: float) -> np.ndarray:
    """Plan pairs (a < b) whose linearly interpolated plans come closer than delta (exact CPA)."""
    res = monitoring.detect_continuous(traffic.points, traffic.owner, traffic.offsets, delta, tau, _cell3(cell))
    return np.asarray(res.plan_pairs(), dtype=np.int64).reshape(-1, 2)


def plan_pairs(pairs: np.ndarray, owner: np.ndarray) -> np.ndarray:
    """Unique plan-index pairs (a < b) of waypoint-pair conflicts."""
    if len(pairs) == 0:
        return np.empty((0, 2), dtype=np.int64)
    pp = np.sort(owner[np.asarray(pairs)], axis=1)
    return np.unique(pp, axis=0)


def _count_set_diff(a: np.ndarray, b: np.ndarray) -> int:
    """Rows of ``a`` (K, 2) not in ``b``."""
    if len(a) == 0:
        return 0
    if len(b) == 0:
        return int(len(a))
    key = lambda x: x[:, 0].astype(np.int64) * (1 << 32) + x[:, 1]  # noqa: E731
    return int((~np.isin(key(a), key(b))).sum())


# ----------------------------------------------------------------------------------------------
# Budgeted child processes (the slow baselines, and clean peak-memory measurement)


def _child_main(conn, fn: Callable[..., dict], args: tuple) -> None:
    try:
        out = fn(*args)
        conn.send((OK, out))
    except BaseException as e:  # noqa: BLE001 - report anything to the parent, one line
        conn.send((ERROR, f"{type(e).__name__}: {e}".splitlines()[0][:300]))
    finally:
        conn.close()


def run_budgeted(fn: Callable[..., dict], args: tuple, budget_s: float, start_method: str = "fork"):
    """Run ``fn(*args)`` in a child process; kill it after ``budget_s`` seconds of wall time.

    Returns ``(status, result)`` with status ``ok`` (result = fn's dict), ``exceeded_budget``
    (result None) or ``error`` (result = one-line message). The child is always reaped here.
    """
    ctx = mp.get_context(start_method)
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child_main, args=(send, fn, args), daemon=True)
    proc.start()
    send.close()
    try:
        if recv.poll(budget_s):
            try:
                status, out = recv.recv()
            except EOFError:
                proc.join(5)
                status, out = ERROR, f"child process died (exit code {proc.exitcode})"
        else:
            status, out = EXCEEDED, None
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join()
        recv.close()
    if status == OK and isinstance(out, dict):
        if out.get("seconds", 0.0) > budget_s:
            status = EXCEEDED
        elif out.get("remaining", 0) > 0:
            status = UNRESOLVED
    return status, out


def _timeshift_task(traffic: Traffic, delta: float, tau: float, cell: float) -> dict:
    t0 = time.perf_counter()
    res = resolve_timeshift(traffic, delta, tau, cell)
    seconds = time.perf_counter() - t0
    remaining = len(detect_grid(res.points, revised_owner(traffic, res), delta, tau, cell))
    return {
        "seconds": seconds,
        "iterations": int(res.iterations),
        "remaining": int(remaining),
        "unresolved": len(res.unresolved),
        "mean_deviation_m": mean_deviation(traffic, res),
    }


def _exhaustive_task(points: np.ndarray, owner: np.ndarray, delta: float, tau: float, cell: float) -> dict:
    t0 = time.perf_counter()
    ex = detect_exhaustive(points, owner, delta, tau)
    seconds = time.perf_counter() - t0
    grid = detect_grid(points, owner, delta, tau, cell)
    return {"seconds": seconds, "conflicts": int(len(ex)), "agree": bool(np.array_equal(ex, grid))}


def _maxrss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


# ----------------------------------------------------------------------------------------------
# Medians


def _median(values: Iterable[float | None]) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.median(v)) if v else None


def _median_budgeted(samples: list[dict], prefix: str, budget: float) -> dict:
    """Median of ``<prefix>_s`` where exceeded or unresolved samples count as +inf.

    Such runs never reached conflict-free within the budget, so they are slower than any that did;
    dropping them would flatter the baseline.
    """
    st = [s.get(f"{prefix}_status") for s in samples]
    run = [s for s in samples if s.get(f"{prefix}_status") in (OK, EXCEEDED, UNRESOLVED)]
    out: dict[str, Any] = {
        f"{prefix}_runs": len(run),
        f"{prefix}_exceeded": st.count(EXCEEDED),
        f"{prefix}_unresolved": st.count(UNRESOLVED),
    }
    if not run:
        out[f"{prefix}_status"] = SKIPPED if SKIPPED in st else (ERROR if ERROR in st else SKIPPED)
        out[f"{prefix}_s"] = None
        return out
    vals = [s[f"{prefix}_s"] if s[f"{prefix}_status"] == OK else math.inf for s in run]
    med = float(np.median(vals))
    if math.isinf(med):
        out[f"{prefix}_status"] = EXCEEDED if st.count(EXCEEDED) >= st.count(UNRESOLVED) else UNRESOLVED
        out[f"{prefix}_s"] = None
        if out[f"{prefix}_status"] == EXCEEDED:
            out[f"{prefix}_s_lower_bound"] = budget
    else:
        out[f"{prefix}_status"] = OK
        out[f"{prefix}_s"] = med
    return out


def _ratio_median(samples: list[dict], num: str, den: str) -> float | None:
    r = [s[num] / s[den] for s in samples if s.get(num) is not None and s.get(den) not in (None, 0.0)]
    return float(np.median(r)) if r else None


# ----------------------------------------------------------------------------------------------
# Machine, code, formatting


def machine_info() -> dict[str, Any]:
    return {
        "cpu_count": os.cpu_count(),
        "cpu": _cpu_model(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "platform": platform.platform(),
        "load_average_1m_at_start": os.getloadavg()[0],
    }


def _cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def code_versions() -> dict[str, str]:
    """sha256 (first 12 hex) of the measured packages' sources as loaded, so a result names the code
    it timed."""
    import hashlib

    out = {}
    for mod in (monitoring, deconfliction, sys.modules[__package__]):
        h = hashlib.sha256()
        try:
            for f in sorted(Path(mod.__file__).parent.glob("*.py")):
                h.update(f.name.encode())
                h.update(f.read_bytes())
            out[mod.__name__] = h.hexdigest()[:12]
        except OSError:
            out[mod.__name__] = "unknown"
    return out


def _fmt(v: Any, unit: str = "") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        if unit == "s":
            return f"{v * 1e3:.2f}ms" if v < 1 else f"{v:.2f}s"
        return f"{v:.0f}" if abs(v) >= 1000 else f"{v:.3g}"
    return str(v)


def _ts(med: dict, name: str = "timeshift") -> str:
    st = med.get(f"{name}_status")
    if st == OK:
        return _fmt(med[f"{name}_s"], "s")
    if st == EXCEEDED:
        return f">{med[f'{name}_s_lower_bound']:g}s"
    return st or "-"
