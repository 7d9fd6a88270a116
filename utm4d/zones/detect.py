"""Exact segment-vs-zone detection: when does each linearly interpolated plan segment fly inside a
zone's prism while the zone applies?

Pure numeric core (numpy + shapely's vectorised functions, no Python loop over segments):

1. candidates: runs of up to :data:`CHUNK` consecutive segments of a plan are boxed and queried in
   the zones' STRtree; each candidate segment is then kept if its own box overlaps the volume's
   (x, y, z) and its absolute times overlap the zone's active windows;
2. horizontal entry/exit: a circle by the quadratic |p0 + f d - c|^2 = r^2; a polygon by shapely's
   exact intersection of the segment with it (several intervals for a concave polygon);
3. vertical: the fraction of the segment between the floor and the ceiling (z is linear in t);
4. time: those fractions as plan times, intersected with the zone's active windows (UTC epoch
   windows shifted by the plan's start; a plan without start is checked against the zones that
   always apply only).

An interval of zero length (a segment touching the outline) is no infringement.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import shapely

from ..monitoring.continuous import segment_rows
from .index import NOTICES, PROHIBITED, ZoneIndex

CHUNK = 32  # consecutive segments of one plan per STRtree query box
MIN_INSIDE = 1e-6  # s: intervals inside a zone shorter than this are a touch, not an entry


@dataclass
class ZonePieces:
    """Intervals (``t_enter``, ``t_exit``) (plan time, s) in which segment ``row`` (the global row of
    its first waypoint) of plan ``plan`` is inside volume ``volume`` of zone ``zone`` while it applies."""

    plan: np.ndarray
    zone: np.ndarray
    volume: np.ndarray
    row: np.ndarray
    t_enter: np.ndarray
    t_exit: np.ndarray

    def __len__(self) -> int:
        return int(self.plan.shape[0])

    @classmethod
    def empty(cls) -> "ZonePieces":
        i, f = np.empty(0, dtype=np.int64), np.empty(0)
        return cls(i, i, i, i, f, f)

    def take(self, idx: np.ndarray) -> "ZonePieces":
        return ZonePieces(*(getattr(self, f.name)[idx] for f in fields(self)))

    @classmethod
    def concat(cls, parts: list["ZonePieces"]) -> "ZonePieces":
        if not parts:
            return cls.empty()
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)))


def plan_segment_rows(owner: np.ndarray, offsets: np.ndarray, plans: np.ndarray | None) -> np.ndarray:
    """Global rows starting a segment, of every plan or of ``plans`` (sorted plan indices)."""
    if plans is None:
        return segment_rows(owner, offsets)
    starts, ends = offsets[plans], offsets[plans + 1] - 1  # a segment starts at every row but the last
    counts = np.maximum(ends - starts, 0)
    first = np.cumsum(counts) - counts
    return np.repeat(starts - first, counts) + np.arange(int(counts.sum()))


def _candidates(points: np.ndarray, owner: np.ndarray, offsets: np.ndarray, rows: np.ndarray,
                index: ZoneIndex) -> tuple[np.ndarray, np.ndarray]:
    """(segment position in ``rows``, volume) pairs whose 2D boxes overlap, via the STRtree."""
    x0, x1 = points[rows, 0], points[rows + 1, 0]
    y0, y1 = points[rows, 1], points[rows + 1, 1]
    xlo, xhi = np.minimum(x0, x1), np.maximum(x0, x1)
    ylo, yhi = np.minimum(y0, y1), np.maximum(y0, y1)
    own = owner[rows]
    local = rows - offsets[own]
    key = own * (int(local.max(initial=0)) // CHUNK + 1) + local // CHUNK
    cs = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    ce = np.r_[cs[1:], rows.shape[0]]
    boxes = shapely.box(np.minimum.reduceat(xlo, cs), np.minimum.reduceat(ylo, cs),
                        np.maximum.reduceat(xhi, cs), np.maximum.reduceat(yhi, cs))
    ci, vi = index.tree.query(boxes)
    n = ce[ci] - cs[ci]
    seg = np.repeat(cs[ci] - (np.cumsum(n) - n), n) + np.arange(int(n.sum()))
    vol = np.repeat(vi, n)
    bb = index.bounds[vol]
    keep = (xlo[seg] <= bb[:, 2]) & (xhi[seg] >= bb[:, 0]) & (ylo[seg] <= bb[:, 3]) & (yhi[seg] >= bb[:, 1])
    return seg[keep], vol[keep]


def horizontal_intervals(p0: np.ndarray, p1: np.ndarray, vol: np.ndarray, index: ZoneIndex
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fractions [f0, f1] of segments p0 -> p1 ((K, 2) m) inside the horizontal shape of volumes
    ``vol``: (candidate index, f0, f1), several per candidate for a concave polygon."""
    d = p1 - p0
    circ = index.circle[vol]
    out_i, out_a, out_b = [], [], []
    # circles: |a + f d|^2 <= r^2
    k = np.flatnonzero(circ)
    if k.size:
        a = p0[k] - index.center[vol[k]]
        dd = d[k]
        A = np.einsum("ij,ij->i", dd, dd)
        B = 2.0 * np.einsum("ij,ij->i", a, dd)
        C = np.einsum("ij,ij->i", a, a) - index.radius[vol[k]] ** 2
        still = A <= 1e-18
        disc = B * B - 4.0 * A * C
        move = ~still & (disc > 0)
        sq = np.sqrt(np.where(move, disc, 0.0))
        den = np.where(move, 2.0 * A, 1.0)
        f0 = np.where(move, (-B - sq) / den, np.where(C <= 0, 0.0, 1.0))
        f1 = np.where(move, (-B + sq) / den, np.where(C <= 0, 1.0, 0.0))
        f0, f1 = np.clip(f0, 0.0, 1.0), np.clip(f1, 0.0, 1.0)
        ok = f1 > f0
        out_i.append(k[ok]), out_a.append(f0[ok]), out_b.append(f1[ok])
    # polygons: shapely's exact segment / polygon intersection
    k = np.flatnonzero(~circ)
    if k.size:
        polys = index.polys[vol[k]]
        length2 = np.einsum("ij,ij->i", d[k], d[k])
        still = length2 <= 1e-18
        if still.any():  # a hover or a vertical segment: inside or not
            s = k[still]
            inside = shapely.intersects_xy(polys[still], p0[s, 0], p0[s, 1])
            out_i.append(s[inside]), out_a.append(np.zeros(int(inside.sum()))), out_b.append(np.ones(int(inside.sum())))
        m = ~still
        if m.any():
            km, pm = k[m], polys[m]
            lines = shapely.linestrings(np.stack([p0[km], p1[km]], axis=1))
            if True:
                parts, owner = shapely.get_parts(shapely.intersection(lines, pm), return_index=True)
                # non-empty LineString parts (points are touches; no intersection gives an empty line)
                line = (shapely.get_type_id(parts) == 1) & ~shapely.is_empty(parts)
                parts, owner = parts[line], owner[line]
                if parts.size:
                    xy, pi = shapely.get_coordinates(parts, return_index=True)
                    c = km[owner[pi]]
                    f = np.einsum("ij,ij->i", xy - p0[c], d[c]) / length2[m][owner[pi]]
                    starts = np.flatnonzero(np.r_[True, pi[1:] != pi[:-1]])
                    fa = np.clip(np.minimum.reduceat(f, starts), 0.0, 1.0)
                    fb = np.clip(np.maximum.reduceat(f, starts), 0.0, 1.0)
                    ok = fb > fa
                    out_i.append(km[owner][ok]), out_a.append(fa[ok]), out_b.append(fb[ok])
    if not out_i:
        e = np.empty(0)
        return np.empty(0, dtype=np.int64), e, e
    return np.concatenate(out_i), np.concatenate(out_a), np.concatenate(out_b)


