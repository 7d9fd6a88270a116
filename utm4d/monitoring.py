"""Monitoring (paper section 3.1.1): loss-of-separation detection between 4D plans.

Pure numeric core: arrays in, arrays out. A *waypoint conflict* is a pair of waypoints of different
plans with |t_i - t_j| < tau and |p_i - p_j| < safety_distance (both strict).

* :func:`detect_grid` - the paper's 4D grid (cells dX x dY x dZ x tau), sparse: cells are integer
  keys sorted with numpy, only occupied cells exist, so memory never grows with empty airspace.
  A waypoint is compared only with waypoints in its own and the neighbouring cells, which is
  complete because every cell edge is >= safety_distance and the time bin is tau.
* :func:`detect_exhaustive` - every pair, the baseline and the test oracle (identical output).
* :func:`detect_continuous` - beyond the paper: the exact closest point of approach between the
  linearly interpolated plans, so losses between waypoint samples are found and waypoint pairs that
  never really come within safety_distance are not reported.
* :func:`detect` - Traffic in, :class:`Detection` (pairs + stats) out; what the CLI and hub call.

Positions are local ENU metres, times seconds, speeds m/s.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import numpy as np

CHUNK_PAIRS = 1 << 21  # candidate pairs examined per chunk: bounds temporaries to ~100 MB
EXHAUSTIVE_BUDGET = 1 << 22  # matrix elements per exhaustive chunk
SPEED_RTOL = 1e-9  # relative slack on the tau * v_max cell limit (float rounding of the product)
MERGE_TOL = 1e-9  # s: continuous-mode loss pieces closer than this in time are one event
_EPS = float(np.finfo(np.float64).eps)
_KEY_LIMIT = 1 << 62  # packed cell keys (with a 1-cell pad on each side) must stay below this
DENSE_PER_POINT = 16  # dense cell lookup table allowed up to this many entries per point ...
DENSE_CONST = 1 << 22  # ... plus this many (16 MB of int32)

# The 13 spatial neighbour offsets (dx, dy, dz) that are lexicographically positive: half of the
# 26 spatial neighbours. Each covers the 3 time bins t-1, t, t+1 as one contiguous key range (time
# is the innermost key digit); with the own cell (bins t, t+1, j > i) that is the forward half of
# the 3^4 neighbourhood, so every neighbouring pair of cells is visited exactly once.
_FORWARD = [
    (dx, dy, dz)
    for dx in (-1, 0, 1)
    for dy in (-1, 0, 1)
    for dz in (-1, 0, 1)
    if (dx, dy, dz) > (0, 0, 0)
]


# ----------------------------------------------------------------------------------------------
# Cell size


def cell_size(
    safety_distance: float, tau: float, max_speed: np.ndarray | float, cell: Any = None
) -> np.ndarray:
    """Spatial cell edges (dX, dY, dZ) in m: default max(delta, tau * v_max) on every axis.

    ``cell`` (scalar or 3 values, m) is checked against both of the paper's lower limits: an edge
    below ``safety_distance`` would let a conflicting pair sit two cells apart, an edge below
    ``tau * v_max`` would let a drone cross a whole cell in one period. Raises ``ValueError``
    naming the limit.
    """
    delta = float(safety_distance)
    tau = float(tau)
    if not (math.isfinite(delta) and delta > 0):
        raise ValueError(f"safety_distance must be a positive number of metres, got {safety_distance!r}")
    if not (math.isfinite(tau) and tau > 0):
        raise ValueError(f"tau must be a positive number of seconds, got {tau!r}")
    v = np.asarray(max_speed, dtype=np.float64).ravel()
    if v.size and not (np.isfinite(v).all() and (v >= 0).all()):
        raise ValueError("max_speed must be finite and non-negative")
    vmax = float(v.max()) if v.size else 0.0
    travel = tau * vmax
    if cell is None:
        return np.full(3, max(delta, travel))
    c = np.asarray(cell, dtype=np.float64).ravel()
    if c.size == 1:
        c = np.repeat(c, 3)
    if c.size != 3:
        raise ValueError(f"cell: expected 1 or 3 edges (dX, dY, dZ), got {c.size}")
    for axis, edge in zip("XYZ", c.tolist()):
        if not (math.isfinite(edge) and edge > 0):
            raise ValueError(f"cell d{axis}={edge:g} m: must be a positive number of metres")
        if edge < delta:
            raise ValueError(
                f"cell d{axis}={edge:g} m is below the safety distance delta={delta:g} m "
                "(neighbour-only checks would miss conflicts)"
            )
        if edge < travel * (1 - SPEED_RTOL):
            raise ValueError(
                f"cell d{axis}={edge:g} m is below tau*v_max = {tau:g} s * {vmax:g} m/s = {travel:g} m "
                "(a drone could cross a cell within one period)"
            )
    return c


# ----------------------------------------------------------------------------------------------
# Sparse 4D grid and neighbour candidate pairs (shared by the waypoint and continuous detectors)


@dataclass
class _Grid:
    """Points sorted by packed cell key; only occupied cells exist (as runs of equal keys)."""

    order: np.ndarray  # (N,) sorted position -> original row
    keys: np.ndarray  # (N,) sorted packed keys
    strides: np.ndarray  # (4,) key stride of x, y, z, t (t innermost: stride 1)
    key_space: int  # packed keys and neighbour queries lie in [0, key_space]

    @property
    def n_cells(self) -> int:
        k = self.keys
        return int(k.shape[0] > 0) + int(np.count_nonzero(k[1:] != k[:-1]))


def _build_grid(columns: list[np.ndarray], widths: np.ndarray) -> _Grid:
    """Bin the 4 coordinate columns x, y, z, t into cells of ``widths``; sort by packed int64 key.

    Coordinates are taken relative to their minimum (keys non-negative, any sign or magnitude of
    input). Bin widths are inflated by a few ulps of the coordinate span so that float rounding in
    ``floor((x - min) / w)`` can never put two values closer than ``w`` more than one bin apart.
    Each axis gets a 1-bin pad on both sides so neighbour offsets never wrap around. If the packed
    key would overflow int64 (huge sparse boxes), occupied bins are compressed per axis keeping
    adjacency (gaps > 1 become 2) and, if still needed, coarsened; both only add candidates.
    """
    ic, sizes = [], []
    for col, width in zip(columns, widths.tolist()):
        lo = col.min()
        span = col.max() - lo
        if not math.isfinite(span):
            raise ValueError("coordinates must be finite and their span representable")
        w = width * (1 + 1e-12) + 16 * _EPS * span
        ic.append(np.floor((col - lo) / w).astype(np.int64))  # <= span / (16 eps span) < 2^48
        sizes.append(int(np.floor(span / w)) + 3)  # = max(ic) + 3: same float operations
    if math.prod(sizes) >= _KEY_LIMIT:
        for k in range(4):
            u, inv = np.unique(ic[k], return_inverse=True)
            packed = np.concatenate(([0], np.cumsum(np.minimum(np.diff(u), 2))))
            ic[k] = packed[inv.ravel()]
            sizes[k] = int(packed[-1]) + 3
        while math.prod(sizes) >= _KEY_LIMIT:
            k = int(np.argmax(sizes))
            ic[k] //= 2
            sizes[k] = int(ic[k].max()) + 3
    s = sizes
    strides = np.array([s[1] * s[2] * s[3], s[2] * s[3], s[3], 1], dtype=np.int64)
    key = (ic[0] + 1) * strides[0]
    key += (ic[1] + 1) * strides[1]
    key += (ic[2] + 1) * strides[2]
    key += ic[3] + 1
    order = np.argsort(key)
    return _Grid(order, key[order], strides, math.prod(s))


def _position_lookup(grid: _Grid) -> Callable[[int], np.ndarray]:
    """``f(c) -> for every point (sorted), the sorted position of the first point whose cell key is
    >= its own key + c`` (c >= 0).

    When the key space is small compared with the number of points (at most DENSE_PER_POINT
    entries per point plus DENSE_CONST) a dense prefix-count table makes this one gather per point
    (from a view shifted by c, no temporaries); otherwise a binary search in the sorted keys.
    Either way memory is bounded by the number of points, never by the volume of empty airspace.
    """
    keys = grid.keys
    space = grid.key_space
    n = keys.shape[0]
    pos_t = np.int32 if n < 2**31 - 1 else np.int64
    if space <= DENSE_PER_POINT * n + DENSE_CONST:
        table = np.zeros(space + 6, dtype=pos_t)  # table[k] = number of points with key < k
        starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
        table[keys[starts] + 1] = np.diff(np.append(starts, n))
        np.cumsum(table, out=table)
        idx = keys.astype(np.int32) if space + 6 < 2**31 else keys
        return lambda c: table[c:].take(idx)
    return lambda c: np.searchsorted(keys, keys + c).astype(pos_t, copy=False)


def _blocks(grid: _Grid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidate blocks (a, b0, nb): sorted position a against positions [b0, b0 + nb).

    Per point: the later points of its own cell and all points of the next time bin of the same
    column; then for each forward spatial offset, the 3 time bins t-1..t+1 of that neighbour
    column (one contiguous key range). Each unordered pair of neighbouring points appears once.
    Forward offsets minus one bin are non-negative key offsets (the leading +1 stride dominates).
    """
    n = grid.keys.shape[0]
    find = _position_lookup(grid)
    pos = np.arange(n, dtype=np.int32 if n < 2**31 - 1 else np.int64)
    sx, sy, sz, _ = grid.strides.tolist()
    own_nb = find(2) - pos - 1  # own cell after p, and bin t+1 of the same column
    k = np.flatnonzero(own_nb)
    a, b0, nb = [k], [k + 1], [own_nb[k]]
    for dx, dy, dz in _FORWARD:
        c = dx * sx + dy * sy + dz * sz - 1
        lo = find(c)
        width = find(c + 3) - lo
        k = np.flatnonzero(width)
        a.append(k)
        b0.append(lo[k])
        nb.append(width[k])
    return np.concatenate(a), np.concatenate(b0), np.concatenate(nb)


