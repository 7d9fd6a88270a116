"""Feasibility of a revision (paper 3.1.2, last paragraph): every segment within its max_speed,
and within what a multicopter under PX4 offboard control flies.

A displaced waypoint that breaks a plan's max_speed has its displacement spread over its
neighbours with a linear taper whose half-width doubles until the plan is feasible; a plan that
cannot be made feasible keeps its previous positions and is reported. Feasible also means, with
``dynamics`` (e.g. PX4's limits, :data:`PX4_DYNAMICS`, the continuous resolver's default): climbs and
descents within :data:`~utm4d.kinematics.HEADROOM` of ``MPC_Z_VEL_MAX_UP`` / ``_DN``, knot
accelerations within ``MPC_ACC_HOR`` / ``MPC_ACC_UP_MAX`` / ``MPC_ACC_DOWN_MAX`` and jerks within
``MPC_JERK_AUTO`` (finite differences, as :mod:`utm4d.kinematics` measures them); a segment or
knot the plan already asks more of is held to what it asks now (the move does not make it worse).
"""

from __future__ import annotations

import math

import numpy as np

from ..kinematics import HEADROOM, DynamicLimits, differences, knot_demand
from ..plans import SPEED_TOLERANCE, Traffic
from .common import plan_rows, unique_sorted


TAPER_CANDIDATES = 4_000_000  # (source, neighbour) pairs held at once by the vectorised taper
PX4_DYNAMICS = DynamicLimits(1.0)  # PX4's defaults (max_speed unused: each plan has its own)
_TOL = 1e-6  # relative slack on the dynamic limits (rounding)


def ramp_z(dz: np.ndarray, plan: np.ndarray, dt: np.ndarray, climb: float, descent: float,
           fixed: np.ndarray | None = None) -> np.ndarray:
    """The vertical displacement of every row (n,) given the displacements ``dz`` (m, 0: none)
    of some rows of whole plans (``plan`` (n,), contiguous; ``dt`` (n-1,) s between consecutive
    rows), climbing and descending no faster than ``climb`` / ``descent`` (m/s): at least ``dz``
    where it is > 0, at most where < 0, 0 at ``fixed`` rows, and as close to 0 as that allows
    elsewhere (the smallest such profile: 0 clipped between the lowest and the highest level the
    displaced rows leave each row). Where two displaced rows ask more than the rates allow
    between them, the upward one gives way. Vectorised: running extrema per direction, plans
    kept apart by a gap larger than any displacement."""
    n = dz.shape[0]
    if n == 0:
        return dz.copy()
    same = plan[1:] == plan[:-1]
    # a row of another plan is at least ``gap`` of ramp away: more than any displacement reaches
    gap = 1e6 * (1.0 + np.abs(dz).max(initial=0.0))
    jump = np.cumsum(np.r_[True, ~same]) * gap

    def dist(rate: float) -> np.ndarray:  # cumulative m a ramp at ``rate`` covers, with plan gaps
        return np.r_[0.0, np.cumsum(np.where(same, rate * dt, 0.0))] + jump

    up, down = dist(climb), dist(descent)
    fx = np.zeros(n, dtype=bool) if fixed is None else fixed
    pos = np.where(fx, 0.0, np.where(dz > 0, dz, -np.inf))
    neg = np.where(fx, 0.0, np.where(dz < 0, dz, np.inf))
    # the lowest level allowed: climbed to each raised row from before, descending after it
    low = np.maximum(np.maximum.accumulate(pos + down) - down,
                     (np.maximum.accumulate((pos - up)[::-1]) + up[::-1])[::-1])
    # the highest: descended to each lowered row from before, climbing back after it
    high = np.minimum(np.minimum.accumulate(neg - up) + up,
                      (np.minimum.accumulate((neg + down)[::-1]) - down[::-1])[::-1])
    return np.minimum(np.maximum(0.0, low), high)


