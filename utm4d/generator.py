"""Generator (paper section 3.2): a plan's waypoints -> a dense reference curve with a time at every point.

Pure numeric core. The curve is a polyline of dense points (ENU m) with cumulative arc length ``s``
(m) and scheduled time (s). Inside each original segment the scheduled time is linear in ``s`` (the
scheduled speed is constant per segment), and the curve passes through every waypoint; the last
dense point is exactly the final waypoint (a known pitfall of the authors' follower).

:class:`CurveTracker` is the windowed, monotone closest-point search shared by the followers and by
the offline metrics: it projects onto the polyline's pieces (not only onto the dense points, whose
0.1 m spacing would otherwise show up as up to 5 cm of fake space error).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_SPACING = 0.1  # m, dense point spacing
_SMOOTH_OVERSAMPLE = 8  # spline parameter samples per output point when measuring arc length


@dataclass(frozen=True)
class ReferenceCurve:
    """Dense reference: ``points`` (M, 3) ENU m, ``time`` (M,) s, ``s`` (M,) cumulative arc length m,
    ``segment`` (M,) index of the original segment each point starts (last point: n - 2),
    ``waypoint_index`` (n,) dense index of every original waypoint, ``waypoints`` (n, 4) the input."""

    points: np.ndarray
    time: np.ndarray
    s: np.ndarray
    segment: np.ndarray
    waypoint_index: np.ndarray
    waypoints: np.ndarray

    @property
    def length(self) -> float:
        """Total arc length, m."""
        return float(self.s[-1])

    @property
    def t0(self) -> float:
        return float(self.time[0])

    @property
    def t_end(self) -> float:
        return float(self.time[-1])

    @property
    def waypoint_s(self) -> np.ndarray:
        """Arc length (m) of every original waypoint."""
        return self.s[self.waypoint_index]

    def position_at_s(self, s: np.ndarray | float) -> np.ndarray:
        """Point of the curve at arc length ``s`` (m, clamped), ENU m; shape (..., 3)."""
        s = np.asarray(s, dtype=float)
        return np.stack([np.interp(s, self.s, self.points[:, k]) for k in range(3)], axis=-1)

    def time_at_s(self, s: np.ndarray | float) -> np.ndarray:
        """Scheduled time (s) at arc length ``s`` (m, clamped)."""
        return np.interp(s, self.s, self.time)

    def scheduled_time(self, s: float, now: float) -> float:
        """Scheduled time (s) of the curve point at arc length ``s``; on a hover point (one place,
        a span of times) the time is ``now`` clipped to that span."""
        lo = float(np.interp(s, self.s, self.time, left=self.time[0]))
        i0 = int(np.searchsorted(self.s, s - 1e-9, side="left"))
        i1 = int(np.searchsorted(self.s, s + 1e-9, side="right")) - 1
        if i1 > i0:
            return float(min(max(now, self.time[i0]), self.time[i1]))
        return lo

    def s_at_time(self, t: np.ndarray | float) -> np.ndarray:
        """Scheduled arc length (m) at time ``t`` (s, clamped to the plan). Hover segments (no
        length, time passing) keep ``s`` constant."""
        return np.interp(t, self.time, self.s)

    def position_at_time(self, t: np.ndarray | float) -> np.ndarray:
        """Scheduled position (ENU m) at time ``t`` (s, clamped to the plan)."""
        t = np.asarray(t, dtype=float)
        return np.stack([np.interp(t, self.time, self.points[:, k]) for k in range(3)], axis=-1)

    def speed_at_s(self, s: float) -> float:
        """Scheduled speed (m/s) of the piece of curve at arc length ``s`` (0 after the end)."""
        i = self.piece_at_s(s)
        ds = self.s[i + 1] - self.s[i]
        dt = self.time[i + 1] - self.time[i]
        return float(ds / dt) if dt > 0 else 0.0

    def tangent_at_s(self, s: float) -> np.ndarray:
        """Unit tangent (ENU) of the piece at arc length ``s`` (zero on a hover piece)."""
        i = self.piece_at_s(s)
        d = self.points[i + 1] - self.points[i]
        n = float(np.linalg.norm(d))
        return d / n if n > 0 else np.zeros(3)

    def piece_at_s(self, s: float) -> int:
        """Index i of the polyline piece [i, i + 1] containing arc length ``s``."""
        i = int(np.searchsorted(self.s, s, side="right")) - 1
        return min(max(i, 0), self.s.shape[0] - 2)


def _hermite_segment(p0, p1, m0, m1, u: np.ndarray) -> np.ndarray:
    """Cubic Hermite between p0 and p1 with tangents m0, m1 (per unit parameter), u in [0, 1]."""
    u = u[:, None]
    u2, u3 = u * u, u * u * u
    return ((2 * u3 - 3 * u2 + 1) * p0 + (u3 - 2 * u2 + u) * m0
            + (-2 * u3 + 3 * u2) * p1 + (u3 - u2) * m1)


def _tangents(pos: np.ndarray) -> np.ndarray:
    """Catmull-Rom-like tangents for a chord-length parametrisation (one unit of parameter per
    segment): finite differences scaled so that no segment overshoots grossly; zero at the ends and
    at waypoints next to a zero-length (hover) segment."""
    n = pos.shape[0]
    chord = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    m = np.zeros((n, 3, 2))  # tangent leaving into the previous [.., 0] and next [.., 1] segment
    for i in range(1, n - 1):
        a, b = chord[i - 1], chord[i]
        if a <= 0 or b <= 0:
            continue
        # direction: central difference of unit chords; magnitude per side = that side's chord
        d = (pos[i] - pos[i - 1]) / a + (pos[i + 1] - pos[i]) / b
        nd = np.linalg.norm(d)
        if nd <= 1e-12:
            continue
        d = d / nd
        m[i, :, 0] = d * a
        m[i, :, 1] = d * b
    return m


def densify(waypoints: np.ndarray, spacing: float = DEFAULT_SPACING, smooth: bool = False) -> ReferenceCurve:
    """Dense reference curve through ``waypoints`` (n, 4) x, y, z ENU m, t s.

    Every original segment is cut into ``ceil(length / spacing)`` equal pieces of arc length (so
    non-integer lengths end exactly on the next waypoint). ``smooth``: a C1 cubic Hermite
    (Catmull-Rom-like) spline through the waypoints instead of straight segments, resampled to equal
    arc length per segment. A zero-length segment (a hover: same place, later time) contributes one
    extra point at the same place with the later time. Times are linear in ``s`` per segment.
    """
    wp = np.asarray(waypoints, dtype=float)
    if wp.ndim != 2 or wp.shape[1] != 4 or wp.shape[0] < 2:
        raise ValueError("waypoints must be (n >= 2, 4)")
    if spacing <= 0:
        raise ValueError("spacing must be positive")
    pos, t = wp[:, :3], wp[:, 3]
    n = wp.shape[0]
    tang = _tangents(pos) if smooth else None
    pts_list, s_list, t_list, seg_list = [], [], [], []
    wp_index = np.empty(n, dtype=np.int64)
    s0 = 0.0
    count = 0
    for k in range(n - 1):
        p0, p1 = pos[k], pos[k + 1]
        chord = float(np.linalg.norm(p1 - p0))
        wp_index[k] = count
        if chord <= 0.0:  # hover: the waypoint itself, time t_k
            pts_list.append(p0[None, :])
            s_list.append(np.array([s0]))
            t_list.append(np.array([t[k]]))
            seg_list.append(np.array([k]))
            count += 1
            continue
        if smooth:
            m_out, m_in = tang[k, :, 1], tang[k + 1, :, 0]
            if not m_out.any() and not m_in.any():
                m_out = m_in = p1 - p0
            elif not m_out.any():
                m_out = 2 * (p1 - p0) - m_in  # natural end: quadratic-like
                m_out = (p1 - p0) if np.dot(m_out, p1 - p0) <= 0 else m_out
            elif not m_in.any():
                m_in = 2 * (p1 - p0) - m_out
                m_in = (p1 - p0) if np.dot(m_in, p1 - p0) <= 0 else m_in
            nu = max(2, int(np.ceil(chord / spacing)) * _SMOOTH_OVERSAMPLE + 1)
            u = np.linspace(0.0, 1.0, nu)
            fine = _hermite_segment(p0, p1, m_out, m_in, u)
            fine[0], fine[-1] = p0, p1
            sl = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(fine, axis=0), axis=1))])
            length = float(sl[-1])
            m = max(1, int(np.ceil(length / spacing - 1e-9)))
            target = np.linspace(0.0, length, m + 1)[:-1]
            uu = np.interp(target, sl, u)
            seg_pts = _hermite_segment(p0, p1, m_out, m_in, uu)
            seg_pts[0] = p0
        else:
            length = chord
            m = max(1, int(np.ceil(length / spacing - 1e-9)))
            frac = np.arange(m) / m
            seg_pts = p0 + frac[:, None] * (p1 - p0)
        # arc length of the resampled polyline itself (consistent with the projection)
        ends = np.vstack([seg_pts, p1[None, :]])
        ds = np.linalg.norm(np.diff(ends, axis=0), axis=1)
        s_local = np.concatenate([[0.0], np.cumsum(ds)])
        seg_len = float(s_local[-1])
        pts_list.append(seg_pts)
        s_list.append(s0 + s_local[:-1])
        t_list.append(t[k] + (t[k + 1] - t[k]) * s_local[:-1] / seg_len)
        seg_list.append(np.full(seg_pts.shape[0], k))
        s0 += seg_len
        count += seg_pts.shape[0]
    wp_index[n - 1] = count
    pts_list.append(pos[-1][None, :])
    s_list.append(np.array([s0]))
    t_list.append(np.array([t[-1]]))
    seg_list.append(np.array([n - 2]))
    points = np.vstack(pts_list)
    s = np.concatenate(s_list)
    tt = np.concatenate(t_list)
    return ReferenceCurve(points, tt, s, np.concatenate(seg_list).astype(np.int64), wp_index, wp.copy())


def project_pieces(curve: ReferenceCurve, lo: int, hi: int, p: np.ndarray) -> tuple[float, float, int]:
    """Closest point of polyline pieces [lo, hi) to ``p``: (arc length m, distance m, piece index).
    Ties go to the later piece, so a drone resting on a hover point moves on with the schedule."""
    a = curve.points[lo:hi]
    b = curve.points[lo + 1 : hi + 1]
    d = b - a
    dd = np.einsum("ij,ij->i", d, d)
    u = np.einsum("ij,ij->i", p - a, d) / np.where(dd > 0, dd, 1.0)
    u = np.clip(np.where(dd > 0, u, 0.0), 0.0, 1.0)
    q = a + u[:, None] * d
    dist2 = np.einsum("ij,ij->i", p - q, p - q)
    near = np.flatnonzero(dist2 <= dist2.min() + 1e-9)
    j = int(near[-1]) if near[-1] - near[0] == near.size - 1 else int(near[0])  # contiguous tie -> later
    i = lo + j
    s = float(curve.s[i] + u[j] * (curve.s[i + 1] - curve.s[i]))
    return s, float(np.sqrt(dist2[j])), i


class CurveTracker:
    """Windowed monotone closest-point search on a :class:`ReferenceCurve`.

    Every query looks only at arc lengths in [s_last - back, s_last + ahead] (default 0.75 L back and
    1.5 L ahead of the last match, L the look-ahead), so a path that crosses or comes back near
    itself never makes the match jump; if the best match is at the front edge of the window the
    window slides on (a few times at most), so a fast drone is never left behind. O(1) amortised.
    """

    MAX_SLIDES = 8

    def __init__(self, curve: ReferenceCurve, window: float = 1.5, s_start: float = 0.0):
        self.curve = curve
        self.ahead = 1.5 * float(window)
        self.back = 0.75 * float(window)
        self.s = float(s_start)
        self.piece = curve.piece_at_s(self.s)
        self.distance = float("nan")

    def anchor(self, p: np.ndarray, s_min: float = 0.0, s_max: float | None = None) -> float:
        """Global search (used once: at a plan swap or the first fix) over [s_min, s_max] m."""
        c = self.curve
        lo = c.piece_at_s(s_min)
        hi = c.piece_at_s(c.length if s_max is None else s_max) + 1
        self.s, self.distance, self.piece = project_pieces(c, lo, hi, np.asarray(p, float))
        return self.s

    def update(self, p: np.ndarray) -> float:
        """Arc length (m) of the closest curve point to ``p`` near the last match."""
        c = self.curve
        p = np.asarray(p, dtype=float)
        centre = self.s
        for _ in range(self.MAX_SLIDES):
            last = c.s.shape[0] - 1  # number of pieces
            lo = min(max(0, int(np.searchsorted(c.s, centre - self.back, side="right")) - 1), last - 1)
            hi = min(last, int(np.searchsorted(c.s, centre + self.ahead, side="left")) + 1)
            hi = max(hi, lo + 1)
            s, dist, piece = project_pieces(c, lo, hi, p)
            at_front = piece == hi - 1 and hi < c.s.shape[0] - 1 and s >= c.s[hi] - 1e-9
            self.s, self.distance, self.piece = s, dist, piece
            if not at_front:
                break
            centre = s + self.back  # slide on: next window starts where this one ended
        return self.s
