"""Tactical deconfliction (paper section 3.1.2) and the recursive time-shift baseline (section 4.1).

Pure numeric core: a :class:`~utm4d.plans.Traffic` (flat arrays) in, revised arrays out; no I/O.

Geometric resolution: every conflicting waypoint pair reported by the monitoring is pushed apart to
the safety distance (plus an optional tracking margin) by moving only the lower-priority waypoint
(both, half each, at equal priority) along the line joining them, horizontally or vertically.
Arrival times never change. The monitoring is run again on the revised plans and the process
iterates (paper Fig. 8) until no conflicts are left or an iteration limit is reached.

Feasibility: a revised plan must keep every segment within its ``max_speed``. When one displaced
waypoint breaks that, the displacement is spread over its neighbours with a linear taper whose
half-width doubles until the plan is feasible (paper 3.1.2, last paragraph). A plan that cannot be
made feasible keeps its previous positions; the waypoint is then treated as immovable, so an
equal-priority partner takes the whole manoeuvre, and whatever stays in conflict is reported.

Altitude band (beyond the paper, ``altitude_limits``): no moved waypoint leaves [lowest, highest]
ENU z; a vertical push that would passes the partner on its other side, else the pair moves
horizontally (:func:`separation_displacements`), and tapered moves are clipped to the band.

After the first round only the 4D neighbourhood of the waypoints that moved is checked again
(:func:`redetect`, exact): late rounds that fix a handful of conflicts cost milliseconds.

Continuous mode (beyond the paper, :func:`resolve_continuous`): the same pushes applied where the
linearly interpolated plans come closer than the separation between waypoint samples.

Time shift ([22] in the paper): the lower-priority plan is delayed by ``tau`` from its first
conflicting waypoint on (it hovers at the previous waypoint for ``tau``), re-checked, and so on.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from . import monitoring
from .plans import SPEED_TOLERANCE, Traffic

Detector = Callable[[np.ndarray, np.ndarray, float, float], np.ndarray]
"""``detector(points (N,4), owner (N,), safety_distance m, tau s) -> (K,2) int64 pairs i<j``."""

DIRECTIONS = ("joint", "horizontal", "vertical")
DEFAULT_MIN_ALTITUDE = 0.0  # m, ENU z floor of the hub and the CLI: never below the plans' origin
SQUEEZE_RATIO = 0.5  # combined push below this fraction of the largest single push: squeezed
SEPARATION_EPSILON = 1e-3  # m beyond the separation distance, so the strict test passes after file rounding


@dataclass(frozen=True)
class Unresolved:
    """Something the resolution could not fix: plans ``plan``/``other`` still in conflict, or infeasible.

    ``index``/``other_index`` are waypoint indices within each plan (of the first conflict left),
    ``count`` the number of conflicting waypoint pairs left between the two plans.
    """

    plan: str
    reason: str
    index: int | None = None
    other: str | None = None
    other_index: int | None = None
    count: int = 1

    def as_dict(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if v is not None}


@dataclass
class Resolution:
    """Result of a resolution run.

    ``points`` revised (N', 4) x, y, z (ENU m), t (s); for the geometric method the same rows and
    times as the input (N' = N); the time shift inserts hover rows, see ``offsets``.
    ``remaining`` (K, 2) conflicting row pairs left (rows of ``points``), ``moved`` (N',) bool rows
    changed (position, or time for the time shift), ``iterations`` monitoring/resolution rounds.
    """

    points: np.ndarray
    iterations: int
    remaining: np.ndarray
    unresolved: list[Unresolved]
    moved: np.ndarray
    offsets: np.ndarray | None = None  # (P+1,) row start of each plan in ``points``
    initial_conflicts: int = 0

    def revised(self, original: Traffic) -> Traffic:
        """The revised plans as a :class:`Traffic` (ids, priorities and max speeds of ``original``)."""
        offsets = original.offsets if self.offsets is None else self.offsets
        wps = [self.points[offsets[k] : offsets[k + 1]] for k in range(original.n_plans)]
        return Traffic.from_arrays(original.ids, original.priority, original.max_speed, wps)


# ----------------------------------------------------------------------------------------------
# Detectors


def grid_detector(traffic: Traffic, safety_distance: float, tau: float, cell: Any = None) -> Detector:
    """The 4D-grid detector with a cell size valid for ``safety_distance`` (ValueError if ``cell`` is too small).

    Falls back to exhaustive search while ``monitoring.detect_grid`` is not available.
    """
    detect_grid = getattr(monitoring, "detect_grid", None)
    cell_size = getattr(monitoring, "cell_size", None)
    if detect_grid is None or cell_size is None:
        return monitoring.detect_exhaustive
    size = cell_size(safety_distance, tau, traffic.max_speed, cell)

    def detect(points: np.ndarray, owner: np.ndarray, d: float, t: float) -> np.ndarray:
        return detect_grid(points, owner, d, t, size)

    return detect


def _empty_pairs() -> np.ndarray:
    return np.empty((0, 2), dtype=np.int64)


# ----------------------------------------------------------------------------------------------
# Geometric resolution


def _plan_rows(offsets: np.ndarray, plans: np.ndarray) -> np.ndarray:
    """All row indices of ``plans`` (sorted plan indices), concatenated in order."""
    starts = offsets[plans]
    counts = offsets[plans + 1] - starts
    total = int(counts.sum())
    first = np.cumsum(counts) - counts
    return np.repeat(starts - first, counts) + np.arange(total)


def _fallback_direction(points: np.ndarray, owner: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Unit horizontal vector normal to the plan's heading at ``rows`` (east when hovering).

    Used when a pair is coincident (or has no component in the chosen direction): moving sideways
    to the track changes the segment speeds least.
    """
    n = points.shape[0]
    prev = np.where((rows > 0) & (owner[np.maximum(rows - 1, 0)] == owner[rows]), rows - 1, rows)
    nxt = np.where((rows < n - 1) & (owner[np.minimum(rows + 1, n - 1)] == owner[rows]), rows + 1, rows)
    v = points[nxt, :2] - points[prev, :2]
    u = np.zeros((rows.shape[0], 3))
    u[:, 0] = -v[:, 1]
    u[:, 1] = v[:, 0]
    norm = np.linalg.norm(u, axis=1)
    ok = norm > 1e-9
    u[ok] /= norm[ok, None]
    u[~ok] = (1.0, 0.0, 0.0)
    return u


def _pair_weights(priority_i, priority_j, blocked_i, blocked_j):
    """Share of each pair's manoeuvre taken by i and j: lower priority 1, equal 1/2 each.

    A blocked (frozen or infeasible) waypoint never moves; at equal priority its partner takes the
    whole manoeuvre, while a higher-priority plan never moves at all.
    """
    eq = priority_i == priority_j
    wi = np.where(priority_i < priority_j, 1.0, np.where(priority_i > priority_j, 0.0, 0.5))
    wj = 1.0 - wi
    wi2 = np.where(blocked_i, 0.0, np.where(eq & blocked_j, 1.0, wi))
    wj2 = np.where(blocked_j, 0.0, np.where(eq & blocked_i, 1.0, wj))
    return wi2, wj2


def _pair_pushes(
    points: np.ndarray, owner: np.ndarray, i: np.ndarray, j: np.ndarray, wi: np.ndarray, wj: np.ndarray,
    target: float, direction: str,
) -> tuple[np.ndarray, np.ndarray]:
    """Per pair: unit push direction ``u`` (K, 3; j moves along +u, i along -u) and the separation
    ``s`` (K,) m still needed in that direction to bring the pair ``target`` metres apart."""
    d = points[j, :3] - points[i, :3]
    h = np.hypot(d[:, 0], d[:, 1])
    dz = d[:, 2]
    if direction == "joint":
        raw = d
        s = target - np.linalg.norm(d, axis=1)
    elif direction == "horizontal":
        raw = np.column_stack([d[:, 0], d[:, 1], np.zeros_like(h)])
        s = np.sqrt(np.maximum(target * target - dz * dz, 0.0)) - h
    elif direction == "vertical":
        raw = np.column_stack([np.zeros_like(h), np.zeros_like(h), dz])
        s = np.sqrt(np.maximum(target * target - h * h, 0.0)) - np.abs(dz)
    else:
        raise ValueError(f"direction must be one of {', '.join(DIRECTIONS)}, got {direction!r}")
    s = np.maximum(s, 0.0)
    norm = np.linalg.norm(raw, axis=1)
    degenerate = norm <= 1e-9 * max(1.0, target)
    u = raw / np.where(degenerate, 1.0, norm)[:, None]
    if degenerate.any():
        if direction == "vertical":  # the mover climbs rather than descends
            up = np.where(wj[degenerate] >= wi[degenerate], 1.0, -1.0)
            u[degenerate] = np.column_stack([np.zeros_like(up), np.zeros_like(up), up])
        else:
            u[degenerate] = _fallback_direction(points, owner, i[degenerate])
    return u, s


def _leaves_altitude_band(
    points: np.ndarray, i: np.ndarray, j: np.ndarray, wi: np.ndarray, wj: np.ndarray,
    u: np.ndarray, s: np.ndarray, z_limits: tuple[float, float],
) -> np.ndarray:
    """Pairs whose push would take a mover out of ``z_limits`` (ENU z, m), or further out if it
    already is (a plan may start on the ground below the floor)."""
    lo, hi = z_limits
    out = np.zeros(i.shape[0], dtype=bool)
    for rows, sign, w in ((i, -1.0, wi), (j, 1.0, wj)):
        z = points[rows, 2]
        nz = z + sign * w * s * u[:, 2]
        out |= (w > 0) & ((nz < np.minimum(lo, z) - 1e-9) | (nz > np.maximum(hi, z) + 1e-9))
    return out


def separation_displacements(
    points: np.ndarray,
    owner: np.ndarray,
    priority: np.ndarray,
    pairs: np.ndarray,
    target: float,
    direction: str = "joint",
    blocked: np.ndarray | None = None,
    z_limits: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Displacements (m) that separate every pair to ``target`` metres, one entry per moved row.

    Returns ``rows`` (M,) sorted unique row indices and ``disp`` (M, 3) ENU metres. Each pair is
    solved independently (paper 3.1.2); a row in several conflicts combines them with
    :func:`_aggregate`. With ``z_limits`` (lowest, highest ENU z, m) a push that would take a mover
    out of that band is replaced: a vertical one by the other side of its partner, then (or a joint
    one directly) by a horizontal one, which never changes altitude.
    """
    if pairs.shape[0] == 0:
        return np.empty(0, dtype=np.int64), np.empty((0, 3))
    i, j = pairs[:, 0], pairs[:, 1]
    if blocked is None:
        blocked = np.zeros(points.shape[0], dtype=bool)
    wi, wj = _pair_weights(priority[owner[i]], priority[owner[j]], blocked[i], blocked[j])
    u, s = _pair_pushes(points, owner, i, j, wi, wj, target, direction)
    if z_limits is not None and direction != "horizontal":
        bad = _leaves_altitude_band(points, i, j, wi, wj, u, s, z_limits)
        if direction == "vertical" and bad.any():
            # over (or under) the partner instead: twice the vertical gap further. The other
            # conflicts between the same two plans pass on that side too, or consecutive
            # waypoints would go one under and one over (beyond max_speed between them).
            key = owner[i].astype(np.int64) * (int(owner.max()) + 1) + owner[j]
            fkeys, first = np.unique(key[bad], return_index=True)
            sense = -np.sign(u[bad, 2])[first]  # the side each flipped plan pair passes on
            k = np.minimum(np.searchsorted(fkeys, key), fkeys.shape[0] - 1)
            flip = (fkeys[k] == key) & (np.sign(u[:, 2]) != sense[k]) & (s > 0)
            dz = np.abs(points[j[flip], 2] - points[i[flip], 2])
            u[flip], s[flip] = -u[flip], s[flip] + 2.0 * dz
            bad = _leaves_altitude_band(points, i, j, wi, wj, u, s, z_limits)
        if bad.any():
            hu, hs = _pair_pushes(points, owner, i[bad], j[bad], wi[bad], wj[bad], target, "horizontal")
            u[bad], s[bad] = hu, hs
    rows = np.concatenate([i, j])
    vec = np.concatenate([-(wi * s)[:, None] * u, (wj * s)[:, None] * u])
    keep = np.concatenate([wi, wj]) > 0
    rows, vec = rows[keep], vec[keep]
    if rows.shape[0] == 0:
        return np.empty(0, dtype=np.int64), np.empty((0, 3))
    return _aggregate(rows, vec)


def _aggregate(rows: np.ndarray, vec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Combine displacements of the same row: per axis, the largest push in each sense.

    Pushes in the same direction do not add up (a waypoint near two consecutive waypoints of one
    plan, or near two plans on the same side), orthogonal pushes combine. Where opposite pushes
    cancel (a waypoint squeezed between two others), the largest push is taken alone.
    Returns sorted unique ``rows`` and their (M, 3) displacement.
    """
    if rows.shape[0] == 0:
        return np.empty(0, dtype=np.int64), np.empty((0, 3))
    mag = np.linalg.norm(vec, axis=1)
    order = np.lexsort((-mag, rows))
    rows, vec, mag = rows[order], vec[order], mag[order]
    start = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
    disp = np.maximum.reduceat(np.maximum(vec, 0.0), start, axis=0) + np.minimum.reduceat(
        np.minimum(vec, 0.0), start, axis=0
    )
    # squeezed between obstacles (pushes mostly cancel): take the largest push alone, which moves
    # the waypoint past the other obstacle in the next rounds instead of leaving it stuck between
    squeezed = np.linalg.norm(disp, axis=1) < SQUEEZE_RATIO * mag[start]
    disp[squeezed] = vec[start[squeezed]]
    return rows[start].astype(np.int64), disp


def _taper(disp: np.ndarray, plan: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Spread displacements to neighbouring rows of the same plan with a linear taper.

    ``disp`` (M, 3) on whole plans' rows (contiguous per plan), ``plan`` (M,) plan of each row,
    ``width`` (M,) taper half-width (waypoints) of the row's plan. A row without its own
    displacement takes the largest neighbour displacement scaled by 1 - s / (width + 1) at index
    distance s; rows with their own displacement keep it (it is what separates them).
    """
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


def _apply_feasible(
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
    R = _plan_rows(offsets, plans)  # all rows of the moved plans, sorted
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
        Dt = _taper(D[sub], own[sub], width[sub])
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


def _describe_remaining(
    traffic: Traffic,
    points: np.ndarray,
    owner: np.ndarray,
    offsets: np.ndarray,
    pairs: np.ndarray,
    frozen: np.ndarray,
    infeasible: np.ndarray,
    iterations: int,
) -> list[Unresolved]:
    """One :class:`Unresolved` per pair of plans still in conflict, with the reason."""
    if pairs.shape[0] == 0:
        return []
    i, j = pairs[:, 0], pairs[:, 1]
    key = owner[i] * traffic.n_plans + owner[j]
    _, first, counts = np.unique(key, return_index=True, return_counts=True)
    out = []
    for f, c in zip(first.tolist(), counts.tolist()):
        a, b = int(i[f]), int(j[f])
        pa, pb = int(owner[a]), int(owner[b])
        qa, qb = traffic.priority[pa], traffic.priority[pb]
        movers = [a, b] if qa == qb else ([a] if qa < qb else [b])
        if frozen[a] and frozen[b]:
            reason = "both waypoints frozen"
        elif all(frozen[m] for m in movers):
            reason = f"waypoint of lower-priority plan {traffic.ids[int(owner[movers[0]])]} frozen"
        elif all(frozen[m] or infeasible[m] for m in movers):
            reason = "cannot be separated within max_speed"
        else:
            reason = f"still in conflict after {iterations} iterations"
        out.append(
            Unresolved(
                plan=traffic.ids[pa],
                index=int(a - offsets[pa]),
                other=traffic.ids[pb],
                other_index=int(b - offsets[pb]),
                reason=reason,
                count=int(c),
            )
        )
    return out


def unique_sorted(a: np.ndarray) -> np.ndarray:
    """Sorted unique values of a 1-D integer array.

    Same result as ``np.unique(a)``, but always by sorting: numpy 2.x's hash-based ``np.unique``
    is ~80x slower on millions of distinct int64 keys (5 s vs 0.06 s on 4 M here).
    """
    a = np.sort(np.asarray(a).ravel())
    if a.size == 0:
        return a
    keep = np.empty(a.size, dtype=bool)
    keep[0] = True
    np.not_equal(a[1:], a[:-1], out=keep[1:])
    return a[keep]


class _Neighbourhood:
    """Rows by 4D cell of edge ``safety_distance`` x ``tau``, to find the rows near some rows fast.

    Built once per resolution; rows that move later are tracked apart ("dirty"), so the sorted
    keys never need rebuilding. Queries may return a superset of the true neighbours.
    """

    def __init__(self, points: np.ndarray, safety_distance: float, tau: float):
        self.width = np.array([safety_distance] * 3 + [tau], dtype=float)
        self.origin = points.min(axis=0) - 4 * self.width
        q = self._cells(points)
        self.ext = q.max(axis=0) + 6
        self.ok = float(np.prod(self.ext.astype(float))) < 2.0**62
        if not self.ok:
            return
        e = self.ext
        self.strides = np.array([e[1] * e[2] * e[3], e[2] * e[3], e[3], 1], dtype=np.int64)
        key = q @ self.strides
        self.order = np.argsort(key, kind="stable")
        self.sorted = key[self.order]
        self.key = key.copy()
        self.dirty = np.zeros(points.shape[0], dtype=bool)
        # the 27 spatial neighbour offsets; the 3 time bins of each are one contiguous key range
        sp = np.array(np.meshgrid(*[[-1, 0, 1]] * 3, indexing="ij")).reshape(3, -1).T
        self.offs = sp @ self.strides[:3]

    def _cells(self, points: np.ndarray) -> np.ndarray:
        return np.floor((points - self.origin) / self.width).astype(np.int64)

    def update(self, points: np.ndarray, rows: np.ndarray) -> bool:
        """Record that ``rows`` moved; False if they left the indexed box (then rebuild)."""
        q = self._cells(points[rows])
        if (q < 1).any() or (q > self.ext - 2).any():
            return False
        self.key[rows] = q @ self.strides
        self.dirty[rows] = True
        return True

    def near(self, rows: np.ndarray) -> np.ndarray:
        """Sorted rows in the 3^4 cell neighbourhood of ``rows`` (a superset, ``rows`` included)."""
        centre = unique_sorted(self.key[rows])
        lo = (centre[:, None] + self.offs[None, :]).ravel() - 1
        lo = unique_sorted(lo)
        hi = lo + 2
        start = np.searchsorted(self.sorted, lo, side="left")
        stop = np.searchsorted(self.sorted, hi, side="right")
        counts = stop - start
        total = int(counts.sum())
        first = np.cumsum(counts) - counts
        pos = np.repeat(start - first, counts) + np.arange(total)
        found = self.order[pos]
        d = np.flatnonzero(self.dirty)
        if d.size:
            dk = self.key[d]
            idx = np.searchsorted(lo, dk, side="right") - 1
            hit = (idx >= 0) & (dk <= hi[np.maximum(idx, 0)])
            found = np.concatenate([found, d[hit]])
        return unique_sorted(np.concatenate([found, rows]))


def redetect(
    detect: Detector,
    points: np.ndarray,
    owner: np.ndarray,
    safety_distance: float,
    tau: float,
    previous: np.ndarray,
    moved: np.ndarray,
    index: _Neighbourhood | None = None,
) -> np.ndarray:
    """Conflicts after rows ``moved`` changed, given the ``previous`` conflicts: exact, but local.

    Pairs without a moved row are unchanged. Pairs with one are found by running ``detect`` on the
    moved rows and every row in a neighbouring 4D cell of edge ``safety_distance`` x ``tau``
    (a conflicting pair is never further apart than one cell on any axis). Returns the same
    (K, 2) lexsorted pairs as ``detect`` on all points. ``index`` (kept across calls) must already
    know the moved rows' new positions (:meth:`_Neighbourhood.update`).
    """
    n = points.shape[0]
    if index is None:
        index = _Neighbourhood(points, safety_distance, tau)
    if not index.ok:
        return np.asarray(detect(points, owner, safety_distance, tau), dtype=np.int64).reshape(-1, 2)
    mv = np.zeros(n, dtype=bool)
    mv[moved] = True
    keep = previous[~(mv[previous[:, 0]] | mv[previous[:, 1]])]
    sub_rows = index.near(np.asarray(moved))
    sub = np.asarray(detect(points[sub_rows], owner[sub_rows], safety_distance, tau), dtype=np.int64)
    found = sub_rows[sub.reshape(-1, 2)]
    found = found[mv[found[:, 0]] | mv[found[:, 1]]]
    both = np.vstack([keep, found])
    if both.shape[0] == 0:
        return _empty_pairs()
    return np.unique(both, axis=0)


def _z_limits(altitude_limits: tuple[float | None, float | None] | None) -> tuple[float, float] | None:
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


def resolve_geometric(
    traffic: Traffic,
    safety_distance: float,
    tau: float,
    cell: Any = None,
    direction: str = "joint",
    max_iterations: int = 100,
    detector: Detector | None = None,
    frozen: np.ndarray | None = None,
    margin: float = 0.0,
    incremental: bool = True,
    altitude_limits: tuple[float | None, float | None] | None = None,
) -> Resolution:
    """Iterate monitoring -> geometric separation until no conflicts are left or ``max_iterations``.

    ``safety_distance`` (m) and ``tau`` (s) define a conflict; pairs are separated to
    ``safety_distance + margin`` (m). ``detector`` defaults to the 4D grid with ``cell`` (m).
    ``frozen`` (N,) bool marks waypoints that must never move. Arrival times never change and
    higher-priority plans never move; every revised segment stays within its plan's max_speed.
    After the first round only the neighbourhood of the moved waypoints is checked again
    (``incremental``, same result as a full check: see :func:`redetect`).
    ``altitude_limits`` (lowest, highest ENU z, m; either None for no bound) keeps every moved
    waypoint inside that band (see :func:`separation_displacements`); None: no bounds (the paper).
    """
    if direction not in DIRECTIONS:
        raise ValueError(f"direction must be one of {', '.join(DIRECTIONS)}, got {direction!r}")
    if not (safety_distance > 0 and tau > 0 and margin >= 0):
        raise ValueError("safety_distance and tau must be positive, margin non-negative")
    if max_iterations < 0:
        raise ValueError("max_iterations must be non-negative")
    z_limits = _z_limits(altitude_limits)
    n = traffic.points.shape[0]
    separation = float(safety_distance + margin)
    target = separation * (1 + 1e-9) + SEPARATION_EPSILON
    detect = detector or grid_detector(traffic, separation, tau, cell)
    frozen = np.zeros(n, dtype=bool) if frozen is None else np.asarray(frozen, dtype=bool).copy()
    if frozen.shape != (n,):
        raise ValueError(f"frozen must have shape ({n},), got {frozen.shape}")
    infeasible = np.zeros(n, dtype=bool)
    points = traffic.points.copy()
    owner = traffic.owner
    pairs = np.asarray(detect(points, owner, separation, tau), dtype=np.int64).reshape(-1, 2)
    initial = pairs.shape[0]
    iterations = 0
    index = _Neighbourhood(traffic.points, separation, tau) if incremental and initial else None
    while pairs.shape[0] and iterations < max_iterations:
        rows, disp = separation_displacements(
            points, owner, traffic.priority, pairs, target, direction, frozen | infeasible, z_limits
        )
        if rows.shape[0] == 0:
            break  # every remaining conflict is between immovable waypoints
        iterations += 1
        applied, block, changed = _apply_feasible(traffic, points, rows, disp, frozen, z_limits=z_limits)
        infeasible[block] = True
        if changed.shape[0]:
            if incremental:
                if index is None or not index.update(points, changed):
                    index = _Neighbourhood(points, separation, tau)
                pairs = redetect(detect, points, owner, separation, tau, pairs, changed, index)
            else:
                pairs = np.asarray(detect(points, owner, separation, tau), dtype=np.int64).reshape(-1, 2)
    moved = np.any(points != traffic.points, axis=1)
    unresolved = _describe_remaining(
        traffic, points, owner, traffic.offsets, pairs, frozen, infeasible, iterations
    )
    return Resolution(points, iterations, pairs, unresolved, moved, traffic.offsets.copy(), initial)


# ----------------------------------------------------------------------------------------------
# Continuous-mode resolution (beyond the paper)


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
    return _aggregate(rows, np.vstack([vdisp, vdisp]))


def resolve_continuous(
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
    z_limits = _z_limits(altitude_limits)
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
        _, _, changed = _apply_feasible(current, points, rows, disp, frozen, partial=True, z_limits=z_limits)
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


# ----------------------------------------------------------------------------------------------
# Time-shift baseline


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
    unresolved = _describe_remaining(traffic, points, owner, offsets, pairs, none, none, iterations)
    return Resolution(points, iterations, pairs, unresolved, changed, offsets, initial)


# ----------------------------------------------------------------------------------------------
# Deviation


def _interpolate(points: np.ndarray, offsets: np.ndarray, plan: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Positions (m) of plans ``plan`` at ``times`` (s), linear, clamped to each plan's time span."""
    n_plans = offsets.shape[0] - 1
    owner = np.repeat(np.arange(n_plans), np.diff(offsets))
    t = points[:, 3]
    lo, hi = offsets[plan], offsets[plan + 1] - 1
    tq = np.clip(times, t[lo], t[hi])
    base = min(float(t.min()), float(tq.min()))
    span = max(float(t.max()), float(tq.max())) - base + 1.0
    key = owner * span + (t - base)
    idx = np.searchsorted(key, plan * span + (tq - base), side="right") - 1
    idx = np.clip(idx, lo, hi - 1)
    # one correction step each way against rounding in the combined key
    idx = np.where((idx < hi - 1) & (t[np.minimum(idx + 1, hi)] <= tq), idx + 1, idx)
    idx = np.where((idx > lo) & (t[idx] > tq), idx - 1, idx)
    t0, t1 = t[idx], t[idx + 1]
    f = np.clip((tq - t0) / (t1 - t0), 0.0, 1.0)
    return points[idx, :3] + f[:, None] * (points[idx + 1, :3] - points[idx, :3])


def mean_deviation(original: Traffic, revised_points: Any, revised_offsets: np.ndarray | None = None) -> float:
    """Mean over all original waypoints of the 3D distance (m) to the revised plan at the same time.

    ``revised_points`` is an (N', 4) array (rows grouped per plan like ``revised_offsets``, default
    the original's), or a :class:`Resolution` / :class:`Traffic` carrying its own offsets. Revised
    plans are linearly interpolated at the original arrival times (the time shift changes times).
    """
    if hasattr(revised_points, "points"):
        revised_offsets = getattr(revised_points, "offsets", None)
        revised_points = revised_points.points
    pts = np.asarray(revised_points, dtype=float)
    offsets = original.offsets if revised_offsets is None else np.asarray(revised_offsets)
    orig = original.points
    if orig.shape[0] == 0:
        return 0.0
    if pts.shape == orig.shape and np.array_equal(offsets, original.offsets) and np.array_equal(pts[:, 3], orig[:, 3]):
        pos = pts[:, :3]
    else:
        pos = _interpolate(pts, offsets, original.owner, orig[:, 3])
    return float(np.linalg.norm(pos - orig[:, :3], axis=1).mean())
