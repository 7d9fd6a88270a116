"""What every resolver shares: results, unresolved reports, detectors, small array helpers."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from .. import monitoring
from ..arrays import unique_sorted  # noqa: F401  (re-exported for the resolvers)
from ..plans import Traffic

Detector = Callable[[np.ndarray, np.ndarray, float, float], np.ndarray]
"""``detector(points (N,4), owner (N,), safety_distance m, tau s) -> (K,2) int64 pairs i<j``."""

DIRECTIONS = ("joint", "horizontal", "vertical")
DEFAULT_MIN_ALTITUDE = 0.0  # m, ENU z floor of the hub and the CLI: never below the plans' origin
SEPARATION_EPSILON = 1e-3  # m beyond the separation distance, so the strict test passes after file rounding


@dataclass(frozen=True)
class Unresolved:
    """Something the resolution could not fix: plans ``plan``/``other`` still in conflict, or infeasible.

    ``index``/``other_index`` are waypoint indices within each plan (of the first conflict left),
    ``count`` the number of conflicting waypoint pairs (or loss events) left between the two plans;
    ``time`` (s) and ``distance`` (m) where they are closest, when known. ``zone``: the UAS
    geographical zone the plan is left in (no ``other`` then), ``time``..``until`` (s) inside it.
    """

    plan: str
    reason: str
    index: int | None = None
    other: str | None = None
    other_index: int | None = None
    count: int = 1
    time: float | None = None
    distance: float | None = None
    zone: str | None = None
    until: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if v is not None}


@dataclass
class Resolution:
    """Result of a resolution run.

    ``points`` revised (N', 4) x, y, z (ENU m), t (s); for the geometric method the same rows and
    times as the input (N' = N); the time shift inserts hover rows, see ``offsets``.
    ``remaining`` (K, 2) conflicting row pairs left (rows of ``points``), ``moved`` (N',) bool rows
    changed (position, or time for the time shift), ``iterations`` monitoring/resolution rounds.
    Continuous resolution also reports ``delay`` (P,) s added to each plan's arrival at its last
    waypoint, ``min_distance`` (m, exact closest approach left below the separation, or None) and
    ``stages`` (how many pushes/delays each stage applied), ``hold`` and ``pads`` (ground holds
    at shared pads, :mod:`.pads`).
    """

    points: np.ndarray
    iterations: int
    remaining: np.ndarray
    unresolved: list[Unresolved]
    moved: np.ndarray
    offsets: np.ndarray | None = None  # (P+1,) row start of each plan in ``points``
    initial_conflicts: int = 0
    delay: np.ndarray | None = None
    min_distance: float | None = None
    stages: dict[str, int] | None = None
    hold: np.ndarray | None = None  # (P,) s of ``delay`` spent on the ground before take-off
    pads: list[Any] | None = None  # one report per shared pad (deconfliction.pads.PadReport)

    def revised(self, original: Traffic) -> Traffic:
        """The revised plans as a :class:`Traffic` (ids, priorities and max speeds of ``original``)."""
        offsets = original.offsets if self.offsets is None else self.offsets
        wps = [self.points[offsets[k] : offsets[k + 1]] for k in range(original.n_plans)]
        return Traffic.from_arrays(original.ids, original.priority, original.max_speed, wps)


def grid_detector(traffic: Traffic, safety_distance: float, tau: float, cell: Any = None) -> Detector:
    """The 4D-grid detector with a cell size valid for ``safety_distance`` (ValueError if ``cell`` is too small)."""
    size = monitoring.cell_size(safety_distance, tau, traffic.max_speed, cell)

    def detect(points: np.ndarray, owner: np.ndarray, d: float, t: float) -> np.ndarray:
        return monitoring.detect_grid(points, owner, d, t, size)

    return detect


def empty_pairs() -> np.ndarray:
    return np.empty((0, 2), dtype=np.int64)


def plan_rows(offsets: np.ndarray, plans: np.ndarray) -> np.ndarray:
    """All row indices of ``plans`` (sorted plan indices), concatenated in order."""
    starts = offsets[plans]
    counts = offsets[plans + 1] - starts
    total = int(counts.sum())
    first = np.cumsum(counts) - counts
    return np.repeat(starts - first, counts) + np.arange(total)


def z_band(altitude_limits: tuple[float | None, float | None] | None) -> tuple[float, float] | None:
    """(lowest, highest) ENU z in m from optional bounds; None when neither is set."""
    if altitude_limits is None:
        return None
    lo, hi = altitude_limits
    if lo is None and hi is None:
        return None
    z = (-np.inf if lo is None else float(lo), np.inf if hi is None else float(hi))
    if not z[0] < z[1]:
        raise ValueError(f"altitude limits must have lowest < highest, got {lo} and {hi}")
    return z
