"""What the hub holds in memory: drones, their samples and revisions, conflict records (bounded).

Plain records; the :class:`~utm4d.hub.service.Hub` owns and changes them on the event loop.
"""

from __future__ import annotations

import collections
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from ..plans import Origin


@dataclass
class Sample:
    time: float  # hub s
    position: np.ndarray  # (3,) hub frame m
    velocity: np.ndarray  # (3,) m/s
    schedule_offset: float  # s
    revision: int
    in_air: bool = True  # False: on the ground (or not yet in the airspace)


@dataclass
class RevisionRecord:
    revision: int
    issued_at: float  # UNIX s
    acked_at: float | None = None
    accepted: bool | None = None
    reason: dict[str, Any] | None = None


@dataclass
class Drone:
    id: str
    priority: int  # the one the hub flies it at (the authority's, see hub.auth)
    max_speed: float  # m/s, idem
    origin: Origin | None
    epoch: float  # UNIX s of plan t = 0
    waypoints: np.ndarray  # (n, 4) plan frame, plan s: the latest plan (revision `revision`)
    revision: int  # latest revision issued or adopted
    registered_at: float  # UNIX s
    hub_waypoints: np.ndarray = field(default_factory=lambda: np.empty((0, 4)))  # hub frame, hub s
    replaced: np.ndarray | None = None  # hub frame, hub s: the plan the latest revision replaced
    sample: Sample | None = None
    conn: Any = None  # the link.Connection while connected
    history: list[RevisionRecord] = field(default_factory=list)
    reason: dict[str, Any] | None = None
    telemetry_count: int = 0
    flown: bool = False  # it has reported being in the air (a drone on the ground since landed is not waiting)
    lost: bool = False  # silent for more than lost_after, or link gone (set by the monitoring cycle)
    conforming: bool = True  # within conformance_distance / conformance_offset of its plan
    deviation: np.ndarray | None = None  # (3,) hub frame m: reported minus planned position (last check)
    restored: bool = False  # reloaded from the journal at start, not re-registered since
    registration: int = 0  # the hub's registration counter at this registration (the stale-revision guard)
    declared: dict[str, Any] = field(default_factory=dict)  # priority / max_speed the drone declared
    overridden: list[dict[str, Any]] = field(default_factory=list)  # what the authority changed
    left_at: float | None = None  # UNIX s its link closed (None while connected)
    px4_limits: dict[str, float] = field(default_factory=dict)  # the authority's PX4 limits for it (hub.auth)

    def plan_end(self) -> float:
        """UNIX s its plan ends, shifted by the last reported lateness."""
        late = max(self.sample.schedule_offset, 0.0) if self.sample is not None else 0.0
        return self.epoch + float(self.waypoints[-1, 3]) + late


@dataclass
class ConflictRecord:
    id: int
    a: str
    b: str
    detected: float  # UNIX s
    updated: float  # UNIX s
    time: float  # UNIX s of the predicted loss of separation
    distance: float  # m
    status: str = "open"  # open | resolved | unresolved | cleared
    revisions: list[dict[str, Any]] = field(default_factory=list)
    cycles: int = 1
    warned: bool = False  # "not resolved" logged once per record
    continuous: dict[str, float] | None = None  # closest approach below delta between waypoints

    @property
    def current(self) -> bool:
        return self.status in ("open", "unresolved")

    def to_dict(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "drones": [self.a, self.b],
            "detected": self.detected,
            "updated": self.updated,
            "time": self.time,
            "distance": self.distance,
            "status": self.status,
            "cycles": self.cycles,
            "resolution": {"revisions": self.revisions, "between_waypoints": self.continuous},
        }


