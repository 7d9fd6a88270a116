"""Flown losses of separation from true simulated tracks (issue 27, item 4).

Tracks are sampled positions (ENU m) of every drone at a fixed period while it is in the air (a
drone holding its start, flying, not yet done, and not on the ground). Between samples a track is
the straight line joining them (at 2 Hz a 2 m/s^2 turn bends the true path 0.06 m off that
chord), and two drones' closest approach is exact on those lines: the same continuous detection as
the monitoring's (:func:`utm4d.monitoring.continuous.detect_continuous`), so anyone can recompute
it from the track file.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..monitoring.continuous import detect_continuous


@dataclass
class Tracks:
    """Sampled true tracks: ``t`` (K,) s on the plan clock, ``pos`` (K, n, 3) float32 ENU m,
    ``air`` (K, n) bool (in the air at that sample), ``ids`` (n,) drone ids."""

    t: np.ndarray
    pos: np.ndarray
    air: np.ndarray
    ids: list[str]

    def pieces(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every airborne stretch of every drone as a plan-like polyline: (points (N, 4) x, y, z, t,
        owner (N,) drone index, offsets (P + 1,), piece owner (P,))."""
        K, n = self.air.shape
        if K == 0:
            return np.empty((0, 4)), np.empty(0, np.int64), np.zeros(1, np.int64), np.empty(0, np.int64)
        air = self.air.T  # (n, K)
        edge = np.diff(np.concatenate([np.zeros((n, 1), bool), air, np.zeros((n, 1), bool)], axis=1).astype(np.int8), axis=1)
        d_on, k_on = np.nonzero(edge == 1)
        d_off, k_off = np.nonzero(edge == -1)  # same order: row-major, one off per on
        length = k_off - k_on
        keep = length >= 2  # a stretch of one sample has no segment
        d_on, k_on, length = d_on[keep], k_on[keep], length[keep]
        offsets = np.concatenate([[0], np.cumsum(length)])
        piece = np.repeat(np.arange(length.shape[0]), length)
        k = k_on[piece] + (np.arange(offsets[-1]) - offsets[piece])
        d = d_on[piece]
        pts = np.column_stack([self.pos[k, d].astype(float), self.t[k]])
        return pts, piece, offsets, d_on


@dataclass
class FlownLosses:
    """Losses of separation between flown tracks: one row per event (a contiguous interval with
    the two drones closer than ``safety_distance``)."""

    a: np.ndarray  # drone index, a < b
    b: np.ndarray
    t_start: np.ndarray  # s
    t_end: np.ndarray  # s
    distance: np.ndarray  # m, smallest in the event
    flight_hours: float
    safety_distance: float
    in_plan: np.ndarray | None = None  # (events,) bool: during both drones' plans (see :meth:`mark_in_plan`)

    def mark_in_plan(self, start: np.ndarray, end: np.ndarray) -> None:
        """Flag the events that overlap the time both drones fly their plans (``start``, ``end``
        (n,) s per drone): the others happen while one of them flies outside its plan (its
        hold and flying start before the plan's first waypoint, or its settling after the last),
        airspace the plans do not describe and a service cannot see in them."""
        lo = np.maximum(start[self.a], start[self.b])
        hi = np.minimum(end[self.a], end[self.b])
        self.in_plan = (self.t_end > lo) & (self.t_start < hi)

    @property
    def pairs(self) -> int:
        return int(np.unique(np.stack([self.a, self.b], axis=1), axis=0).shape[0]) if self.a.size else 0

    def summary(self) -> dict:
        events = int(self.a.shape[0])
        dur = self.t_end - self.t_start
        q = (lambda p: float(np.percentile(self.distance, p))) if events else (lambda p: None)
        return {
            "pairs": self.pairs, "events": events,
            "per_flight_hour": events / self.flight_hours if self.flight_hours > 0 else None,
            "flight_hours": self.flight_hours,
            "time_in_loss_s": float(dur.sum()),
            "min_distance_m": float(self.distance.min()) if events else None,
            "distance_quantiles_m": {"p5": q(5), "p50": q(50), "p95": q(95)},
            "severity": {  # events by how deep inside the safety distance they came
                f"below_{f:g}_delta": int((self.distance < f * self.safety_distance).sum()) for f in (0.25, 0.5, 0.75, 1.0)},
            **({} if self.in_plan is None else {"in_plan": self._part(self.in_plan), "outside_plans": self._part(~self.in_plan)}),
        }

    def _part(self, sel: np.ndarray) -> dict:
        """Pairs, events, per flight hour and the closest of a subset of the events."""
        pairs = int(np.unique(np.stack([self.a[sel], self.b[sel]], axis=1), axis=0).shape[0]) if sel.any() else 0
        n = int(sel.sum())
        return {"pairs": pairs, "events": n, "per_flight_hour": n / self.flight_hours if self.flight_hours > 0 else None,
                "min_distance_m": float(self.distance[sel].min()) if n else None}


def flown_losses(tracks: Tracks, safety_distance: float) -> FlownLosses:
    """Every loss of separation between the tracks' airborne stretches (two stretches of one drone
    are one drone: never a pair)."""
    pts, owner, offsets, piece_drone = tracks.pieces()
    dt = float(np.median(np.diff(tracks.t))) if tracks.t.shape[0] > 1 else 0.0
    hours = float(tracks.air.sum()) * dt / 3600.0
    empty = FlownLosses(*(np.empty(0, np.int64),) * 2, *(np.empty(0),) * 3, hours, safety_distance)
    if offsets.shape[0] < 3:
        return empty
    c = detect_continuous(pts, owner, offsets, safety_distance)
    a, b = piece_drone[c.a], piece_drone[c.b]
    other = a != b
    lo, hi = np.minimum(a, b)[other], np.maximum(a, b)[other]
    return FlownLosses(lo, hi, c.t_start[other], c.t_end[other], c.distance[other], hours, safety_distance)
