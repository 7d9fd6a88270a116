"""Continuous detection kept current under local changes: what an iterative resolver re-checks.

A resolution round moves a few waypoints (or delays the rest of a few plans); only the segments
next to them can gain or lose a loss of separation. :class:`LossMonitor` does the full continuous
detection once, keeps the loss pieces, and after each change re-examines only the changed
segments against their 3^4 cell neighbourhood:

* segments unchanged since the index was built are found in its sorted cell keys;
* segments changed since ("dirty") are kept in a second, small sorted index, rebuilt per update;
  once they are a fifth of all segments, everything is re-indexed.

Both use the binning of the first detection; a changed segment longer than its caps is binned as
several pieces, and one outside the indexed box is clamped into the pad cells, so the result is
exactly that of a full :func:`~utm4d.monitoring.continuous.loss_pieces` on the current plans (a
property test checks it). Plans keep their rows: waypoints move and times change, none is added.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..arrays import first_of_pairs, unique_pairs, unique_sorted
from .continuous import (
    ContinuousConflicts,
    Pieces,
    Segments,
    _bins,
    _pieces_per_segment,
    _segments_from,
    bin_entries,
    cpa_pieces,
    merge_pieces,
    segment_rows,
    segments_at,
)
from .grid import Grid, build_grid, gather_ranges, ranges_near, self_pairs

REBUILD_FRACTION = 0.2  # re-index everything once this share of the segments has changed


class LossMonitor:
    """Loss pieces (< ``threshold`` m) of the plans in ``points``, updated by :meth:`update`.

    ``points`` (N, 4) x, y, z (m), t (s), ``owner`` (N,) plan index, ``offsets`` (P+1,) as in
    :class:`~utm4d.plans.Traffic`. Segment ids are the positions in :attr:`rows` (the segment's
    first waypoint row); :attr:`pieces` carries them as ``sa``/``sb``. ``reach`` (m, >= threshold)
    sizes the cells, so that :meth:`probe` can look that far.
    """

    def __init__(
        self, points: np.ndarray, owner: np.ndarray, offsets: np.ndarray, threshold: float,
        tau: float | None = None, cell: Any = None, reach: float | None = None,
    ):
        self.threshold = float(threshold)
        self.reach = self.threshold if reach is None else max(float(reach), self.threshold)
        if not self.threshold > 0:
            raise ValueError("threshold must be positive")
        self.tau, self.cell = tau, cell
        self.owner = np.asarray(owner)
        self.rows = segment_rows(self.owner, offsets)
        if self.rows.size and (self.owner[self.rows] != self.owner[self.rows + 1]).any():
            raise ValueError("offsets do not match owner: plan rows must be contiguous")
        self.seg_of_row = np.full(self.owner.shape[0], -1, dtype=np.int64)
        self.stats: dict[str, Any] = {"rebuilds": 0, "updates": 0, "queried": 0}
        self._index(np.asarray(points, dtype=np.float64))

    @property
    def n_segments(self) -> int:
        return int(self.rows.shape[0])

    def losses(self) -> ContinuousConflicts:
        """The current pieces merged into loss events (as :func:`detect_continuous` reports)."""
        return merge_pieces(self.pieces, {})

    # -- indexing --------------------------------------------------------------------------

    def _index(self, points: np.ndarray, detect: bool = True) -> None:
        """Index every segment as it is now; with ``detect``, find all pieces (a full detection),
        else keep the (current) pieces under the new ids.

        Segment ids are renumbered in cell order (unless some are binned in pieces), so that the
        gathers of every later query stay local.
        """
        self.stats["rebuilds"] += 1
        if not detect:
            old_rows = (self.rows[self.pieces.sa], self.rows[self.pieces.sb])
        rows = np.sort(self.rows)
        s = rows.shape[0]
        a, b = points[rows], points[rows + 1]
        self.dirty = np.zeros(s, dtype=bool)
        self._dirty_grid: Grid | None = None
        self._dirty_parent = np.empty(0, dtype=np.int64)
        d = (b - a).T
        self.bins = _bins(np.abs(d[:3]), d[3], self.reach, self.tau, self.cell)
        split = s >= 2 and _pieces_per_segment(np.abs(d[:3]), d[3], self.bins) is not None
        if s < 2:
            self.rows, self.static = rows, None
            self.seg = _segments_from(a, b, rows, self.owner[rows])
            self.seg_of_row[rows] = np.arange(s)
            self.pieces = Pieces.empty(with_ids=True)
            return
        if split:
            self.seg = _segments_from(a, b, rows, self.owner[rows])
            parent, cols = bin_entries(self.seg, self.bins)
            grid = build_grid(cols, self.bins.widths)
            self._static_parent = parent[grid.order]
        else:
            mid = (a + 0.5 * (b - a)).T
            grid = build_grid([mid[0], mid[1], mid[2], mid[3]], self.bins.widths)
            o = grid.order
            rows, a, b = rows[o], a[o], b[o]
            self.seg = _segments_from(a, b, rows, self.owner[rows])
            self._static_parent = np.arange(s)
        self.rows = rows
        self.seg_of_row[rows] = np.arange(s)
        self.static = grid
        if not detect:
            self.pieces.sa, self.pieces.sb = self.seg_of_row[old_rows[0]], self.seg_of_row[old_rows[1]]
            return
        _, chunks = self_pairs(grid)
        parts = []
        for pi, pj in chunks:
            i, j = self._static_parent[pi], self._static_parent[pj]
            if split:
                i, j = unique_pairs(i, j, s, ordered=False)
            parts.append(cpa_pieces(self.seg, i, self.seg, j, self.threshold, with_ids=True))
        pieces = Pieces.concat(parts) if parts else Pieces.empty(with_ids=True)
        if split and len(pieces):
            pieces = pieces.take(first_of_pairs(pieces.sa, pieces.sb, s))
        self.pieces = pieces

    def _near(self, grid: Grid | None, parent: np.ndarray, qkeys: np.ndarray, qparent: np.ndarray,
              later: int = 0):
        """(query segment, indexed segment) candidate pairs of query entries in ``grid`` (and in
        the ``later`` time cells after theirs)."""
        if grid is None or grid.keys.shape[0] == 0 or qkeys.shape[0] == 0:
            e = np.empty(0, dtype=np.int64)
            return e, e
        q, start, count = ranges_near(grid, qkeys, later)
        which, pos = gather_ranges(start, count)
        return qparent[q[which]], parent[pos]  # parent: by sorted position

    def _candidates(self, probe: Segments, later: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """Pairs (probe index, current segment id) in neighbouring cells (up to ``later`` time
        cells later): every current segment is found either in the static index (unless dirty)
        or in the dirty one."""
        qparent, qcols = bin_entries(probe, self.bins)
        qkeys = self.static.binning.keys(qcols, clamp=True)
        qi, si = self._near(self.static, self._static_parent, qkeys, qparent, later)
        keep = ~self.dirty[si]
        qd, sd = self._near(self._dirty_grid, self._dirty_parent, qkeys, qparent, later)
        return np.concatenate([qi[keep], qd]), np.concatenate([si[keep], sd])

    def near_later(self, rows: np.ndarray, later: float, threshold: float | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
        """(index into ``rows``, segment id) pairs, unique: the current segments of the other plans
        that the segment starting at each waypoint row may come within ``threshold`` m of (default
        the monitor's, at most its ``reach``) when it is flown later, its start and/or end by up
        to ``later`` s (a delay, or a slow-down that stretches it). Found in the cells of its
        entries and the time cells up to ``later`` after them, kept where the bounding balls are
        that close and the times can overlap: a superset of every pair a delayed copy of these
        segments is in loss with, without one query per delay."""
        thr = self.threshold if threshold is None else float(threshold)
        if thr > self.reach:
            raise ValueError("threshold above the monitor's reach (its cells would be too small)")
        e = np.empty(0, dtype=np.int64)
        rows = np.asarray(rows, dtype=np.int64)
        if self.static is None or rows.size == 0:
            return e, e
        base = self.seg.take(self.seg_of_row[rows])
        cells = int(np.ceil(max(float(later), 0.0) / float(self.bins.widths[3]))) if self.bins.widths[3] > 0 else 0
        qi, si = self._candidates(base, cells)
        seg = self.seg
        reach = (base.radius[qi] + seg.radius[si] + thr) * (1 + 1e-9) + 1e-9  # space first: it keeps fewest
        d = base.mid[0, qi] - seg.mid[0, si]
        d2 = d * d
        d = base.mid[1, qi] - seg.mid[1, si]
        d2 += d * d
        d = base.mid[2, qi] - seg.mid[2, si]
        d2 += d * d
        k = np.flatnonzero(d2 < reach * reach)
        qi, si = qi[k], si[k]
        ok = (base.owner[qi] != seg.owner[si]) & (seg.t1[si] >= base.t0[qi]) & (seg.t0[si] <= base.t1[qi] + later)
        return unique_pairs(qi[ok], si[ok], self.n_segments)

    def probe_later(self, probe: Segments, base: np.ndarray, near: tuple[np.ndarray, np.ndarray],
                    threshold: float | None = None) -> Pieces:
        """:meth:`probe` of segments ``probe``, each a delayed or stretched copy of the segment
        starting at row ``rows[base[i]]`` of a :meth:`near_later` query that returned ``near``
        (with ``later`` covering the delays): the same pieces, from its candidates only."""
        thr = self.threshold if threshold is None else float(threshold)
        bq, bs = near
        if len(probe) == 0 or bq.size == 0:
            return Pieces.empty(with_ids=True)
        order = np.argsort(bq, kind="stable")
        bq, bs = bq[order], bs[order]
        n_base = int(max(base.max(initial=-1), bq[-1])) + 1
        start = np.searchsorted(bq, np.arange(n_base))
        count = np.diff(np.r_[start, bq.shape[0]])[base]
        qi = np.repeat(np.arange(len(probe)), count)
        pos = np.repeat(start[base] - (np.cumsum(count) - count), count) + np.arange(qi.shape[0])
        return cpa_pieces(probe, qi, self.seg, bs[pos], thr, with_ids=True, orient_ids=False)

    # -- queries and updates ---------------------------------------------------------------

    def probe(self, probe: Segments, threshold: float | None = None) -> Pieces:
        """Pieces between hypothetical segments ``probe`` and the current segments of the other
        plans (``sa`` the probe index, ``sb`` the segment id; a/b oriented as usual); nothing
        changes. ``threshold`` (m) may be up to the monitor's ``reach``."""
        thr = self.threshold if threshold is None else float(threshold)
        if self.static is None or len(probe) == 0:
            return Pieces.empty(with_ids=True)
        if thr > self.reach:
            raise ValueError("probe threshold above the monitor's reach (its cells would be too small)")
        qi, si = self._candidates(probe)
        qi, si = unique_pairs(qi, si, self.n_segments)
        return cpa_pieces(probe, qi, self.seg, si, thr, with_ids=True, orient_ids=False)

    def segments_of_rows(self, rows: np.ndarray) -> np.ndarray:
        """Ids of the segments that start or end at the given waypoint rows (sorted, unique)."""
        rows = np.asarray(rows, dtype=np.int64)
        prev = rows - 1
        ok = (prev >= 0) & (self.owner[np.maximum(prev, 0)] == self.owner[rows])
        ids = np.concatenate([self.seg_of_row[rows], self.seg_of_row[prev[ok]]])
        return unique_sorted(ids[ids >= 0])

    def update(self, points: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Waypoint ``rows`` changed (position and/or time) in ``points``: re-detect around them.

        Returns the ids of the segments that changed.
        """
        ids = self.segments_of_rows(rows)
        if ids.size == 0:
            return ids
        self.stats["updates"] += 1
        self.stats["queried"] += int(ids.size)
        self.seg.put(ids, segments_at(points, self.owner, self.rows[ids]))
        if self.static is None:
            return ids
        mark = np.zeros(self.n_segments, dtype=bool)
        mark[ids] = True
        self.pieces = self.pieces.take(np.flatnonzero(~(mark[self.pieces.sa] | mark[self.pieces.sb])))
        self.dirty[ids] = True
        n_dirty = int(np.count_nonzero(self.dirty))
        if n_dirty > REBUILD_FRACTION * self.n_segments:
            # re-index everything as it is now, then look at the changed segments as usual
            changed_rows = self.rows[ids]
            self._index(np.asarray(points, dtype=np.float64), detect=False)
            ids = self.seg_of_row[changed_rows]
            mark = np.zeros(self.n_segments, dtype=bool)
            mark[ids] = True
        d = np.flatnonzero(self.dirty)
        dparent, dcols = bin_entries(self.seg.take(d), self.bins)
        grid = build_grid(dcols, self.bins.widths, binning=self.static.binning)
        self._dirty_grid, self._dirty_parent = grid, d[dparent][grid.order]
        probe = self.seg.take(ids)
        qi, si = self._candidates(probe)
        q = ids[qi]
        # a pair of two segments changed now is found from both sides: keep it once
        keep = ~mark[si] | (q < si)
        q, si = unique_pairs(q[keep], si[keep], self.n_segments)
        new = cpa_pieces(self.seg, q, self.seg, si, self.threshold, with_ids=True)
        self.pieces = Pieces.concat([self.pieces, new])
        return ids
