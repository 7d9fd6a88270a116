"""Departure and arrival sequencing at shared pads (issue 26): ground holds, not airborne delays.

At a depot every delivery climbs out of and lands back on one pad. No push separates two drones
in the pad's column (both ends are pinned there), and delaying them in the air only moves the
queue. What a vertiport does instead: each take-off and each landing books the pad for the time
the drone is in its column, and a departure that would find the pad busy waits *on the ground*
(its whole plan starts later, so its return is booked at the later time too).

A plan uses a pad when its first waypoint (a take-off) or its last (a landing) is within the
pad's ``radius``; it *occupies* the pad from take-off until it is ``clear`` m (the separation)
horizontally away from the pad's axis, and from when it comes within that distance until it lands.
A drone before its take-off or after its landing is on the ground, not in the air: it occupies
nothing. At most ``capacity`` occupations overlap. Plans are booked in order of priority (higher
first), then filed take-off time (first come, first served); plans that may not start later
(airborne, or frozen) are booked as they are. A plan is held by the smallest ground hold that finds
free slots for all its occupations, at most ``max_hold`` s; one that would wait longer is left as
filed and reported (:class:`PadReport`), with the spacing the pad needs.

Pads are declared (:class:`Pad`, with a capacity) or found: plan ends on the ground (take-offs
that climb, landings that descend) of two or more plans within one ``radius``.

Pure numpy, no I/O; deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_PAD_RADIUS = 10.0  # m: plan ends this close share a pad
DEFAULT_MAX_HOLD = 3600.0  # s: the longest ground hold the sequencer gives a departure
VERTICAL = 0.5  # a first/last segment is a take-off/landing when its climb rate >= this x its speed


@dataclass(frozen=True)
class Pad:
    """A shared take-off and landing point: centre (ENU m), ``radius`` m, ``capacity`` drones in
    its column at once."""

    name: str
    x: float
    y: float
    z: float = 0.0
    radius: float = DEFAULT_PAD_RADIUS
    capacity: int = 1

    def __post_init__(self) -> None:
        if not all(np.isfinite(v) for v in (self.x, self.y, self.z)):
            raise ValueError(f"pad {self.name}: x, y, z must be finite numbers of metres")
        if not (self.radius > 0 and np.isfinite(self.radius)):
            raise ValueError(f"pad {self.name}: radius must be a positive number of metres, got {self.radius!r}")
        if not (isinstance(self.capacity, (int, np.integer)) and self.capacity >= 1):
            raise ValueError(f"pad {self.name}: capacity must be a whole number >= 1, got {self.capacity!r}")


@dataclass(frozen=True)
class PadReport:
    """What the sequencer did at one pad: plans held (s on the ground each), plans it could not
    hold within ``max_hold`` (left as filed), and the spacing (s) its take-offs and landings need."""

    pad: str
    uses: int
    held: dict[str, float]
    not_held: dict[str, float]  # plan -> the hold it would have needed (s)
    takeoff_spacing: float
    landing_spacing: float
    filed_spacing: float  # median time between filed take-offs (s)

    def as_dict(self) -> dict:
        return {"pad": self.pad, "uses": self.uses, "held": len(self.held),
                "max_hold": max(self.held.values(), default=0.0), "not_held": sorted(self.not_held),
                "takeoff_spacing": self.takeoff_spacing, "landing_spacing": self.landing_spacing,
                "filed_spacing": self.filed_spacing}

    def reason(self) -> str:
        return (f"pad {self.pad}: take-offs filed {self.filed_spacing:.0f} s apart need "
                f"{self.takeoff_spacing:.0f} s spacing, landings {self.landing_spacing:.0f} s; "
                f"{len(self.not_held)} of {self.uses} departures would wait longer than the max hold")


def _vertical(points: np.ndarray, r0: np.ndarray, r1: np.ndarray) -> np.ndarray:
    """Per segment r0 -> r1 (rows, either order): is it a take-off or landing (mostly vertical)?"""
    d = points[r1, :3] - points[r0, :3]
    dz = np.abs(d[:, 2])
    return (dz >= VERTICAL * np.linalg.norm(d, axis=1)) & (dz > 1e-6)


def _ground_ends(points: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of take-offs (first waypoints climbing away) and of landings (last waypoints reached
    descending), vectorised over plans."""
    a, b = offsets[:-1], offsets[1:] - 1
    long = b > a
    a, b = a[long], b[long]
    up = _vertical(points, a, a + 1) & (points[a + 1, 2] > points[a, 2])
    down = _vertical(points, b - 1, b) & (points[b - 1, 2] > points[b, 2])
    return a[up], b[down]