class ConflictBook(Mapping):
    """Conflict records by id: every current one (open / unresolved, one per drone pair) and the
    last ``keep`` closed ones; older closed records leave memory (the journal keeps them all)."""

    def __init__(self, keep: int):
        self.keep = int(keep)
        self._records: dict[int, ConflictRecord] = {}
        self._open: dict[tuple[str, str], int] = {}
        self._closed: collections.deque[int] = collections.deque()
        self.next_id = 1
        self.forgotten = 0

    def __getitem__(self, cid: int) -> ConflictRecord:
        return self._records[cid]

    def __iter__(self) -> Iterator[int]:
        return iter(self._records)

    def __len__(self) -> int:
        return len(self._records)

    def of_pair(self, pair: tuple[str, str]) -> ConflictRecord | None:
        """The current record of a drone pair (sorted ids), if any."""
        cid = self._open.get(pair)
        return self._records[cid] if cid is not None else None

    def open_pairs(self) -> list[tuple[str, str]]:
        return list(self._open)

    def open(self, a: str, b: str, when: float, at: float, distance: float) -> ConflictRecord:
        rec = ConflictRecord(self.next_id, a, b, when, when, at, distance)
        self.next_id += 1
        self._records[rec.id] = rec
        self._open[(a, b)] = rec.id
        return rec

    def close(self, pair: tuple[str, str], when: float) -> ConflictRecord:
        """Close the pair's record: ``resolved`` if a revision was issued for it, else ``cleared``."""
        rec = self._records[self._open.pop(pair)]
        rec.status = "resolved" if rec.revisions else "cleared"
        rec.updated = when
        self._retire(rec.id)
        return rec

    def _retire(self, cid: int) -> None:
        self._closed.append(cid)
        while len(self._closed) > self.keep:
            old = self._closed.popleft()
            self._records.pop(old, None)
            self.forgotten += 1

    def restore(self, rec: ConflictRecord) -> None:
        """A record reloaded from the journal (oldest first)."""
        self._records[rec.id] = rec
        if rec.current:
            self._open[(rec.a, rec.b)] = rec.id
        else:
            self._retire(rec.id)
        self.next_id = max(self.next_id, rec.id + 1)

    def upsert(self, rec: ConflictRecord) -> None:
        """A record as another process holds it (a cluster's shared state): added or replaced."""
        old = self._records.get(rec.id)
        if old is not None and old.current and not rec.current and self._open.get((old.a, old.b)) == rec.id:
            del self._open[(old.a, old.b)]
        if old is None or old.current:
            if rec.current:
                self._records[rec.id] = rec
                self._open[(rec.a, rec.b)] = rec.id
            else:
                self._records[rec.id] = rec
                self._retire(rec.id)
        else:
            self._records[rec.id] = rec
        self.next_id = max(self.next_id, rec.id + 1)

    def page(self, limit: int, before: int | None = None) -> dict[str, Any]:
        """Newest first, ids below ``before``: at most ``limit`` current and ``limit`` closed records,
        the totals, and ``next_before`` (the cursor for the next page; None when this one is the last)."""
        ids = [cid for cid in reversed(self._records) if before is None or cid < before]
        current = [self._records[c] for c in ids if self._records[c].current]
        past = [self._records[c] for c in ids if not self._records[c].current]
        shown = current[:limit] + past[:limit]
        more = len(current) > limit or len(past) > limit
        return {
            "current": [r.to_dict() for r in current[:limit]],
            "past": [r.to_dict() for r in past[:limit]],
            "total_current": len(self._open),
            "total_past_in_memory": len(self._closed),
            "forgotten": self.forgotten,
            "next_before": min(r.id for r in shown) if more and shown else None,
        }


class Ring:
    """Fixed-size ring of timed floats (the last ``size`` (time, value) pairs); ``values(since)`` is a
    copy (read it off the event loop)."""

    def __init__(self, size: int):
        self._v = np.zeros(int(size))
        self._t = np.zeros(int(size))
        self._n = 0

    def append(self, x: float, when: float) -> None:
        k = self._n % self._v.shape[0]
        self._v[k] = x
        self._t[k] = when
        self._n += 1

    def values(self, since: float | None = None) -> np.ndarray:
        n = min(self._n, self._v.shape[0])
        v = self._v[:n].copy()
        return v if since is None else v[self._t[:n] >= since]

    def __len__(self) -> int:
        return min(self._n, self._v.shape[0])

    @property
    def total(self) -> int:
        return self._n


def percentiles(a: np.ndarray) -> dict[str, Any]:
    """n, p50, p99, max of the values (s); None when empty."""
    if a.size == 0:
        return {"n": 0, "p50": None, "p99": None, "max": None}
    p50, p99 = np.percentile(a, [50, 99])
    return {"n": int(a.size), "p50": float(p50), "p99": float(p99), "max": float(a.max())}