def _expand(
    a: np.ndarray, b0: np.ndarray, nb: np.ndarray, chunk: int = CHUNK_PAIRS
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """All position pairs (a, b0..b0+nb-1) of the blocks, at most ``chunk`` per yield (a block
    may be split across yields). Built with cumulative sums of jumps (faster than np.repeat);
    positions keep the dtype of ``b0`` (int32 below 2^31 points)."""
    cs = np.zeros(nb.shape[0] + 1, dtype=np.int64)
    np.cumsum(nb, out=cs[1:])
    total = int(cs[-1])
    dtype = b0.dtype
    g0 = 0
    while g0 < total:
        g1 = min(total, g0 + chunk)
        first = int(np.searchsorted(cs, g0, side="right")) - 1
        last = int(np.searchsorted(cs, g1, side="left"))
        s = np.maximum(cs[first:last], g0) - g0  # chunk-local start of each block
        bstart = b0[first:last] + (np.maximum(cs[first:last], g0) - cs[first:last])  # first b in chunk
        bend = bstart + (np.minimum(cs[first + 1 : last + 1], g1) - g0 - s) - 1  # last b in chunk
        da = np.zeros(g1 - g0, dtype=dtype)
        db = np.ones(g1 - g0, dtype=dtype)
        da[s] = np.diff(a[first:last], prepend=0)
        db[s] = bstart - np.concatenate(([0], bend[:-1]))
        yield np.cumsum(da, dtype=dtype), np.cumsum(db, dtype=dtype)
        g0 = g1


def _neighbour_pairs(
    columns: list[np.ndarray], widths: np.ndarray, chunk: int = CHUNK_PAIRS
) -> tuple[_Grid, int, Iterator[tuple[np.ndarray, np.ndarray]]]:
    """Grid, number of candidates, and chunks of candidate pairs as *sorted positions*
    (``grid.order`` maps them to rows). Each unordered pair at most once; contains every pair with
    |coords_i - coords_j| <= widths on all four axes."""
    grid = _build_grid(columns, widths)
    a, b0, nb = _blocks(grid)
    return grid, int(nb.sum()), _expand(a, b0, nb, chunk)


# ----------------------------------------------------------------------------------------------
# Waypoint detectors


def _waypoint_hits(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, t: np.ndarray, owner: np.ndarray,
    i: np.ndarray, j: np.ndarray, safety_distance: float, tau: float,
) -> np.ndarray:
    """Indices into (i, j) of the candidate pairs in conflict. One formula for every detector so
    their outputs are bit-identical: |t_i - t_j| < tau, owner differs, dx^2 + dy^2 + dz^2 < delta^2."""
    dt = t[i]
    dt -= t[j]
    np.abs(dt, out=dt)
    k = np.flatnonzero(dt < tau)
    ii, jj = i[k], j[k]
    m = owner[ii] != owner[jj]
    k, ii, jj = k[m], ii[m], jj[m]
    dx = x[ii] - x[jj]
    dy = y[ii] - y[jj]
    dz = z[ii] - z[jj]
    d2 = dx * dx + dy * dy + dz * dz
    return k[d2 < safety_distance * safety_distance]


def _sorted_pairs(i: np.ndarray, j: np.ndarray, n: int) -> np.ndarray:
    """(K, 2) int64 with i < j per row, rows sorted lexicographically."""
    lo = np.minimum(i, j).astype(np.int64)
    hi = np.maximum(i, j).astype(np.int64)
    code = np.sort(lo * n + hi)
    return np.stack([code // n, code % n], axis=1) if code.size else np.empty((0, 2), dtype=np.int64)


def _columns(points: np.ndarray) -> tuple[np.ndarray, ...]:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 4:
        raise ValueError(f"points must be (N, 4) x, y, z, t; got shape {p.shape}")
    return tuple(np.ascontiguousarray(p[:, k]) for k in range(4))


def detect_grid(
    points: np.ndarray,
    owner: np.ndarray,
    safety_distance: float,
    tau: float,
    cell: Any,
    *,
    chunk: int = CHUNK_PAIRS,
    stats: dict | None = None,
) -> np.ndarray:
    """Conflicting waypoint pairs via the sparse 4D grid (cells ``cell`` = dX, dY, dZ m x ``tau`` s).

    Same contract as :func:`detect_exhaustive`: (K, 2) int64 global rows, i < j, lexsorted.
    Raises ``ValueError`` if a cell edge is below ``safety_distance`` (the neighbour-only check
    would be incomplete). ``stats``, if given, receives n_cells and n_candidates.
    """
    delta, tau = float(safety_distance), float(tau)
    c = np.asarray(cell, dtype=np.float64).ravel()
    if c.size == 1:
        c = np.repeat(c, 3)
    if c.size != 3 or not np.isfinite(c).all():
        raise ValueError(f"cell must be 1 or 3 finite edges in m, got {cell!r}")
    if not (delta > 0 and tau > 0):
        raise ValueError("safety_distance and tau must be positive")
    if (c < delta).any():
        # Completeness of the neighbour-only check: every edge >= delta and time bin (= tau) >= tau.
        raise ValueError(f"cell edges {c.tolist()} m must all be >= safety_distance {delta:g} m")
    x, y, z, t = _columns(points)
    owner = np.asarray(owner)
    n = x.shape[0]
    if n < 2:
        if stats is not None:
            stats.update(n_cells=n, n_candidates=0)
        return np.empty((0, 2), dtype=np.int64)
    widths = np.array([c[0], c[1], c[2], tau])
    grid, n_cand, chunks = _neighbour_pairs([x, y, z, t], widths, chunk)
    o = grid.order
    cols = (x[o], y[o], z[o], t[o], owner[o])  # sorted by cell: candidate gathers stay local
    out_i, out_j = [], []
    for pi, pj in chunks:
        k = _waypoint_hits(*cols, pi, pj, delta, tau)
        out_i.append(o[pi[k]])
        out_j.append(o[pj[k]])
    if stats is not None:
        stats.update(n_cells=grid.n_cells, n_candidates=n_cand)
    if not out_i:
        return np.empty((0, 2), dtype=np.int64)
    return _sorted_pairs(np.concatenate(out_i), np.concatenate(out_j), n)


def detect_exhaustive(
    points: np.ndarray, owner: np.ndarray, safety_distance: float, tau: float, chunk: int = 2048
) -> np.ndarray:
    """All conflicting waypoint pairs by comparing every pair: the baseline and the test oracle.

    ``points`` (N, 4) x, y, z (m), t (s); ``owner`` (N,) plan index. Returns (K, 2) int64 global row
    indices with i < j, sorted lexicographically. Each chunk of at most ``chunk`` rows is compared
    with all later rows; memory is bounded by about ``EXHAUSTIVE_BUDGET`` matrix elements.
    """
    x, y, z, t = _columns(points)
    owner = np.asarray(owner)
    n = x.shape[0]
    delta2 = float(safety_distance) ** 2
    tau = float(tau)
    out = []
    s = 0
    while s < n - 1:
        rows = max(1, min(chunk, EXHAUSTIVE_BUDGET // max(1, n - s)))
        e = min(n - 1, s + rows)
        a = slice(s, e)
        b = slice(s + 1, n)  # columns j > s; j <= i masked below
        hit = np.abs(t[a, None] - t[None, b]) < tau
        hit &= owner[a, None] != owner[None, b]
        hit &= np.arange(s, e)[:, None] < np.arange(s + 1, n)[None, :]
        dx = x[a, None] - x[None, b]
        dy = y[a, None] - y[None, b]
        dz = z[a, None] - z[None, b]
        hit &= dx * dx + dy * dy + dz * dz < delta2
        i, j = np.nonzero(hit)
        out.append(np.stack([i + s, j + s + 1], axis=1))
        s = e
    pairs = np.concatenate(out, axis=0) if out else np.empty((0, 2), dtype=np.int64)
    return pairs.astype(np.int64, copy=False)


# ----------------------------------------------------------------------------------------------
# Continuous detection: closest point of approach between linearly interpolated plans


@dataclass
class ContinuousConflicts:
    """Losses of separation of the interpolated plans, one row per event, sorted by (a, b, t_start).

    ``a`` < ``b`` plan indices; the separation |p_a(t) - p_b(t)| is < delta for t in the open
    interval (t_start, t_end) (s; t_start == t_end for a single instant), smallest (``distance``, m)
    at ``t_min``. ``ia``/``ib`` are the global rows of the waypoints starting the two segments in
    which the minimum occurs.
    """

    a: np.ndarray
    b: np.ndarray
    ia: np.ndarray
    ib: np.ndarray
    t_start: np.ndarray
    t_min: np.ndarray
    t_end: np.ndarray
    distance: np.ndarray
    stats: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.a.shape[0])

    def plan_pairs(self) -> np.ndarray:
        """(M, 2) distinct (a, b) plan pairs in loss of separation."""
        if not len(self):
            return np.empty((0, 2), dtype=np.int64)
        return np.unique(np.stack([self.a, self.b], axis=1), axis=0)

    def equals(self, other: "ContinuousConflicts") -> bool:
        names = ("a", "b", "ia", "ib", "t_start", "t_min", "t_end", "distance")
        return all(np.array_equal(getattr(self, k), getattr(other, k)) for k in names)


@dataclass
class _Segments:
    """Plan segments, coordinates as (3, S) rows x, y, z so per-axis arithmetic stays contiguous."""

    row: np.ndarray  # (S,) global row of the starting waypoint
    owner: np.ndarray  # (S,) plan index
    p0: np.ndarray  # (3, S) start, m
    v: np.ndarray  # (3, S) velocity, m/s
    mid: np.ndarray  # (3, S) midpoint, m
    radius: np.ndarray  # (S,) half length, m: the segment lies in the ball (mid, radius)
    t0: np.ndarray  # (S,) s
    t1: np.ndarray  # (S,) s

    def take(self, o: np.ndarray) -> "_Segments":
        return _Segments(
            self.row[o], self.owner[o], self.p0[:, o], self.v[:, o], self.mid[:, o], self.radius[o],
            self.t0[o], self.t1[o],
        )


def _segments(points: np.ndarray, owner: np.ndarray, offsets: np.ndarray) -> _Segments:
    """Every segment between consecutive waypoints of the same plan (plans are row-contiguous)."""
    p = np.asarray(points, dtype=np.float64)
    owner = np.asarray(owner)
    offsets = np.asarray(offsets, dtype=np.int64)
    last = offsets[1:] - 1
    mask = np.ones(p.shape[0], dtype=bool)
    mask[last[last >= 0]] = False
    row = np.flatnonzero(mask)
    row = row[row + 1 < p.shape[0]]
    if row.size and (owner[row] != owner[row + 1]).any():
        raise ValueError("offsets do not match owner: plan rows must be contiguous")
    t0, t1 = p[row, 3], p[row + 1, 3]
    p0, p1 = np.ascontiguousarray(p[row, :3].T), np.ascontiguousarray(p[row + 1, :3].T)
    d = p1 - p0
    radius = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) / 2
    return _Segments(row, owner[row], p0, d / (t1 - t0), (p0 + p1) / 2, radius, t0, t1)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _loss_pieces(seg: _Segments, i: np.ndarray, j: np.ndarray, delta: float) -> dict[str, np.ndarray]:
    """Exact CPA on each candidate segment pair over its common time interval; keep losses.

    Relative position r(s) = r0 + w s for s in [0, L] (s = t - ta), |r|^2 quadratic in s. Pairs of
    the same plan, not overlapping in time, or whose bounding balls are farther apart than delta
    (with a safety margin for rounding) are dropped first. The pair is oriented so that plan a <
    plan b, which makes every detector compute identical floats.
    """
    oi, oj = seg.owner[i], seg.owner[j]
    swap = oi > oj
    i, j = np.where(swap, j, i), np.where(swap, i, j)
    keep = oi != oj
    ta = np.maximum(seg.t0[i], seg.t0[j])
    tb = np.minimum(seg.t1[i], seg.t1[j])
    keep &= ta <= tb
    k = np.flatnonzero(keep)
    i, j, ta, tb = i[k], j[k], ta[k], tb[k]
    dm = seg.mid[:, i] - seg.mid[:, j]
    reach = (seg.radius[i] + seg.radius[j] + delta) * (1 + 1e-9) + 1e-9
    k = np.flatnonzero(_dot(dm, dm) < reach * reach)
    i, j, ta, tb = i[k], j[k], ta[k], tb[k]
    vi, vj = seg.v[:, i], seg.v[:, j]
    r0 = (seg.p0[:, i] + vi * (ta - seg.t0[i])) - (seg.p0[:, j] + vj * (ta - seg.t0[j]))
    w = vi - vj
    length = tb - ta
    aa = _dot(w, w)
    bb = _dot(r0, w)
    moving = aa > 0
    s_min = np.where(moving, -bb / np.where(moving, aa, 1.0), 0.0)
    s_min = np.clip(s_min, 0.0, length)
    rm = r0 + w * s_min
    d2 = _dot(rm, rm)
    d2max = delta * delta
    k = np.flatnonzero(d2 < d2max)
    i, j, ta, tb, length = i[k], j[k], ta[k], tb[k], length[k]
    aa, bb, s_min, d2, moving = aa[k], bb[k], s_min[k], d2[k], moving[k]
    r0, w = r0[:, k], w[:, k]
    cc = _dot(r0, r0)
    # roots of aa s^2 + 2 bb s + (cc - delta^2) = 0 bracket the loss; disc > 0 since min < delta
    disc = np.maximum(bb * bb - aa * (cc - d2max), 0.0)
    safe_a = np.where(moving, aa, 1.0)
    root = np.sqrt(disc)
    s0 = np.where(moving, (-bb - root) / safe_a, -np.inf)
    s1 = np.where(moving, (-bb + root) / safe_a, np.inf)
    # exact piece ends when the loss reaches them (so touching pieces merge into one event)
    rl = r0 + w * length
    start = np.where((cc < d2max) | (s0 <= 0), ta, ta + np.clip(s0, 0.0, length))
    end = np.where((_dot(rl, rl) < d2max) | (s1 >= length), tb, ta + np.clip(s1, 0.0, length))
    return {
        "a": seg.owner[i].astype(np.int64),
        "b": seg.owner[j].astype(np.int64),
        "ia": seg.row[i].astype(np.int64),
        "ib": seg.row[j].astype(np.int64),
        "t_start": start,
        "t_min": ta + s_min,
        "t_end": end,
        "distance": np.sqrt(d2),
    }


_PIECE_KEYS = ("a", "b", "ia", "ib", "t_start", "t_min", "t_end", "distance")


def _merge_pieces(pieces: list[dict[str, np.ndarray]], stats: dict) -> ContinuousConflicts:
    """Join loss pieces of the same plan pair that touch in time into events (pieces of one plan
    pair partition their common time, so sorting by start and chaining is enough)."""
    cat = {k: (np.concatenate([p[k] for p in pieces]) if pieces else np.empty(0)) for k in _PIECE_KEYS}
    for k in ("a", "b", "ia", "ib"):
        cat[k] = cat[k].astype(np.int64)
    n = cat["a"].shape[0]
    stats["n_pieces"] = n
    if n == 0:
        return ContinuousConflicts(**{k: cat[k] for k in _PIECE_KEYS}, stats=stats)
    o = np.lexsort((cat["ib"], cat["ia"], cat["t_end"], cat["t_start"], cat["b"], cat["a"]))
    c = {k: v[o] for k, v in cat.items()}
    new = np.ones(n, dtype=bool)
    new[1:] = (
        (c["a"][1:] != c["a"][:-1])
        | (c["b"][1:] != c["b"][:-1])
        | (c["t_start"][1:] > c["t_end"][:-1] + MERGE_TOL)
    )
    first = np.flatnonzero(new)
    ev = np.cumsum(new) - 1
    best_o = np.lexsort((np.arange(n), c["distance"], ev))
    best = best_o[np.flatnonzero(np.r_[True, ev[best_o][1:] != ev[best_o][:-1]])]
    return ContinuousConflicts(
        a=c["a"][first],
        b=c["b"][first],
        ia=c["ia"][best],
        ib=c["ib"][best],
        t_start=c["t_start"][first],
        t_min=c["t_min"][best],
        t_end=np.maximum.reduceat(c["t_end"], first),
        distance=c["distance"][best],
        stats=stats,
    )


def detect_continuous(
    points: np.ndarray,
    owner: np.ndarray,
    offsets: np.ndarray,
    safety_distance: float,
    tau: float | None = None,
    cell: Any = None,
    *,
    chunk: int = CHUNK_PAIRS,
) -> ContinuousConflicts:
    """Exact losses of separation between the linearly interpolated plans (beyond the paper).

    Segments are binned by their midpoint (x, y, z, t) in a sparse grid whose edges are at least the
    largest segment extent on that axis + ``safety_distance`` (and at least ``cell``), and whose
    time bin is at least the longest segment duration (and ``tau``): then any two segments that are
    ever closer than delta at a common time are in neighbouring cells. Each candidate pair gets the
    exact closest point of approach over its common time interval. Plans do not exist outside their
    own time span.
    """
    delta = float(safety_distance)
    if not delta > 0:
        raise ValueError("safety_distance must be positive")
    seg = _segments(points, owner, offsets)
    stats: dict[str, Any] = {"n_segments": int(seg.row.shape[0])}
    if seg.row.shape[0] < 2:
        stats.update(n_cells=int(seg.row.shape[0]), n_candidates=0)
        return _merge_pieces([], stats)
    ext = 2 * np.abs(seg.mid - seg.p0).max(axis=1)  # largest segment extent per axis, m
    dur = float((seg.t1 - seg.t0).max())
    c = np.zeros(3) if cell is None else np.broadcast_to(np.asarray(cell, dtype=np.float64).ravel(), (3,))
    widths = np.append(np.maximum(c, ext * (1 + 1e-9) + delta), max(float(tau or 0.0), dur))
    columns = [seg.mid[0], seg.mid[1], seg.mid[2], (seg.t0 + seg.t1) / 2]
    grid, n_cand, chunks = _neighbour_pairs(columns, widths, chunk)
    by_cell = seg.take(grid.order)
    pieces = [_loss_pieces(by_cell, i, j, delta) for i, j in chunks]
    stats.update(n_cells=grid.n_cells, n_candidates=n_cand, cell=widths[:3].tolist(), time_bin=float(widths[3]))
    return _merge_pieces(pieces, stats)


def detect_continuous_exhaustive(
    points: np.ndarray, owner: np.ndarray, offsets: np.ndarray, safety_distance: float, chunk: int = CHUNK_PAIRS
) -> ContinuousConflicts:
    """Continuous detection over every pair of segments: the oracle for :func:`detect_continuous`."""
    delta = float(safety_distance)
    seg = _segments(points, owner, offsets)
    s = seg.row.shape[0]
    stats: dict[str, Any] = {"n_segments": s, "n_candidates": s * (s - 1) // 2}
    pieces = []
    rows = max(1, chunk // max(1, s))
    for a in range(0, s, rows):
        ii, jj = np.meshgrid(np.arange(a, min(s, a + rows)), np.arange(s), indexing="ij")
        m = ii < jj
        pieces.append(_loss_pieces(seg, ii[m], jj[m], delta))
    return _merge_pieces(pieces, stats)


# ----------------------------------------------------------------------------------------------
# Convenience: Traffic in, result + stats out


MODES = ("waypoint", "continuous", "exhaustive")


@dataclass
class Detection:
    """Result of :func:`detect`. ``pairs`` (K, 2) global waypoint rows for waypoint/exhaustive
    modes (empty in continuous mode); ``continuous`` the loss events in continuous mode."""

    mode: str
    pairs: np.ndarray
    continuous: ContinuousConflicts | None
    stats: dict

    @property
    def n_conflicts(self) -> int:
        return len(self.continuous) if self.continuous is not None else int(self.pairs.shape[0])

    def records(self, traffic: Any) -> list[dict[str, Any]]:
        """Conflicts as JSON-ready dicts (plan ids, per-plan waypoint indices after resampling).

        waypoint/exhaustive: ``{a, ia, b, ib, ta, tb, distance}``; continuous:
        ``{a, b, t_start, t_min, t_end, distance, ia, ib}`` with ia/ib the segment-start waypoints
        at the minimum. Times s, distances m.
        """
        ids = traffic.ids
        if self.continuous is not None:
            c = self.continuous
            ia = traffic.local_index(c.ia).tolist()
            ib = traffic.local_index(c.ib).tolist()
            return [
                {"a": ids[a], "b": ids[b], "t_start": ts, "t_min": tm, "t_end": te, "distance": d, "ia": i, "ib": j}
                for a, b, ts, tm, te, d, i, j in zip(
                    c.a.tolist(), c.b.tolist(), c.t_start.tolist(), c.t_min.tolist(), c.t_end.tolist(),
                    c.distance.tolist(), ia, ib,
                )
            ]
        i, j = self.pairs[:, 0], self.pairs[:, 1]
        p = traffic.points
        dist = np.sqrt(((p[i, :3] - p[j, :3]) ** 2).sum(axis=1))
        return [
            {"a": ids[oa], "ia": la, "b": ids[ob], "ib": lb, "ta": ta, "tb": tb, "distance": d}
            for oa, la, ob, lb, ta, tb, d in zip(
                traffic.owner[i].tolist(), traffic.local_index(i).tolist(), traffic.owner[j].tolist(),
                traffic.local_index(j).tolist(), p[i, 3].tolist(), p[j, 3].tolist(), dist.tolist(),
            )
        ]


def detect(
    traffic: Any, safety_distance: float, tau: float, cell: Any = None, mode: str = "waypoint"
) -> Detection:
    """Detect conflicts in a :class:`~utm4d.plans.Traffic` (already resampled to ``tau``).

    ``cell`` defaults to :func:`cell_size` over the traffic's max speeds and is validated against
    the paper's limits (``ValueError``). ``mode``: ``waypoint`` (4D grid), ``exhaustive`` (all
    pairs, same result) or ``continuous`` (exact CPA of the interpolated plans). Stats: mode,
    n_plans, n_points, n_cells, n_candidates, n_conflicts, n_plan_pairs, cell, delta, tau, seconds.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}; got {mode!r}")
    c = cell_size(safety_distance, tau, traffic.max_speed, cell)
    n = int(traffic.points.shape[0])
    stats: dict[str, Any] = {
        "mode": mode,
        "n_plans": int(traffic.n_plans),
        "n_points": n,
        "delta": float(safety_distance),
        "tau": float(tau),
        "cell": c.tolist(),
    }
    t0 = time.perf_counter()
    cont = None
    if mode == "waypoint":
        pairs = detect_grid(traffic.points, traffic.owner, safety_distance, tau, c, stats=stats)
    elif mode == "exhaustive":
        pairs = detect_exhaustive(traffic.points, traffic.owner, safety_distance, tau)
        stats.update(n_cells=None, n_candidates=n * (n - 1) // 2)
    else:
        cont = detect_continuous(traffic.points, traffic.owner, traffic.offsets, safety_distance, tau, c)
        pairs = np.empty((0, 2), dtype=np.int64)
        stats.update({k: cont.stats[k] for k in ("n_segments", "n_cells", "n_candidates", "n_pieces")})
    stats["seconds"] = time.perf_counter() - t0
    if cont is not None:
        stats["n_conflicts"] = len(cont)
        stats["n_plan_pairs"] = int(cont.plan_pairs().shape[0])
    else:
        stats["n_conflicts"] = int(pairs.shape[0])
        owners = traffic.owner[pairs] if pairs.size else np.empty((0, 2), dtype=np.int64)
        stats["n_plan_pairs"] = int(np.unique(owners, axis=0).shape[0]) if owners.size else 0
    return Detection(mode, pairs, cont, stats)
