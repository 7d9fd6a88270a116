"""Tactical deconfliction (paper section 3.1.2): revised plans that keep the drones apart.

Pure numeric core: a :class:`~utm4d.plans.Traffic` (flat arrays) in, revised arrays out; no I/O.

* :mod:`.continuous` - the default everywhere: every loss of separation of the *flown* paths (the
  exact closest approach of the interpolated plans) resolved through a chain of stages: geometric
  pushes in several directions, then a speed/time change of the lower-priority plan, then an
  "unresolved" report with the reason.
* :mod:`.waypoint` - the paper's rule: conflicting waypoint samples pushed apart, iterated
  (kept for comparison: ``--mode waypoint``; it is no flown-distance guarantee).
* :mod:`.timeshift` - the recursive time-shift baseline ([22] in the paper).
* :mod:`.alternating` - the continuous mode of 2026-12-13 (benchmark comparison only).
* :mod:`.feasibility` - max_speed of revised plans; :mod:`.deviation` - how far plans moved.

Higher-priority plans never move; equal priorities share the manoeuvre; every revised segment
stays within its plan's max_speed; an altitude band (``altitude_limits``, beyond the paper) can
bound every moved waypoint.
"""

from .alternating import resolve_alternating
from .common import (
    DEFAULT_MIN_ALTITUDE,
    DIRECTIONS,
    SEPARATION_EPSILON,
    Detector,
    Resolution,
    Unresolved,
    grid_detector,
    unique_sorted,
)
from .continuous import (
    DEFAULT_CLEARANCE,
    DEFAULT_MAX_DELAY,
    DEFAULT_ROUNDS,
    resolve_continuous,
)
from .deviation import mean_deviation
from .feasibility import PX4_DYNAMICS
from .timeshift import resolve_timeshift
from .waypoint import (
    SQUEEZE_RATIO,
    redetect,
    resolve_geometric,
    separation_displacements,
)

__all__ = [
    "DEFAULT_CLEARANCE", "DEFAULT_MAX_DELAY", "DEFAULT_MIN_ALTITUDE", "DEFAULT_ROUNDS", "DIRECTIONS", "PX4_DYNAMICS",
    "SEPARATION_EPSILON", "SQUEEZE_RATIO", "Detector", "Resolution", "Unresolved", "grid_detector",
    "mean_deviation", "redetect", "resolve_alternating", "resolve_continuous", "resolve_geometric",
    "resolve_timeshift", "separation_displacements", "unique_sorted",
]
