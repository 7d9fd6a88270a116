"""Feasibility of a revision (paper 3.1.2, last paragraph): every segment within its max_speed.

A displaced waypoint that breaks a plan's max_speed has its displacement spread over its
neighbours with a linear taper whose half-width doubles until the plan is feasible; a plan that
cannot be made feasible keeps its previous positions and is reported.
"""

from __future__ import annotations

import numpy as np

from ..plans import SPEED_TOLERANCE, Traffic
from .common import plan_rows, unique_sorted


TAPER_CANDIDATES = 4_000_000  # (source, neighbour) pairs held at once by the vectorised taper


def taper(disp: np.ndarray, plan: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Spread displacements to neighbouring rows of the same plan with a linear taper.

    ``disp`` (M, 3) on whole plans' rows (contiguous per plan), ``plan`` (M,) plan of each row,
    ``width`` (M,) taper half-width (waypoints) of the row's plan. A row without its own
    displacement takes the largest neighbour displacement scaled by 1 - s / (width + 1) at index
    distance s (on a tie the nearer, then the one before it); rows with their own displacement
    keep it (it is what separates them). Vectorised over (displaced row, neighbour) pairs, so the
    work grows with the displaced rows times their widths, not with all rows times the widest.
    """
    out = disp.copy()
    own = np.linalg.norm(disp, axis=1) > 0
    src = np.flatnonzero(own & (width > 0))
    if src.size == 0:
        return out
    w_src = width[src]
    cnt = 2 * w_src
    if int(cnt.sum()) > TAPER_CANDIDATES:
        return _taper_by_distance(disp, plan, width)
    rep = np.repeat(src, cnt)
    k = np.arange(rep.shape[0]) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    dist = k // 2 + 1
    side = k % 2  # 0: the target is after its source (the source is the one before it)
    target = np.where(side == 0, rep + dist, rep - dist)
    m = disp.shape[0]
    ok = (target >= 0) & (target < m)
    target, rep, dist, side = target[ok], rep[ok], dist[ok], side[ok]
    ok = (plan[target] == plan[rep]) & ~own[target]
    target, rep, dist, side = target[ok], rep[ok], dist[ok], side[ok]
    if target.size == 0:
        return out
    w = 1.0 - dist / (width[rep] + 1.0)
    c = disp[rep] * w[:, None]
    cn = np.linalg.norm(c, axis=1)
    order = np.lexsort((side, dist, -cn, target))
    first = order[np.r_[True, target[order][1:] != target[order][:-1]]]
    out[target[first]] = c[first]
    return out


def _taper_by_distance(disp: np.ndarray, plan: np.ndarray, width: np.ndarray) -> np.ndarray:
    """:func:`taper` one index distance at a time over all rows (the same result; for the few
    calls whose (source, neighbour) pairs would not fit in :data:`TAPER_CANDIDATES`)."""
    out = disp.copy()
    best = np.linalg.norm(disp, axis=1)
    own = best > 0
    m = disp.shape[0]
    idx = np.arange(m)
    for s in range(1, int(width.max(initial=0)) + 1):
        w = np.maximum(1.0 - s / (width + 1.0), 0.0)
        for src in (idx - s, idx + s):
            valid = (src >= 0) & (src < m)
            src = np.clip(src, 0, m - 1)
            valid &= (plan[src] == plan) & (w > 0)
            c = disp[src] * (w * valid)[:, None]
            cn = np.linalg.norm(c, axis=1)
            better = (cn > best) & ~own
            out[better] = c[better]
            best[better] = cn[better]
    return out


def apply_feasible(
    traffic: Traffic,
    points: np.ndarray,
    rows: np.ndarray,
    disp: np.ndarray,
    frozen: np.ndarray,
    partial: bool = False,
    z_limits: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply ``disp`` at ``rows`` to ``points`` in place, tapering per plan to respect max_speed.

    With ``z_limits`` (ENU z, m) the tapered waypoints are clipped into that band (one below it,
    e.g. on the ground at the start, is never moved further down).

    Returns (applied rows mask over ``rows``, rows to block from now on: the largest displacement of
    every plan that could not be made feasible, such plans keep their previous positions; all rows
    that moved). With ``partial``, a plan that is infeasible even with the widest taper first tries
    1/2, 1/4, 1/8 of its displacement (progress for the next round) before it is rejected.
    """
    owner, offsets = traffic.owner, traffic.offsets
    plans = unique_sorted(owner[rows])
    R = plan_rows(offsets, plans)  # all rows of the moved plans, sorted
    own = owner[R]
    D = np.zeros((R.shape[0], 3))
    D[np.searchsorted(R, rows)] = disp
    t = points[R, 3]
    same = own[1:] == own[:-1]
    dt = np.where(same, t[1:] - t[:-1], 1.0)
    orig = traffic.points[R, :3]
    v_orig = np.linalg.norm(np.diff(orig, axis=0), axis=1) / dt
    limit = np.maximum(traffic.max_speed[own[:-1]] * (1 + SPEED_TOLERANCE), v_orig)
    base = points[R, :3]
    fixed = frozen[R]
    if z_limits is not None:
        z_lo = np.minimum(z_limits[0], base[:, 2])
        z_hi = np.maximum(z_limits[1], base[:, 2])
    n_rows = offsets[own + 1] - offsets[own]  # rows of each row's plan
    width = np.zeros(R.shape[0], dtype=np.int64)
    pending = np.ones(R.shape[0], dtype=bool)  # rows of plans not yet settled
    final = np.zeros_like(D)
    scale = np.ones(R.shape[0])
    rejected = np.zeros(traffic.n_plans, dtype=bool)
    while pending.any():
        sub = np.flatnonzero(pending)
        Dt = taper(D[sub], own[sub], width[sub])
        Dt[fixed[sub]] = 0.0
        if z_limits is not None:
            Dt[:, 2] = np.clip(base[sub, 2] + Dt[:, 2], z_lo[sub], z_hi[sub]) - base[sub, 2]
        new = base[sub] + Dt
        seg = same[sub[:-1]] & (sub[1:] == sub[:-1] + 1)  # consecutive rows of one plan within sub
        v = np.linalg.norm(np.diff(new, axis=0), axis=1) / dt[sub[:-1]]
        bad_seg = seg & (v > limit[sub[:-1]])
        bad_plan = np.zeros(traffic.n_plans, dtype=bool)
        bad_plan[own[sub[:-1]][bad_seg]] = True
        bad_row = bad_plan[own[sub]]
        ok = ~bad_row
        final[sub[ok]] = Dt[ok]
        pending[sub[ok]] = False
        # widen the taper of infeasible plans; give up once it spans the whole plan
        grow = sub[bad_row]
        exhausted = width[grow] >= n_rows[grow] - 1
        if partial:
            halve = grow[exhausted & (scale[grow] > 0.125)]
            D[halve] *= 0.5
            scale[halve] *= 0.5
            exhausted &= ~np.isin(grow, halve)
        rejected[own[grow[exhausted]]] = True
        pending[grow[exhausted]] = False
        g = grow[~exhausted]
        width[g] = np.minimum(np.maximum(1, 2 * width[g]), n_rows[g] - 1)
    points[R, :3] = base + final
    applied = ~rejected[owner[rows]]
    # block the largest displacement of each rejected plan, so the next round tries without it
    block = np.empty(0, dtype=np.int64)
    rej_rows = np.flatnonzero(~applied)
    if rej_rows.size:
        mag = np.linalg.norm(disp[rej_rows], axis=1)
        order = np.lexsort((-mag, owner[rows[rej_rows]]))
        pl = owner[rows[rej_rows[order]]]
        first = np.ones(pl.shape[0], dtype=bool)
        first[1:] = pl[1:] != pl[:-1]
        block = rows[rej_rows[order[first]]]
    return applied, block, R[np.any(final != 0, axis=1)]
