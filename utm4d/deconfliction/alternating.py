"""The continuous mode of 2026-12-13, kept for comparison (``utm4d bench --battery density``).

It alternated the waypoint-rule resolver with pushes at the closest approach of the interpolated
plans, and stopped as soon as the waypoint stage left anything: one stuck pair left every other
loss in the airspace unresolved. :mod:`.continuous` replaces it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .. import monitoring
from ..plans import Traffic
from .common import SEPARATION_EPSILON, Detector, Resolution, Unresolved, z_band
from .feasibility import apply_feasible
from .waypoint import aggregate, resolve_geometric, separation_displacements


def _continuous_pushes(
    traffic: Traffic,
    points: np.ndarray,
    losses: Any,
    target: float,
    direction: str,
    blocked: np.ndarray,
    z_limits: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Displacements that push apart the interpolated plans at the time of each loss's minimum.

    Each loss (segment rows ``ia``/``ia + 1`` and ``ib``/``ib + 1`` at ``t_min``) is treated as a
    pair of virtual waypoints at the interpolated positions; the displacement found for a virtual
    waypoint moves both ends of its segment (a rigid shift, so the interpolated point moves by it).
    """
    seg = np.stack([np.asarray(losses.ia), np.asarray(losses.ib)], axis=1).astype(np.int64)  # (L, 2)
    tm = np.asarray(losses.t_min, dtype=float)
    L = seg.shape[0]
    s0 = seg.T.ravel()  # virtual row m: a side for m < L, b side for m >= L
    t0, t1 = points[s0, 3], points[s0 + 1, 3]
    f = np.clip((np.tile(tm, 2) - t0) / (t1 - t0), 0.0, 1.0)
    q = points[s0, :3] + f[:, None] * (points[s0 + 1, :3] - points[s0, :3])
    virtual = np.column_stack([q, np.tile(tm, 2)])
    vowner = traffic.owner[s0]
    vblocked = blocked[s0] & blocked[s0 + 1]
    pairs = np.column_stack([np.arange(L), np.arange(L, 2 * L)])
    vrows, vdisp = separation_displacements(
        virtual, vowner, traffic.priority, pairs, target, direction, vblocked, z_limits
    )
    rows = np.concatenate([s0[vrows], s0[vrows] + 1])
    return aggregate(rows, np.vstack([vdisp, vdisp]))


def resolve_alternating(
    traffic: Traffic,
    safety_distance: float,
    tau: float,
    cell: Any = None,
    direction: str = "joint",
    max_iterations: int = 100,
    detector: Detector | None = None,
    frozen: np.ndarray | None = None,
    margin: float = 0.0,
    altitude_limits: tuple[float | None, float | None] | None = None,
) -> Resolution:
    """Geometric resolution whose interpolated plans also stay >= safety_distance + margin apart.

    Alternates :func:`resolve_geometric` (waypoint rule) with the exact continuous check
    (``monitoring.detect_continuous``): every loss of separation between the linearly interpolated
    plans is pushed apart at its closest approach (same priority, frozen and max_speed rules), until
    both are clear or ``max_iterations`` rounds in all. ``remaining`` holds the waypoint pairs and,
    for continuous losses, the segment-start rows at the closest approach. ``altitude_limits`` as
    in :func:`resolve_geometric`.
    """
    z_limits = z_band(altitude_limits)
    separation = float(safety_distance + margin)
    target = separation * (1 + 1e-9) + SEPARATION_EPSILON
    n = traffic.points.shape[0]
    frozen = np.zeros(n, dtype=bool) if frozen is None else np.asarray(frozen, dtype=bool)
    current = traffic
    iterations, initial = 0, None
    res = None
    losses = None
    while True:
        res = resolve_geometric(
            current, safety_distance, tau, cell, direction, max(0, max_iterations - iterations),
            detector, frozen, margin, altitude_limits=altitude_limits,
        )
        iterations += res.iterations
        initial = res.initial_conflicts if initial is None else initial
        points = res.points
        losses = monitoring.detect_continuous(points, traffic.owner, traffic.offsets, separation, tau, cell)
        if len(losses) == 0 or res.remaining.shape[0] or iterations >= max_iterations:
            break
        rows, disp = _continuous_pushes(traffic, points, losses, target, direction, frozen, z_limits)
        if rows.shape[0] == 0:
            break
        iterations += 1
        current = traffic.with_points(points)
        _, _, changed = apply_feasible(current, points, rows, disp, frozen, partial=True, z_limits=z_limits)
        current = traffic.with_points(points)
        if changed.shape[0] == 0:
            break  # nothing can move any more: report what is left
    remaining = res.remaining
    unresolved = list(res.unresolved)
    if len(losses):
        ia, ib = np.asarray(losses.ia), np.asarray(losses.ib)
        extra = np.stack([np.minimum(ia, ib), np.maximum(ia, ib)], axis=1).astype(np.int64)
        remaining = np.unique(np.vstack([remaining, extra]), axis=0)
        for a, b, i, j, t, d in zip(
            np.asarray(losses.a).tolist(), np.asarray(losses.b).tolist(), ia.tolist(), ib.tolist(),
            np.asarray(losses.t_min).tolist(), np.asarray(losses.distance).tolist(),
        ):
            unresolved.append(
                Unresolved(
                    plan=traffic.ids[a], index=int(i - traffic.offsets[a]), other=traffic.ids[b],
                    other_index=int(j - traffic.offsets[b]),
                    reason=f"interpolated plans {d:.2f} m apart at t = {t:.2f} s",
                )
            )
    moved = np.any(res.points != traffic.points, axis=1)
    return Resolution(res.points, iterations, remaining, unresolved, moved, traffic.offsets.copy(), initial or 0)