def find_pads(points: np.ndarray, offsets: np.ndarray, radius: float = DEFAULT_PAD_RADIUS) -> list[Pad]:
    """Pads used by two or more plans: take-off and landing points clustered within ``radius``."""
    up, down = _ground_ends(points, offsets)
    rows = np.concatenate([up, down])
    if rows.size < 2:
        return []
    e = points[rows, :3]
    cell = np.floor(e[:, :2] / radius).astype(np.int64)
    _, label, count = np.unique(cell, axis=0, return_inverse=True, return_counts=True)
    label = label.ravel()
    pads = []
    for k in np.flatnonzero(count >= 2).tolist():
        c = e[label == k].mean(axis=0)
        pads.append(Pad(f"pad@{c[0]:.0f},{c[1]:.0f}", float(c[0]), float(c[1]), float(e[label == k, 2].min()), radius))
    return pads


def _leave_time(seg: np.ndarray, centre: np.ndarray, clear: float, forward: bool) -> float:
    """First time (forward) or last time (backward) the polyline ``seg`` (k, 4) is ``clear`` m
    horizontally from ``centre``; its end time if it never is."""
    pts = seg if forward else seg[::-1]
    h = np.hypot(pts[:, 0] - centre[0], pts[:, 1] - centre[1])
    out = np.flatnonzero(h >= clear)
    if out.size == 0:
        return float(pts[-1, 3])
    k = int(out[0])
    if k == 0:
        return float(pts[0, 3])
    f = (clear - h[k - 1]) / max(h[k] - h[k - 1], 1e-12)
    return float(pts[k - 1, 3] + f * (pts[k, 3] - pts[k - 1, 3]))


def _occupations(points: np.ndarray, offsets: np.ndarray, pads: list[Pad], clear: float):
    """Per plan: list of (pad index, start s, end s, kind 'takeoff'/'landing')."""
    centres = np.array([[p.x, p.y] for p in pads])
    radius = np.array([p.radius for p in pads])
    owner = np.repeat(np.arange(offsets.shape[0] - 1), np.diff(offsets))
    out: list[list[tuple[int, float, float, str]]] = [[] for _ in range(offsets.shape[0] - 1)]
    up, down = _ground_ends(points, offsets)
    for rows, kind in ((up, "takeoff"), (down, "landing")):
        if rows.size == 0:
            continue
        d = np.hypot(centres[None, :, 0] - points[rows, 0, None], centres[None, :, 1] - points[rows, 1, None])
        k = np.argmin(d, axis=1)
        at = d[np.arange(rows.shape[0]), k] <= radius[k]
        for row, kk in zip(rows[at].tolist(), k[at].tolist()):
            p = int(owner[row])
            a, b = int(offsets[p]), int(offsets[p + 1]) - 1
            if kind == "takeoff":
                out[p].append((kk, float(points[a, 3]), _leave_time(points[a:b + 1], centres[kk], clear, True), kind))
            else:
                out[p].append((kk, _leave_time(points[a:b + 1], centres[kk], clear, False), float(points[b, 3]), kind))
    for occ in out:
        occ.sort(key=lambda o: o[3] != "takeoff")
    return out


