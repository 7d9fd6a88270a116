"""The sparse 4D grid shared by every detector (paper section 3.1.1): cells as sorted integer keys.

Points (waypoints, or segment midpoints) are binned into cells of given widths on x, y, z (m) and
t (s); only occupied cells exist, as runs of equal packed int64 keys in one sorted array, so memory
grows with the number of points, never with the volume of empty airspace. Two queries:

* :func:`neighbour_pairs` - every unordered pair of points in the same or neighbouring cells, each
  once (the detectors' self-join), in bounded chunks;
* :class:`GridIndex` - the points of an indexed set in the neighbourhood of arbitrary query points
  (incremental re-detection).

An axis whose whole span fits in a few cells is *collapsed* to one bin: every point is then its
neighbour on that axis, which only adds candidates, but saves two thirds of the lookups per such
axis (the paper's 200 m airspace height is 3-4 cells of 60 m).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np

CHUNK_PAIRS = 1 << 21  # candidate pairs examined per chunk: bounds temporaries to ~100 MB
DENSE_PER_POINT = 32  # dense cell lookup table allowed up to this many entries per point ...
DENSE_CONST = 1 << 22  # ... plus this many (16 MB of int32)
COLLAPSE_BINS = 4  # a spatial axis spanning at most this many cells is binned as one
_EPS = float(np.finfo(np.float64).eps)
_KEY_LIMIT = 1 << 62  # packed cell keys (with a 1-cell pad on each side) must stay below this


@dataclass
class Binning:
    """How coordinates map to cells: ``floor((c - lo) / width) + 1`` per axis (0 and size-1 are pads).

    ``collapsed`` axes have one bin (0) and no pads: no neighbour offset steps along them. ``compress`` (per axis, or None) maps raw bins to packed ones
    when the plain key space would overflow int64 (huge sparse boxes); packing keeps adjacency.
    """

    lo: np.ndarray  # (4,) minimum per axis
    width: np.ndarray  # (4,) bin width per axis (inflated by a few ulps)
    sizes: list[int]  # bins per axis including both pads
    collapsed: list[bool]
    strides: np.ndarray  # (4,) key stride of x, y, z, t (t innermost: stride 1)
    compress: list[tuple[np.ndarray, np.ndarray] | None]  # (raw bins, packed bins) or None
    coarsen: list[int]  # right shift applied after packing (only when still too large)

    @property
    def key_space(self) -> int:
        return math.prod(self.sizes)

    def bins(self, columns: list[np.ndarray], clamp: bool = False) -> list[np.ndarray]:
        """Padded integer bins (>= 0) of the 4 coordinate columns; ``clamp`` puts points outside the
        indexed range into the pad cells (which keeps every true neighbour a neighbour)."""
        out = []
        for k, col in enumerate(columns):
            if self.collapsed[k]:
                out.append(np.zeros(col.shape[0], dtype=np.int64))
                continue
            raw = np.floor((col - self.lo[k]) / self.width[k])
            if clamp:
                hi = self.compress[k][0][-1] + 1 if self.compress[k] is not None else self.sizes[k] - 2
                raw = np.clip(raw, -1, hi)
            ic = raw.astype(np.int64)
            if self.compress[k] is not None:
                ic = _packed(ic, *self.compress[k])
            if self.coarsen[k]:
                ic = np.floor_divide(ic, 1 << self.coarsen[k])
            out.append(ic + 1)
        return out

    def keys(self, columns: list[np.ndarray], clamp: bool = False) -> np.ndarray:
        ic = self.bins(columns, clamp)
        key = ic[0] * self.strides[0]
        key += ic[1] * self.strides[1]
        key += ic[2] * self.strides[2]
        key += ic[3]
        return key

    def spatial_offsets(self, forward: bool) -> list[int]:
        """Key offsets of the spatial neighbour columns over the axes that are not collapsed:
        all 3^k (``forward`` False) or the lexicographically positive half (without 0)."""
        axes = [k for k in range(3) if not self.collapsed[k]]
        out = []
        for d in itertools.product((-1, 0, 1), repeat=len(axes)):
            if forward and not d > (0,) * len(axes):
                continue
            out.append(int(sum(dk * int(self.strides[k]) for dk, k in zip(d, axes))))
        return out


def _packed(ic: np.ndarray, raw: np.ndarray, packed: np.ndarray) -> np.ndarray:
    """Map raw bins to packed bins; a bin between occupied ones maps to the packed bin after the
    previous occupied one + 1 (so distances of 1 stay 1 and larger gaps stay > 1)."""
    pos = np.searchsorted(raw, ic)
    exact = (pos < raw.shape[0]) & (raw[np.minimum(pos, raw.shape[0] - 1)] == ic)
    before = np.maximum(pos - 1, 0)
    return np.where(exact, packed[np.minimum(pos, raw.shape[0] - 1)],
                    np.where(pos == 0, packed[0] - 1, packed[before] + 1))


def make_binning(columns: list[np.ndarray], widths: np.ndarray) -> Binning:
    """Bins for the 4 coordinate columns x, y, z, t with the given minimum ``widths``.

    Coordinates are taken relative to their minimum. Widths are inflated by a few ulps of the span
    so that float rounding in ``floor((x - lo) / w)`` can never put two values closer than ``w``
    more than one bin apart. A spatial axis spanning at most ``COLLAPSE_BINS`` bins is collapsed.
    If the packed key would overflow int64 (huge sparse boxes), occupied bins are compressed per
    axis keeping adjacency (gaps > 1 become 2) and, if still needed, coarsened; both only add
    candidates.
    """
    lo = np.zeros(4)
    width = np.ones(4)
    sizes, collapsed = [], []
    raw_bins = []
    for k, (col, w_min) in enumerate(zip(columns, np.asarray(widths, dtype=float).tolist())):
        c_lo = float(col.min()) if col.size else 0.0
        span = (float(col.max()) - c_lo) if col.size else 0.0
        if not math.isfinite(span):
            raise ValueError("coordinates must be finite and their span representable")
        w = w_min * (1 + 1e-12) + 16 * _EPS * span
        lo[k], width[k] = c_lo, w
        n_bins = int(math.floor(span / w)) + 1 if w > 0 else 1
        flat = k < 3 and n_bins <= COLLAPSE_BINS
        collapsed.append(flat)
        sizes.append(1 if flat else n_bins + 2)
        raw_bins.append(None if flat else np.floor((col - c_lo) / w).astype(np.int64))
    compress: list[tuple[np.ndarray, np.ndarray] | None] = [None] * 4
    coarsen = [0] * 4
    if math.prod(sizes) >= _KEY_LIMIT:
        for k in range(4):
            if collapsed[k]:
                continue
            u = np.unique(raw_bins[k])
            packed = np.concatenate(([0], np.cumsum(np.minimum(np.diff(u), 2)))).astype(np.int64)
            compress[k] = (u, packed)
            sizes[k] = int(packed[-1]) + 3
        while math.prod(sizes) >= _KEY_LIMIT:
            k = int(np.argmax(sizes))
            coarsen[k] += 1
            sizes[k] = ((sizes[k] - 3) >> 1) + 3
    s = sizes
    strides = np.array([s[1] * s[2] * s[3], s[2] * s[3], s[3], 1], dtype=np.int64)
    return Binning(lo, width, sizes, collapsed, strides, compress, coarsen)


@dataclass
class Grid:
    """Points sorted by packed cell key; only occupied cells exist (as runs of equal keys)."""

    binning: Binning
    order: np.ndarray  # (N,) sorted position -> original row
    keys: np.ndarray  # (N,) sorted packed keys
    _table: np.ndarray | None = None  # dense prefix counts, built on first use (see first_at)

    @property
    def dense(self) -> bool:
        """Whether a dense prefix-count table over the key space is affordable (bounded by the
        number of points, never by the volume of empty airspace)."""
        return self.key_space <= DENSE_PER_POINT * self.keys.shape[0] + DENSE_CONST

    def first_at(self, query: np.ndarray) -> np.ndarray:
        """Sorted position of the first point whose key is >= each ``query`` key (any integers)."""
        if not self.dense:
            return np.searchsorted(self.keys, query)
        if self._table is None:
            n = self.keys.shape[0]
            table = np.zeros(self.key_space + 2, dtype=np.int32 if n < 2**31 - 1 else np.int64)
            starts = np.flatnonzero(np.r_[True, self.keys[1:] != self.keys[:-1]])
            table[self.keys[starts] + 1] = np.diff(np.append(starts, n))
            np.cumsum(table, out=table)  # table[k] = number of points with key < k
            self._table = table
        return self._table.take(np.clip(query, 0, self._table.shape[0] - 1))

    @property
    def strides(self) -> np.ndarray:
        return self.binning.strides

    @property
    def key_space(self) -> int:
        return self.binning.key_space

    @property
    def n_cells(self) -> int:
        k = self.keys
        return int(k.shape[0] > 0) + int(np.count_nonzero(k[1:] != k[:-1]))


def build_grid(columns: list[np.ndarray], widths: np.ndarray, binning: Binning | None = None) -> Grid:
    """Bin the 4 coordinate columns x, y, z, t (see :func:`make_binning`) and sort by cell key.

    With a given ``binning`` (of another point set) points outside its range are clamped into its
    pad cells, which keeps every pair of neighbours neighbours.
    """
    b = binning if binning is not None else make_binning(columns, widths)
    key = b.keys(columns, clamp=binning is not None)
    order = np.argsort(key, kind="stable")
    return Grid(b, order, key[order])


def _position_lookup(grid: Grid) -> Callable[[int], np.ndarray]:
    """``f(c) -> for every point (sorted), the sorted position of the first point whose cell key is
    >= its own key + c``.

    When the key space is small compared with the number of points (at most DENSE_PER_POINT
    entries per point plus DENSE_CONST) a dense prefix-count table makes this one gather per point;
    otherwise a binary search in the sorted keys. Either way memory is bounded by the number of
    points, never by the volume of empty airspace.
    """
    keys = grid.keys
    space = grid.key_space
    n = keys.shape[0]
    pos_t = np.int32 if n < 2**31 - 1 else np.int64
    if grid.dense:
        grid.first_at(keys[:1])  # builds the table
        table = grid._table
        idx = keys.astype(np.int32) if space + 2 < 2**31 else keys
        return lambda c: table[c:].take(idx)  # c >= 0 and key + c <= key_space (top pad empty)
    search_keys = keys.astype(np.int32) if space < 2**31 - 8 else keys

    def search(c: int) -> np.ndarray:
        return np.searchsorted(search_keys, search_keys + c).astype(pos_t, copy=False)

    return search


def _blocks(grid: Grid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidate blocks (a, b0, nb): sorted position a against positions [b0, b0 + nb).

    Per point: the later points of its own cell and all points of the next time bin of the same
    column; then for each forward spatial offset, the 3 time bins t-1..t+1 of that neighbour
    column (one contiguous key range). Each unordered pair of neighbouring points appears once.
    """
    n = grid.keys.shape[0]
    find = _position_lookup(grid)
    pos = np.arange(n, dtype=np.int32 if n < 2**31 - 1 else np.int64)
    own_nb = find(2) - pos - 1  # own cell after p, and bin t+1 of the same column
    k = np.flatnonzero(own_nb)
    a, b0, nb = [k], [k + 1], [own_nb[k]]
    for off in grid.binning.spatial_offsets(forward=True):
        lo = find(off - 1)
        width = find(off + 2) - lo
        k = np.flatnonzero(width)
        a.append(k)
        b0.append(lo[k])
        nb.append(width[k])
    return np.concatenate(a), np.concatenate(b0), np.concatenate(nb)


