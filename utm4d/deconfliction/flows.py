"""Flows (issue 26): altitude layers by heading for crossing and head-on flows, passing lanes
for overtaking within a flow.

Local pushes separate a pair of drones; they do not separate two *flows*. A drone flying a
corridor against the traffic meets one drone after the other, and each push moves it into the
next. The airspace-structure studies (Metropolis, Sunil et al. 2015) found altitude layers by
heading the most effective answer: each heading sector flies at its own altitude, so opposite
and crossing flows never meet.

This stage applies that rule per plan, only where the traffic asks for it: a plan in level
cruise that loses separation with at least ``min_partners`` other plans whose headings differ
from its own by ``min_angle`` or more (a flow crossing or meeting it) moves that level run up by
``k * spacing``, ``k`` its heading sector (0 .. layers - 1; sector 0 stays), with ramps at the
drone's climb and descent limits (PX4's MPC_Z_VEL_MAX_UP/DN with the revision headroom), its
pinned or frozen rows untouched. A plan of higher priority than every partner in such loss does
not move; at equal priority every such plan goes to its own sector's layer, so the rule is the
same for everyone and does not oscillate.

Within a flow a faster drone catches up with a slower one on the same line. :func:`lane_moves`
gives the overtaker (the lower-priority plan; at equal priority the faster) a passing lane: its
level run is offset sideways (to its left; a slower plan that must give way moves to its right)
by the separation over the whole time the pair would be in loss, with ramps at a lateral speed a
multicopter flies without slowing down. What neither stage separates goes on to the pushes and
delays of :mod:`.continuous`.

Pure numpy, no I/O; deterministic.
"""

from __future__ import annotations

import numpy as np

from ..kinematics import HEADROOM, PX4_MPC_Z_VEL_MAX_DN, PX4_MPC_Z_VEL_MAX_UP
from ..plans import SPEED_TOLERANCE

DEFAULT_LAYERS = 4  # heading sectors of 90 degrees: opposite headings are always two layers apart
LANE_ANGLE = 30.0  # deg: partners within this heading difference are in one flow (overtaking)
LANE_RATE = 0.25  # lateral speed of a lane change, x the plan's horizontal speed
MIN_ANGLE = 60.0  # deg: a partner whose heading differs this much is a crossing or head-on flow
MIN_PARTNERS = 3  # such partners before a plan is a flow problem (fewer: local pushes are cheaper)
LEVEL_RATE = 0.05  # a segment is level when |climb| <= this x its horizontal speed (or 0.2 m/s)
SECTOR_OFFSET = 22.5  # deg: sector boundaries at 67.5 + k * 90 (cardinal headings are not on them)


def heading_sector(vx: np.ndarray, vy: np.ndarray, layers: int) -> np.ndarray:
    """Sector (0 .. layers - 1) of the horizontal heading of velocity (vx, vy) (ENU: x east)."""
    deg = np.degrees(np.arctan2(vy, vx)) % 360.0
    return (np.floor(((deg + SECTOR_OFFSET) % 360.0) / (360.0 / layers)).astype(np.int64)) % layers


def _level(d: np.ndarray, dt: np.ndarray) -> np.ndarray:
    h = np.hypot(d[:, 0], d[:, 1]) / dt
    return (np.abs(d[:, 2]) / dt <= np.maximum(LEVEL_RATE * h, 0.2)) & (h > 0.5)