def _earliest_hold(occ: list[tuple[int, float, float, str]], booked: list[list[tuple[float, float]]],
                   capacity: list[int], max_hold: float) -> float | None:
    """Smallest hold h in [0, max_hold] at which every occupation (start + h, end + h) overlaps
    fewer than its pad's capacity booked intervals; None if there is none."""
    cands = [0.0]
    for k, s, _, _ in occ:
        if booked[k]:
            ends = np.array([e for _, e in booked[k]])
            cands.extend((ends - s + 1e-6).tolist())
    c = np.unique(np.asarray(cands))
    c = c[(c >= 0.0) & (c <= max_hold)]
    ok = np.ones(c.shape[0], dtype=bool)
    for k, s, e, _ in occ:
        if not booked[k]:
            continue
        b = np.asarray(booked[k])
        over = (b[None, :, 0] < (e + c)[:, None]) & (b[None, :, 1] > (s + c)[:, None])
        ok &= over.sum(axis=1) < capacity[k]
    good = np.flatnonzero(ok)
    return float(c[good[0]]) if good.size else None


def sequence_pads(
    points: np.ndarray, offsets: np.ndarray, ids: list[str], priority: np.ndarray, may_hold: np.ndarray,
    clear: float, pads: list[Pad] | None = None, max_hold: float = DEFAULT_MAX_HOLD,
) -> tuple[np.ndarray, list[PadReport]]:
    """Ground holds (P,) s that sequence every pad's take-offs and landings (see the module
    docstring); ``may_hold`` (P,) plans that may start later; ``clear`` (m) the separation.
    Returns the holds (not applied) and one report per pad used."""
    if not (max_hold >= 0 and np.isfinite(max_hold)):
        raise ValueError(f"max_hold must be a finite number of seconds >= 0, got {max_hold!r}")
    n = offsets.shape[0] - 1
    hold = np.zeros(n)
    pads = find_pads(points, offsets) if pads is None else list(pads)
    if not pads or n == 0:
        return hold, []
    occ = _occupations(points, offsets, pads, clear)
    booked: list[list[tuple[float, float]]] = [[] for _ in pads]
    capacity = [p.capacity for p in pads]
    users = [p for p in range(n) if occ[p]]
    start = points[offsets[:-1], 3]
    fixed = [p for p in users if not may_hold[p]]
    free = sorted((p for p in users if may_hold[p]), key=lambda p: (-int(priority[p]), float(start[p]), p))
    not_held: dict[int, float] = {}
    for p in fixed + free:
        h = 0.0
        if may_hold[p]:
            got = _earliest_hold(occ[p], booked, capacity, max_hold)
            if got is None:
                need = _earliest_hold(occ[p], booked, capacity, np.inf)
                not_held[p] = float("inf") if need is None else need
                continue  # left as filed, not booked: the pair stages and the report see it
            h = got
        hold[p] = h
        for k, s, e, _ in occ[p]:
            booked[k].append((s + h, e + h))
    reports = []
    for k, pad in enumerate(pads):
        mine = [p for p in users if any(o[0] == k for o in occ[p])]
        if not mine:
            continue
        spans = {kind: [e - s for kk, s, e, kd in (o for p in mine for o in occ[p]) if kk == k and kd == kind]
                 for kind in ("takeoff", "landing")}
        t_off = sorted(s for p in mine for kk, s, _, kd in occ[p] if kk == k and kd == "takeoff")
        reports.append(PadReport(
            pad=pad.name, uses=len(mine),
            held={ids[p]: float(hold[p]) for p in mine if hold[p] > 0},
            not_held={ids[p]: not_held[p] for p in mine if p in not_held},
            takeoff_spacing=float(np.median(spans["takeoff"])) if spans["takeoff"] else 0.0,
            landing_spacing=float(np.median(spans["landing"])) if spans["landing"] else 0.0,
            filed_spacing=float(np.median(np.diff(t_off))) if len(t_off) > 1 else 0.0,
        ))
    return hold, reports