def zone_pieces(points: np.ndarray, owner: np.ndarray, offsets: np.ndarray, starts: np.ndarray,
                index: ZoneIndex, plans: np.ndarray | None = None, zones: np.ndarray | None = None,
                stats: dict[str, Any] | None = None) -> ZonePieces:
    """Every interval in which a segment of the plans (of ``plans`` only, when given) is inside a
    volume of ``index`` while its zone applies (only zones where ``zones`` (Z,) bool, when given).

    ``points`` (N, 4) ENU m / plan time s, ``owner``/``offsets`` as in :class:`~utm4d.plans.Traffic`,
    ``starts`` (P,) UTC epoch s of each plan's t = 0 (NaN: unknown, only always-active zones count).
    """
    rows = plan_segment_rows(owner, offsets, plans)
    if rows.size == 0 or index.n_volumes == 0:
        return ZonePieces.empty()
    seg, vol = _candidates(points, owner, offsets, rows, index)
    zone = index.vol_zone[vol]
    a, b = points[rows[seg]], points[rows[seg] + 1]
    keep = (np.minimum(a[:, 2], b[:, 2]) <= index.z_hi[vol]) & (np.maximum(a[:, 2], b[:, 2]) >= index.z_lo[vol])
    if zones is not None:
        keep &= np.asarray(zones, dtype=bool)[zone]
    start = np.asarray(starts, dtype=float)[owner[rows[seg]]]
    timed = ~index.always[zone]
    keep &= ~timed | np.isfinite(start)
    offs = w = None
    if (keep & timed).any():
        sel = keep & timed
        t_lo = float(np.min(a[sel, 3] + start[sel]))
        t_hi = float(np.max(b[sel, 3] + start[sel]))
        offs, w = index.windows(t_lo, t_hi)
        n_w = offs[zone + 1] - offs[zone]
        first = np.where(n_w > 0, w[np.minimum(offs[zone], w.shape[0] - 1), 0], np.inf) if w.size else np.full(zone.shape, np.inf)
        last = np.where(n_w > 0, w[np.maximum(offs[zone + 1] - 1, 0), 1], -np.inf) if w.size else np.full(zone.shape, -np.inf)
        keep &= ~timed | ((a[:, 3] + start < last) & (b[:, 3] + start > first))
    if stats is not None:
        stats["n_candidates"] = stats.get("n_candidates", 0) + int(keep.sum())
    k = np.flatnonzero(keep)
    seg, vol, zone, a, b, start = seg[k], vol[k], zone[k], a[k], b[k], start[k]
    ci, f0, f1 = horizontal_intervals(a[:, :2], b[:, :2], vol, index)
    # vertical: z0 + f dz within [z_lo, z_hi]
    z0, dz = a[ci, 2], b[ci, 2] - a[ci, 2]
    flat = np.abs(dz) <= 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        g0 = (index.z_lo[vol[ci]] - z0) / np.where(flat, 1.0, dz)
        g1 = (index.z_hi[vol[ci]] - z0) / np.where(flat, 1.0, dz)
    g0, g1 = np.where(flat, -np.inf, np.minimum(g0, g1)), np.where(flat, np.inf, np.maximum(g0, g1))
    f0, f1 = np.maximum(f0, g0), np.minimum(f1, g1)
    ok = f1 > f0
    ci, f0, f1 = ci[ok], f0[ok], f1[ok]
    t0, t1 = a[ci, 3], b[ci, 3]
    te, tx = t0 + f0 * (t1 - t0), t0 + f1 * (t1 - t0)
    cz = zone[ci]
    timed = ~index.always[cz]
    if timed.any() and offs is not None:
        # windows, in plan time
        tk = np.flatnonzero(timed)
        n_w = offs[cz[tk] + 1] - offs[cz[tk]]
        rep = np.repeat(tk, n_w)
        wi = np.repeat(offs[cz[tk]] - (np.cumsum(n_w) - n_w), n_w) + np.arange(int(n_w.sum()))
        s = start[ci[rep]]
        lo_t = np.maximum(te[rep], w[wi, 0] - s)
        hi_t = np.minimum(tx[rep], w[wi, 1] - s)
        good = hi_t > lo_t
        always = np.flatnonzero(~timed)
        sel = np.concatenate([always, rep[good]])
        te = np.concatenate([te[always], lo_t[good]])
        tx = np.concatenate([tx[always], hi_t[good]])
        ci = ci[sel]
    long_ = tx - te > MIN_INSIDE
    ci, te, tx = ci[long_], te[long_], tx[long_]
    r = rows[seg[ci]]
    out = ZonePieces(owner[r], zone[ci], vol[ci], r, te, tx)
    order = np.lexsort((out.t_enter, out.zone, out.plan))
    return out.take(order)