def _demands(pos: np.ndarray, dt: np.ndarray, lim: DynamicLimits) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the segments (climb / descent at :data:`~utm4d.kinematics.HEADROOM` of the rates),
    the inner knots (acceleration) and the knot pairs (jerk) of consecutive rows ``pos`` (K, 3),
    ``dt`` (K-1,) s apart, ask, as fractions of ``lim`` (> 1: over; across plan boundaries too:
    the caller masks them)."""
    vel, acc, jerk = differences(pos, dt)
    vz = vel[:, 2]
    rate = np.maximum(np.maximum(vz, 0.0) / (HEADROOM * lim.max_climb), np.maximum(-vz, 0.0) / (HEADROOM * lim.max_descent))
    return rate, knot_demand(acc, lim), jerk / lim.max_jerk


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


def asks_no_more(new: np.ndarray, old: np.ndarray, dt: np.ndarray, lim: DynamicLimits) -> bool:
    """Do consecutive waypoints ``new`` (K, 3) m of one plan, ``dt`` (K-1,) s apart, ask no more
    of a drone than ``lim`` (climb / descent rates at :data:`~utm4d.kinematics.HEADROOM`,
    accelerations, jerk), or than the same rows ``old`` asked where they already asked more?"""
    if new.shape[0] < 2:
        return True
    for now, before in zip(_demands(new, dt, lim), _demands(old, dt, lim)):
        if (now > np.maximum(1.0, before) * (1 + _TOL)).any():
            return False
    return True


def apply_feasible(
    traffic: Traffic,
    points: np.ndarray,
    rows: np.ndarray,
    disp: np.ndarray,
    frozen: np.ndarray,
    partial: bool = False,
    z_limits: tuple[float, float] | None = None,
    dynamics: DynamicLimits | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply ``disp`` at ``rows`` to ``points`` in place, tapering per plan to respect max_speed
    and ``dynamics`` (None, the paper's rule: max_speed only; the continuous resolver passes
    :data:`PX4_DYNAMICS` by default). With ``dynamics`` the vertical part is not tapered
    but ramped in and out at the climb and descent rates (:func:`ramp_z`); a plan whose ramps
    still ask too much (a climb on top of its own) is moved horizontally only this time (halving
    the ramps instead left more pairs in loss on the structured traffic).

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
    headroom = dynamics.speed_headroom if dynamics is not None else 1.0
    limit = np.maximum(traffic.max_speed[own[:-1]] * headroom * (1 + SPEED_TOLERANCE), v_orig)
    base = points[R, :3]
    fixed = frozen[R]
    if z_limits is not None:
        z_lo = np.minimum(z_limits[0], base[:, 2])
        z_hi = np.maximum(z_limits[1], base[:, 2])
    if dynamics is not None:  # what each segment / knot / knot pair may ask: the limit, or what it asks now
        inner = np.r_[False, same[1:] & same[:-1], False]  # a knot with its plan's segment on each side
        pair = np.r_[inner[:-1] & inner[1:], False]  # knots r and r + 1 both inner
        rate, knot, jerk = _demands(base, dt, dynamics)
        allow_rate = np.maximum(1.0, rate) * (1 + _TOL)  # per segment (its first row)
        allow_knot = np.maximum(1.0, np.r_[np.inf, knot, np.inf]) * (1 + _TOL)  # per knot row
        allow_jerk = np.maximum(1.0, np.r_[np.inf, jerk, np.inf, np.inf][: R.shape[0]]) * (1 + _TOL)  # per pair (r, r + 1)
    n_rows = offsets[own + 1] - offsets[own]  # rows of each row's plan
    width = np.zeros(R.shape[0], dtype=np.int64)
    pending = np.ones(R.shape[0], dtype=bool)  # rows of plans not yet settled
    final = np.zeros_like(D)
    scale = np.ones(R.shape[0])
    rejected = np.zeros(traffic.n_plans, dtype=bool)
    while pending.any():
        sub = np.flatnonzero(pending)
        if dynamics is None or not math.isfinite(dynamics.max_climb + dynamics.max_descent):
            Dt = taper(D[sub], own[sub], width[sub])
        else:  # climbs and descents are far slower than the horizontal speed: ramps at their rates
            Dt = taper(D[sub] * (1.0, 1.0, 0.0), own[sub], width[sub])
            Dt[:, 2] = ramp_z(D[sub, 2], own[sub], dt[sub[:-1]], HEADROOM * dynamics.max_climb,
                              HEADROOM * dynamics.max_descent, fixed[sub])
        Dt[fixed[sub]] = 0.0
        if z_limits is not None:
            Dt[:, 2] = np.clip(base[sub, 2] + Dt[:, 2], z_lo[sub], z_hi[sub]) - base[sub, 2]
        new = base[sub] + Dt
        seg = same[sub[:-1]] & (sub[1:] == sub[:-1] + 1)  # consecutive rows of one plan within sub
        v = np.linalg.norm(np.diff(new, axis=0), axis=1) / dt[sub[:-1]]
        bad_seg = seg & (v > limit[sub[:-1]])
        bad_plan = np.zeros(traffic.n_plans, dtype=bool)
        bad_plan[own[sub[:-1]][bad_seg]] = True
        steep = np.zeros(traffic.n_plans, dtype=bool)  # over a climb or descent rate
        if dynamics is not None and sub.size >= 2:
            rate, knot, jerk = _demands(new, dt[sub[:-1]], dynamics)
            steep[own[sub[:-1]][seg & (rate > allow_rate[sub[:-1]])]] = True
            k_in = inner[sub[1:-1]] & seg[1:] & seg[:-1]  # the knot's two segments in sub
            bad_plan[own[sub[1:-1]][k_in & (knot > allow_knot[sub[1:-1]])]] = True
            if jerk.size:
                j_in = pair[sub[1:-2]] & k_in[:-1] & k_in[1:]
                bad_plan[own[sub[1:-2]][j_in & (jerk > allow_jerk[sub[1:-2]])]] = True
        bad_row = (bad_plan | steep)[own[sub]]
        ok = ~bad_row
        final[sub[ok]] = Dt[ok]
        pending[sub[ok]] = False
        # widen the taper of infeasible plans, give up once it spans the whole plan; a plan only
        # too steep keeps its horizontal part only
        grow = sub[bad_row]
        only_z = ~bad_plan[own[grow]]
        exhausted = ~only_z & (width[grow] >= n_rows[grow] - 1)
        if partial:
            halve = grow[exhausted & (scale[grow] > 0.125)]
            D[halve] *= 0.5
            scale[halve] *= 0.5
            exhausted &= ~np.isin(grow, halve)
        rejected[own[grow[exhausted]]] = True
        pending[grow[exhausted]] = False
        g, z = grow[~exhausted & ~only_z], grow[only_z]
        width[g] = np.minimum(np.maximum(1, 2 * width[g]), n_rows[g] - 1)
        D[z, 2] = 0.0  # (the next round may climb or descend from where this one leaves it)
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