def expand(
    a: np.ndarray, b0: np.ndarray, nb: np.ndarray, chunk: int = CHUNK_PAIRS
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """All position pairs (a, b0..b0+nb-1) of the blocks, at most ``chunk`` per yield (a block
    may be split across yields). Built with cumulative sums of jumps (faster than np.repeat)."""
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


def self_pairs(grid: Grid, chunk: int = CHUNK_PAIRS) -> tuple[int, Iterator[tuple[np.ndarray, np.ndarray]]]:
    """Number of candidates and chunks of candidate pairs of ``grid``'s own points, as *sorted
    positions* (``grid.order`` maps them to rows), each unordered neighbouring pair once."""
    a, b0, nb = _blocks(grid)
    return int(nb.sum()), expand(a, b0, nb, chunk)


def neighbour_pairs(
    columns: list[np.ndarray], widths: np.ndarray, chunk: int = CHUNK_PAIRS
) -> tuple[Grid, int, Iterator[tuple[np.ndarray, np.ndarray]]]:
    """Grid, number of candidates, and chunks of candidate pairs as *sorted positions*
    (``grid.order`` maps them to rows). Each unordered pair at most once; contains every pair with
    |coords_i - coords_j| <= widths on all four axes."""
    grid = build_grid(columns, widths)
    n_cand, chunks = self_pairs(grid, chunk)
    return grid, n_cand, chunks


def ranges_near(grid: Grid, query_keys: np.ndarray, later: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per query key: the sorted-position ranges of ``grid`` in its 3^4 cell neighbourhood, and
    ``later`` time cells more after it (the neighbourhood of the same point up to that much later).

    Returns (query index, start, count) per non-empty range; positions index ``grid.order``.
    """
    offs = np.asarray(grid.binning.spatial_offsets(forward=False), dtype=np.int64)
    lo = (query_keys[:, None] + offs[None, :] - 1).ravel()
    q = np.repeat(np.arange(query_keys.shape[0]), offs.shape[0])
    start = grid.first_at(lo)
    stop = grid.first_at(lo + 3 + (0 if grid.binning.collapsed[3] else int(later)))
    count = stop - start
    k = np.flatnonzero(count)
    return q[k], start[k], count[k]


def gather_ranges(start: np.ndarray, count: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(range index, position) for every position in the ranges [start, start + count)."""
    total = int(count.sum())
    if total == 0:
        return np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64)
    first = np.cumsum(count) - count
    which = np.repeat(np.arange(count.shape[0]), count)
    return which, np.repeat(start - first, count) + np.arange(total)