def merge_events(pc: ZonePieces, tol: float = 1e-6) -> ZonePieces:
    """Pieces of the same plan and zone that overlap or touch (within ``tol`` s) joined into one
    event (``row``, ``volume``: those of its first piece)."""
    if len(pc) == 0:
        return pc
    o = np.lexsort((pc.t_enter, pc.zone, pc.plan))
    pc = pc.take(o)
    group = np.r_[True, (pc.plan[1:] != pc.plan[:-1]) | (pc.zone[1:] != pc.zone[:-1])]
    gid = np.cumsum(group) - 1
    span = float(pc.t_exit.max() - pc.t_enter.min()) + 2 * tol + 1.0
    base = float(pc.t_enter.min())
    reach = np.maximum.accumulate(gid * span + (pc.t_exit - base))  # running max within each group
    new = group.copy()
    new[1:] |= (gid[1:] * span + (pc.t_enter[1:] - base)) > reach[:-1] + tol
    first = np.flatnonzero(new)
    last = np.r_[first[1:], len(pc)] - 1
    out = pc.take(first)
    out.t_exit = reach[last] - gid[last] * span + base
    return out


@dataclass
class ZoneDetection:
    """Result of :func:`detect_zones`: merged events in prohibited zones (``infringements``) and in
    zones needing an authorisation or under conditions (``notices``); plans without a start time,
    checked against the always-active zones only (``unchecked``: plan indices)."""

    infringements: ZonePieces
    notices: ZonePieces
    unchecked: np.ndarray
    stats: dict[str, Any]
    index: ZoneIndex

    def records(self, traffic: Any) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        """(infringements, notices) as JSON-ready dicts ``{"plan", "zone", "t_enter", "t_exit"}``
        (notices add ``"restriction"``); times in plan time, s."""
        ids, zones = traffic.ids, self.index.zones

        def rec(pc: ZonePieces, with_restriction: bool) -> list[dict[str, Any]]:
            return [{"plan": ids[p], "zone": zones[z].id, "t_enter": a, "t_exit": b}
                    | ({"restriction": zones[z].restriction} if with_restriction else {})
                    for p, z, a, b in zip(pc.plan.tolist(), pc.zone.tolist(), pc.t_enter.tolist(), pc.t_exit.tolist())]

        return rec(self.infringements, False), rec(self.notices, True)


def detect_zones(points: np.ndarray, owner: np.ndarray, offsets: np.ndarray, starts: np.ndarray,
                 index: ZoneIndex) -> ZoneDetection:
    """Infringements of active prohibited zones and notices (REQ_AUTHORISATION, CONDITIONAL) of
    every plan; NO_RESTRICTION zones are not reported."""
    t0 = time.perf_counter()
    stats: dict[str, Any] = {"n_zones": index.n_zones, "n_volumes": index.n_volumes}
    wanted = (index.restriction == PROHIBITED) | np.isin(index.restriction, NOTICES)
    pc = merge_events(zone_pieces(points, owner, offsets, starts, index, zones=wanted, stats=stats))
    prohibited = index.restriction[pc.zone] == PROHIBITED
    timed_zone = wanted & ~index.always
    n_plans = offsets.shape[0] - 1
    unchecked = np.flatnonzero(~np.isfinite(np.asarray(starts, dtype=float))) if timed_zone.any() else np.empty(0, dtype=np.int64)
    stats["seconds"] = time.perf_counter() - t0
    stats["n_plans"] = int(n_plans)
    return ZoneDetection(pc.take(np.flatnonzero(prohibited)), pc.take(np.flatnonzero(~prohibited)), unchecked, stats, index)
