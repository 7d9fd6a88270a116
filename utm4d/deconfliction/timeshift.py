"""The recursive time-shift baseline ([22] in the paper, section 4.1).

The lower-priority plan is delayed by ``tau`` from its first conflicting waypoint on (it hovers at
the previous waypoint for ``tau``), re-checked, and so on.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..plans import Traffic
from .common import Detector, Resolution, grid_detector
from .waypoint import describe_remaining


def resolve_timeshift(
    traffic: Traffic,
    safety_distance: float,
    tau: float,
    cell: Any = None,
    max_iterations: int = 1000,
    detector: Detector | None = None,
) -> Resolution:
    """Recursive time shift ([22]): delay the lower-priority plan by ``tau`` from its first conflict on.

    Per round, every plan that must yield in some conflict is delayed once by ``tau`` at its
    earliest conflict: that waypoint and all later ones keep their positions and arrive ``tau``
    later, and a hover row holds the previous waypoint's position for ``tau``. A conflict at the
    first waypoint delays the start of the whole plan. A conflict while hovering at a waypoint
    delays the arrival there instead and keeps the departure (the wait moves upstream); without
    this, a hover would only be pushed later and two drones could delay each other forever. At equal
    priority the plan listed later yields. Then the monitoring runs again.
    The result has one more row per hover: see ``Resolution.offsets``.
    """
    if not (safety_distance > 0 and tau > 0):
        raise ValueError("safety_distance and tau must be positive")
    if max_iterations < 0:
        raise ValueError("max_iterations must be non-negative")
    detect = detector or grid_detector(traffic, safety_distance, tau, cell)
    points = traffic.points.copy()
    owner = traffic.owner.copy()
    offsets = traffic.offsets.copy()
    changed = np.zeros(points.shape[0], dtype=bool)
    is_hold = np.zeros(points.shape[0], dtype=bool)
    prio = traffic.priority
    pairs = np.asarray(detect(points, owner, safety_distance, tau), dtype=np.int64).reshape(-1, 2)
    initial = pairs.shape[0]
    iterations = 0
    while pairs.shape[0] and iterations < max_iterations:
        iterations += 1
        i, j = pairs[:, 0], pairs[:, 1]
        pi, pj = prio[owner[i]], prio[owner[j]]
        # a fixed order (priority, then plan index: the later listed plan yields) makes progress
        # certain: the first plan never moves, and every other one is delayed until it is clear of
        # the plans before it (a per-conflict choice can deadlock two drones hovering near each other)
        delay_j = pi >= pj  # owner[i] < owner[j]: rows of a plan are contiguous and i < j
        row = np.where(delay_j, j, i)
        plan = owner[row]
        order = np.lexsort((row, plan))
        row, plan = row[order], plan[order]
        first = np.ones(row.shape[0], dtype=bool)
        first[1:] = plan[1:] != plan[:-1]
        c, plan = row[first], plan[first]  # earliest conflicting row of each yielding plan (ascending)
        start = offsets[plan]
        hover = is_hold[c]
        # a conflict while hovering at a waypoint delays the arrival there by tau, keeping the
        # departure: the first hover row goes and the wait moves upstream (hover rows follow the
        # waypoint they hover at)
        real = np.maximum.accumulate(np.where(is_hold, -1, np.arange(points.shape[0])))
        g = np.where(hover, real[c], c)  # first row whose arrival is delayed
        shift = np.zeros(points.shape[0] + 1)
        end = np.where(hover, g + 1, offsets[plan + 1])  # hover: only the waypoint row itself
        np.add.at(shift, g, tau)
        np.add.at(shift, end, -tau)
        shift = np.cumsum(shift[:-1])
        ins = g > start  # a delay at the first waypoint delays the start: no hover row before it
        hold = points[g[ins] - 1].copy()
        hold[:, 3] += tau
        drop = np.zeros(points.shape[0], dtype=bool)
        drop[g[hover] + 1] = True  # its first hover row now coincides with the delayed arrival
        points[:, 3] += shift
        changed |= shift > 0
        g_ins, plan_ins = g[ins], plan[ins]
        points = np.insert(points, g_ins, hold, axis=0)
        owner = np.insert(owner, g_ins, plan_ins)
        changed = np.insert(changed, g_ins, True)
        is_hold = np.insert(is_hold, g_ins, True)
        drop = np.insert(drop, g_ins, False)
        keep = ~drop
        points, owner, changed, is_hold = points[keep], owner[keep], changed[keep], is_hold[keep]
        grow = np.bincount(plan_ins, minlength=traffic.n_plans) - np.bincount(
            plan[hover], minlength=traffic.n_plans
        )
        offsets[1:] += np.cumsum(grow)
        pairs = np.asarray(detect(points, owner, safety_distance, tau), dtype=np.int64).reshape(-1, 2)
    none = np.zeros(points.shape[0], dtype=bool)
    unresolved = describe_remaining(traffic, points, owner, offsets, pairs, none, none, iterations)
    return Resolution(points, iterations, pairs, unresolved, changed, offsets, initial)