def layer_moves(
    points: np.ndarray, offsets: np.ndarray, owner: np.ndarray, priority: np.ndarray,
    max_speed: np.ndarray, fixed: np.ndarray, ia: np.ndarray, ib: np.ndarray, spacing: float, *,
    layers: int = DEFAULT_LAYERS, min_angle: float = MIN_ANGLE, min_partners: int = MIN_PARTNERS,
    band: tuple[float, float] | None = None, max_climb: float = PX4_MPC_Z_VEL_MAX_UP,
    max_descent: float = PX4_MPC_Z_VEL_MAX_DN, done: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Layer moves for the loss pieces given by their segment rows ``ia``, ``ib`` (K,).

    Returns (rows (M,), new z (M,) m) of the plans put on their layer; ``done`` (P,) plans already
    layered (not moved again). ``spacing`` (m) between layers: the separation pushed to.
    """
    empty = np.empty(0, dtype=np.int64), np.empty(0)
    if layers < 2 or ia.size == 0:
        return empty
    t = points[:, 3]
    da, db = points[ia + 1, :3] - points[ia, :3], points[ib + 1, :3] - points[ib, :3]
    dta, dtb = t[ia + 1] - t[ia], t[ib + 1] - t[ib]
    level = _level(da, dta) & _level(db, dtb)
    ha, hb = np.arctan2(da[:, 1], da[:, 0]), np.arctan2(db[:, 1], db[:, 0])
    angle = np.degrees(np.abs((ha - hb + np.pi) % (2 * np.pi) - np.pi))
    flow = level & (angle >= min_angle)
    if not flow.any():
        return empty
    a, b = owner[ia[flow]], owner[ib[flow]]
    ra, rb = ia[flow], ib[flow]
    # per (plan, partner): may the plan move for it (lower or equal priority)
    plan = np.concatenate([a, b])
    partner = np.concatenate([b, a])
    row = np.concatenate([ra, rb])
    may = priority[plan] <= priority[partner]
    plan, partner, row = plan[may], partner[may], row[may]
    if done is not None:
        keep = ~done[plan]
        plan, partner, row = plan[keep], partner[keep], row[keep]
    if plan.size == 0:
        return empty
    key = np.unique(plan * (owner.max() + 1) + partner)
    n_partners = np.bincount(key // (owner.max() + 1), minlength=offsets.shape[0] - 1)
    cand = n_partners[plan] >= min_partners
    plan, row = plan[cand], row[cand]
    if plan.size == 0:
        return empty
    # one level run per plan: the one holding its earliest flow loss
    o = np.lexsort((t[row], plan))
    first = np.r_[True, plan[o][1:] != plan[o][:-1]]
    out_rows, out_z = [], []
    up_rate, down_rate = HEADROOM * max_climb, HEADROOM * max_descent
    for p, r in zip(plan[o][first].tolist(), row[o][first].tolist()):
        lo, hi = int(offsets[p]), int(offsets[p + 1]) - 1
        seg = points[lo:hi + 1]
        lev = _level(np.diff(seg[:, :3], axis=0), np.diff(seg[:, 3]))
        k0 = k1 = r - lo  # the run: segments k0 .. k1 - 1 level, rows k0 .. k1
        while k0 > 0 and lev[k0 - 1] and not fixed[lo + k0]:
            k0 -= 1
        while k1 < lev.shape[0] and lev[k1] and not fixed[lo + k1]:
            k1 += 1
        k1 = max(k1, r - lo + 1)
        v = seg[r - lo + 1, :2] - seg[r - lo, :2]
        sector = int(heading_sector(np.array([v[0]]), np.array([v[1]]), layers)[0])
        if sector == 0:
            continue
        dz = sector * spacing
        z_run = seg[k0:k1 + 1, 2]
        if band is not None and z_run.max() + dz > band[1] + 1e-9:
            dz = -dz  # under instead, if the band allows
            if z_run.min() + dz < band[0] - 1e-9:
                continue
        tt = seg[k0:k1 + 1, 3]
        t_in = abs(dz) / (up_rate if dz > 0 else down_rate)
        t_out = abs(dz) / (down_rate if dz > 0 else up_rate)
        frac = np.clip(np.minimum((tt - tt[0]) / t_in, (tt[-1] - tt) / t_out), 0.0, 1.0)
        if frac.max() < 1.0 - 1e-9:
            continue  # too short a run to reach the layer
        new = seg[k0:k1 + 1].copy()
        new[:, 2] += dz * frac
        step = np.linalg.norm(np.diff(new[:, :3], axis=0), axis=1) / np.diff(tt)
        if (step > max_speed[p] * (1 + SPEED_TOLERANCE)).any():
            continue
        vz, vz_was = np.diff(new[:, 2]) / np.diff(tt), np.diff(z_run) / np.diff(tt)
        if ((vz > np.maximum(up_rate, vz_was) * (1 + 1e-6)) | (-vz > np.maximum(down_rate, -vz_was) * (1 + 1e-6))).any():
            continue  # a run already climbing or descending: its ramps would ask more than PX4's rates
        rows = np.arange(lo + k0, lo + k1 + 1)
        moved = frac > 0
        out_rows.append(rows[moved])
        out_z.append(new[moved, 2])
    if not out_rows:
        return empty
    return np.concatenate(out_rows), np.concatenate(out_z)


def _pieces_geometry(points: np.ndarray, ia: np.ndarray, ib: np.ndarray):
    t = points[:, 3]
    da, db = points[ia + 1, :3] - points[ia, :3], points[ib + 1, :3] - points[ib, :3]
    level = _level(da, t[ia + 1] - t[ia]) & _level(db, t[ib + 1] - t[ib])
    ha, hb = np.arctan2(da[:, 1], da[:, 0]), np.arctan2(db[:, 1], db[:, 0])
    angle = np.degrees(np.abs((ha - hb + np.pi) % (2 * np.pi) - np.pi))
    return da / (t[ia + 1] - t[ia])[:, None], db / (t[ib + 1] - t[ib])[:, None], level, angle


def lane_moves(
    points: np.ndarray, offsets: np.ndarray, owner: np.ndarray, priority: np.ndarray,
    max_speed: np.ndarray, fixed: np.ndarray, ia: np.ndarray, ib: np.ndarray, t_start: np.ndarray,
    t_min: np.ndarray, t_end: np.ndarray, spacing: float, *, done: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Passing-lane moves for the loss pieces within one flow among (``ia``, ``ib``, ``t_start``,
    ``t_min``, ``t_end``) (K,): returns (rows (M,), new x, y (M, 2) m). One lane per plan, over the
    union of its in-flow losses, on the side away from its closest partner (collinear: an
    overtaker's left, a slower plan's right), wide enough to be ``spacing`` m from that partner
    (``done`` (P,): plans given a lane already, not moved again)."""
    empty = np.empty(0, dtype=np.int64), np.empty((0, 2))
    if ia.size == 0:
        return empty
    va, vb, level, angle = _pieces_geometry(points, ia, ib)
    same = level & (angle < LANE_ANGLE) & (np.abs(points[ia, 2] - points[ib, 2]) < spacing)
    if not same.any():
        return empty
    ia, ib, va, vb = ia[same], ib[same], va[same], vb[same]
    t0, tm, t1 = t_start[same], t_min[same], t_end[same]
    a, b = owner[ia], owner[ib]
    sa, sb = np.hypot(va[:, 0], va[:, 1]), np.hypot(vb[:, 0], vb[:, 1])
    pa, pb = priority[a], priority[b]
    a_moves = (pa < pb) | ((pa == pb) & (sa >= sb))
    mover = np.where(a_moves, a, b)
    faster = np.where(a_moves, sa >= sb, sb > sa)  # collinear: an overtaker goes left, one giving way right
    t = points[:, 3]

    def at(rows: np.ndarray) -> np.ndarray:
        f = np.clip((tm - t[rows]) / (t[rows + 1] - t[rows]), 0.0, 1.0)
        return points[rows, :3] + f[:, None] * (points[rows + 1, :3] - points[rows, :3])

    r = np.where(a_moves[:, None], at(ia) - at(ib), at(ib) - at(ia))  # mover - partner, m
    vm = np.where(a_moves[:, None], va, vb)
    hm = vm[:, :2] / np.maximum(np.hypot(vm[:, 0], vm[:, 1]), 1e-9)[:, None]
    lateral = hm[:, 0] * r[:, 1] - hm[:, 1] * r[:, 0]  # > 0: the mover is left of its partner
    dist = np.linalg.norm(r, axis=1)
    if done is not None:
        keep = ~done[mover]
        mover, faster, t0, t1, lateral, dist, r = (v[keep] for v in (mover, faster, t0, t1, lateral, dist, r))
    if mover.size == 0:
        return empty
    o = np.lexsort((dist, mover))
    mover, faster, t0, t1, lateral, r = mover[o], faster[o], t0[o], t1[o], lateral[o], r[o]
    first = np.flatnonzero(np.r_[True, mover[1:] != mover[:-1]])  # each mover's closest piece first
    w0 = np.minimum.reduceat(t0, first)
    w1 = np.maximum.reduceat(t1, first)
    side = np.where(np.abs(lateral[first]) > 1.0, np.sign(lateral[first]), np.where(faster[first], 1.0, -1.0))
    width = np.sqrt(np.maximum(spacing ** 2 - r[first, 2] ** 2, 0.0)) - side * lateral[first]
    out_rows, out_xy = [], []
    for p, sd, wd, lo_t, hi_t in zip(mover[first].tolist(), side.tolist(), width.tolist(), w0.tolist(), w1.tolist()):
        if wd <= 1e-6:
            continue
        lo, hi = int(offsets[p]), int(offsets[p + 1])
        seg = points[lo:hi]
        tt = seg[:, 3]
        k = int(np.clip(np.searchsorted(tt, 0.5 * (lo_t + hi_t)) - 1, 0, tt.shape[0] - 2))
        d = seg[k + 1, :2] - seg[k, :2]
        speed = float(np.hypot(*d) / (tt[k + 1] - tt[k]))
        if speed <= 0.5:
            continue
        normal = np.array([-d[1], d[0]]) / np.hypot(*d) * sd
        ramp = wd / (LANE_RATE * speed)
        a0, a1 = lo_t - ramp, hi_t + ramp
        fx = np.flatnonzero(fixed[lo:hi])
        if fx.size and ((tt[fx] > lo_t) & (tt[fx] < hi_t)).any():
            continue  # a pinned or frozen row inside the loss: no lane
        before, after = fx[tt[fx] <= lo_t], fx[tt[fx] >= hi_t]
        s0 = max(a0, tt[before.max()]) if before.size else a0  # the lane starts / ends at a fixed row
        s1 = min(a1, tt[after.min()]) if after.size else a1
        frac = np.clip(np.minimum((tt - s0) / ramp, (s1 - tt) / ramp), 0.0, 1.0)
        moved = frac > 0
        if not moved.any():
            continue
        new = seg[:, :3].copy()
        new[:, :2] += frac[:, None] * wd * normal[None, :]
        step = np.linalg.norm(np.diff(new, axis=0), axis=1) / np.diff(tt)
        if (step > max_speed[p] * (1 + SPEED_TOLERANCE)).any():
            continue
        out_rows.append(np.arange(lo, hi)[moved])
        out_xy.append(new[moved, :2])
    if not out_rows:
        return empty
    return np.concatenate(out_rows), np.concatenate(out_xy)
