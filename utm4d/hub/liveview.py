"""Live traffic view (issue 7): the hub's event stream for people, the page's routes, and replay.

The hub owns a :class:`LiveView` (``Hub.live``) whose task looks at the hub's state every
``period`` s (default 0.25 s, 4 Hz), turns changes into events (conflict found / resolved, revision
sent / acked, drone registered / flying / lost / recovered / non-conforming / finished, flown
separation lost / restored) and publishes them, plan revisions and a traffic snapshot on
``Hub.view_bus`` (:class:`EventBus`: a bounded broadcast; a subscriber too slow to keep up is dropped,
the hub never waits for one). The page (``utm4d/web/``, served at ``GET /``) subscribes on the
WebSocket ``/ws/view``; ``GET /replay`` and ``GET /replay/{set}`` serve a finished run from the journal.

Frames are JSON objects with ``"v": 1`` and a ``type`` (models below): ``hello``, ``plan``,
``event``, ``snapshot``. Positions are ENU metres in the hub frame, times UNIX seconds.
State diffing and geometry (:func:`revision_change`, :func:`pair_distances`, :func:`flight_sets`)
are pure functions; the task and the routes are the thin async layer.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from fastapi import FastAPI, HTTPException, Request, WebSocket
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field

from ..monitoring import detect_grid
from ..plans import Origin, position_at
from .auth import read_allowed
from .frames import enu_to_frame

log = logging.getLogger("utm4d.liveview")

VIEW_VERSION = 1
WEB_DIR = Path(__file__).resolve().parent.parent / "web"  # index.html, app.js, style.css (package data)
VIEW_PERIOD = 0.25  # s between snapshots (4 Hz; the issue asks >= 2 Hz)
VIEW_SHARE = 0.05  # the view's look at the hub takes at most this share of the event loop (big fleets: slower)
BACKLOG = 500  # events kept for late subscribers
SUBSCRIBER_QUEUE = 256  # frames queued per subscriber before it is dropped as too slow
TRAIL_S = 30.0  # s of trail kept per drone for late subscribers
FINISH_RADIUS = 2.0  # m from the final waypoint that counts as arrived
PAIR_ALL_UP_TO = 10  # drones: up to this many, every pair is in the snapshot
PAIR_RANGE = 5.0  # beyond that, pairs closer than PAIR_RANGE * delta (grid neighbours, never all pairs)
SHOW_CLOSED_S = 60.0  # s a closed conflict stays in the snapshots (the event list keeps the rest)
MOVED_EPS = 0.05  # m: a waypoint of a revision farther than this from the previous plan "changed"
EVENT_KINDS = (
    "entered_prohibited_zone", "left_prohibited_zone",  # UAS geographical zones (utm4d.hub.zones)
    "drone_registered", "drone_flying", "drone_lost", "drone_recovered", "drone_nonconforming",
    "drone_conforming", "drone_finished", "conflict_found", "conflict_resolved", "conflict_cleared",
    "conflict_unresolved", "revision_sent", "revision_acked", "revision_refused", "separation_lost",
    "separation_restored",
)
STATES = ("registered", "flying", "lost", "finished", "nonconforming")


# ---------------------------------------------------------------------------------------------
# Frame models (what /ws/view sends; documented in docs/webui.md)


class ViewDrone(BaseModel):
    id: str
    priority: int
    state: Literal["registered", "flying", "lost", "finished", "nonconforming"]
    connected: bool
    revision: int
    revision_in_use: int | None
    position: list[float] | None  # hub frame ENU m, extrapolated to the snapshot time
    velocity: list[float] | None  # ENU m/s
    heading: float | None  # deg clockwise from north
    schedule_offset: float | None  # s, > 0 = late
    deviation: float | None  # m from the plan position at the same (offset-corrected) time
    telemetry_time: float | None  # UNIX s of the last sample


class ViewPair(BaseModel):
    drones: list[str]  # 2 ids, sorted
    distance: float  # m, live (positions extrapolated to the same instant)
    min_distance: float  # m, smallest flown so far while both were flying
    below: bool  # distance < safety_distance while both fly: the red alarm


class ViewMove(BaseModel):
    drone: str  # the drone that moved (the lower priority one)
    revision: int
    deviation: float  # m, largest displacement from its previous plan
    bearing: float  # deg clockwise from north of the horizontal displacement there
    climb: float  # m, vertical displacement there (> 0 up)
    direction: str  # human words, e.g. "north-east, 0.4 m up"
    time: float  # UNIX s of the largest displacement


class ViewConflict(BaseModel):
    id: int
    drones: list[str]
    detected: float  # UNIX s
    time: float  # UNIX s of the predicted loss of separation
    distance: float  # m, predicted
    status: str  # open | resolved | unresolved | cleared
    markers: dict[str, list[float]]  # drone id -> hub frame ENU m on its plan at `time` when detected
    moves: list[ViewMove]  # how it was resolved


class Hello(BaseModel):
    v: int = VIEW_VERSION
    type: Literal["hello"] = "hello"
    time: float
    safety_distance: float  # m, delta
    tau: float  # s
    margin: float  # m
    horizon: float  # s
    period: float  # s between snapshots
    origin: dict[str, float] | None
    trails: dict[str, list[list[float]]]  # drone id -> [[t, x, y, z], ...] recent positions


class PlanFrame(BaseModel):
    v: int = VIEW_VERSION
    type: Literal["plan"] = "plan"
    drone: str
    revision: int
    priority: int
    epoch: float  # UNIX s of plan time 0
    waypoints: list[list[float]]  # [[x, y, z, t]] hub frame ENU m, UNIX s
    previous: list[list[float]] | None  # the revision it replaces (ghosted)
    changed: list[bool]  # per segment of `waypoints`: moved by this revision
    reason: dict[str, Any] | None


class EventFrame(BaseModel):
    v: int = VIEW_VERSION
    type: Literal["event"] = "event"
    seq: int
    time: float  # UNIX s
    kind: str  # one of EVENT_KINDS
    drones: list[str]
    text: str
    data: dict[str, Any] = Field(default_factory=dict)


class Snapshot(BaseModel):
    v: int = VIEW_VERSION
    type: Literal["snapshot"] = "snapshot"
    seq: int
    time: float  # UNIX s
    drones: list[ViewDrone]
    pairs: list[ViewPair]
    conflicts: list[ViewConflict]


FRAMES = {"hello": Hello, "plan": PlanFrame, "event": EventFrame, "snapshot": Snapshot}


def parse_frame(text: str) -> BaseModel:
    """Parse and validate one /ws/view frame (for clients and tests); ValueError when it is not one."""
    doc = json.loads(text)
    if not isinstance(doc, dict) or doc.get("v") != VIEW_VERSION or doc.get("type") not in FRAMES:
        raise ValueError(f"not a v{VIEW_VERSION} view frame: {text[:80]!r}")
    return FRAMES[doc["type"]].model_validate(doc)


# ---------------------------------------------------------------------------------------------
# The bus


class Subscription:
    """One subscriber's bounded queue of encoded frames; iterate it to receive them."""

    def __init__(self, bus: "EventBus", maxsize: int):
        self.bus = bus
        self.queue: asyncio.Queue[str] = asyncio.Queue(maxsize)
        self.dropped = False

    def __aiter__(self) -> "Subscription":
        return self

    async def __anext__(self) -> str:
        if self.dropped and self.queue.empty():
            raise StopAsyncIteration
        return await self.queue.get()

    def close(self) -> None:
        self.bus._subs.discard(self)


class EventBus:
    """Bounded broadcast of JSON frames: ``publish`` never blocks; slow subscribers are dropped."""

    def __init__(self, backlog: int = BACKLOG, queue_size: int = SUBSCRIBER_QUEUE):
        self._subs: set[Subscription] = set()
        self.backlog: collections.deque[str] = collections.deque(maxlen=backlog)  # event frames
        self.queue_size = queue_size
        self.published = 0
        self.dropped = 0

    def publish(self, frame: BaseModel, keep: bool = False) -> str:
        """Send ``frame`` to every subscriber; ``keep``: also to later ones (the event backlog)."""
        return self.publish_text(frame.model_dump_json(), keep)

    def publish_text(self, text: str, keep: bool = False) -> str:
        """:meth:`publish` of an already encoded frame."""
        self.published += 1
        if keep:
            self.backlog.append(text)
        for sub in list(self._subs):
            try:
                sub.queue.put_nowait(text)
            except asyncio.QueueFull:
                sub.dropped = True
                self._subs.discard(sub)
                self.dropped += 1
                log.warning("live view subscriber too slow: dropped")
        return text

    @contextlib.contextmanager
    def subscribe(self):
        sub = Subscription(self, self.queue_size)
        self._subs.add(sub)
        try:
            yield sub
        finally:
            sub.close()

    def __len__(self) -> int:
        return len(self._subs)


# ---------------------------------------------------------------------------------------------
# Pure geometry


def bearing_words(east: float, north: float, up: float) -> str:
    """'north-east, 0.4 m up' style description of a displacement (m)."""
    names = ["north", "north-east", "east", "south-east", "south", "south-west", "west", "north-west"]
    parts = []
    if math.hypot(east, north) >= MOVED_EPS:
        b = math.degrees(math.atan2(east, north)) % 360.0
        parts.append(f"{names[int((b + 22.5) // 45) % 8]} {math.hypot(east, north):.1f} m")
    if abs(up) >= MOVED_EPS:
        parts.append(f"{abs(up):.1f} m {'up' if up > 0 else 'down'}")
    return ", ".join(parts) or "unchanged"


def revision_change(previous: np.ndarray, new: np.ndarray) -> tuple[np.ndarray, dict[str, float]]:
    """What a revision changed: per segment of ``new`` whether it moved, and the largest displacement.

    Both (n, 4) x, y, z (m), t (s) in one frame and time base; ``previous`` is sampled at the new
    waypoint times. Returns (changed (n-1,) bool, {deviation, bearing, climb, time, east, north}).
    """
    d = new[:, :3] - position_at(previous, new[:, 3])
    norm = np.linalg.norm(d, axis=1)
    moved = norm > MOVED_EPS
    changed = moved[:-1] | moved[1:]
    k = int(np.argmax(norm))
    east, north, up = (float(v) for v in d[k])
    return changed, {
        "deviation": float(norm[k]), "bearing": math.degrees(math.atan2(east, north)) % 360.0,
        "climb": up, "time": float(new[k, 3]), "east": east, "north": north,
    }


def pair_distances(positions: np.ndarray, within: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs i < j of (n, 3) positions with their distance (m), vectorised: all of them, or with
    ``within`` only those closer than ``within`` m, found on a sparse grid of ``within`` m cells
    (:func:`utm4d.monitoring.detect_grid`: each position against its own and neighbouring cells,
    never all pairs)."""
    n = positions.shape[0]
    if within is None:
        i, j = np.triu_indices(n, k=1)
    else:
        pts = np.column_stack([positions, np.zeros(n)])
        pairs = detect_grid(pts, np.arange(n), within, 1.0, within)
        i, j = pairs[:, 0], pairs[:, 1]
    return i, j, np.linalg.norm(positions[i] - positions[j], axis=1)


def heading_of(velocity: np.ndarray) -> float | None:
    """Degrees clockwise from north of an ENU velocity; None when (nearly) hovering."""
    if math.hypot(velocity[0], velocity[1]) < 0.2:
        return None
    return math.degrees(math.atan2(velocity[0], velocity[1])) % 360.0


def flight_sets(registrations: list[dict[str, Any]], slack: float = 10.0) -> list[dict[str, Any]]:
    """Group journalled registrations into runs ("flight sets"): plans whose spans overlap.

    ``registrations``: rows with ``drone_id``, ``epoch`` (UNIX s) and ``waypoints`` [[x, y, z, t]].
    Returns [{id: 1.., start, end, drones}] oldest first; spans closer than ``slack`` s merge.
    """
    spans = sorted(
        (r["epoch"] + r["waypoints"][0][3], r["epoch"] + r["waypoints"][-1][3], r["drone_id"]) for r in registrations
    )
    sets: list[dict[str, Any]] = []
    for start, end, drone in spans:
        if sets and start <= sets[-1]["end"] + slack:
            s = sets[-1]
            s["end"] = max(s["end"], end)
            if drone not in s["drones"]:
                s["drones"].append(drone)
        else:
            sets.append({"id": len(sets) + 1, "start": start, "end": end, "drones": [drone]})
    return sets


# ---------------------------------------------------------------------------------------------
# The live view of a hub


@dataclass
class _DroneTrack:
    registered_at: float
    state: str = "registered"
    waypoints: np.ndarray | None = None  # hub frame, hub s: identity tells a new plan
    revision: int = -1
    heading: float | None = None
    trail: collections.deque = field(default_factory=lambda: collections.deque(maxlen=int(TRAIL_S / VIEW_PERIOD)))
    acked: set[int] = field(default_factory=set)
    revisions_seen: int = 0
    span: tuple[Any, float, float, list[float]] | None = None  # cached (plan, start, end UNIX s, final m)


class LiveView:
    """Turns the hub's state into view frames on ``hub.view_bus`` (its task is owned by ``Hub.running()``).

    ``hub``: the :class:`utm4d.hub.service.Hub` (read only: ``config``, ``drones``, ``conflicts``,
    ``t_ref``, ``origin``, ``view_bus``). Its own tables follow the hub's: a drone or conflict the
    hub forgot is forgotten here too.
    """

    def __init__(self, hub: Any, period: float = VIEW_PERIOD):
        self.hub = hub
        self.period = period
        self.effective_period = period  # s, the period in use (longer for a big fleet: VIEW_SHARE)
        self.bus: EventBus = hub.view_bus
        self.seq = 0
        self.plans: dict[str, PlanFrame] = {}  # latest plan frame per drone (for late subscribers)
        self._tracks: dict[str, _DroneTrack] = {}
        self._conflicts: dict[int, str] = {}
        self._markers: dict[int, dict[str, list[float]]] = {}
        self._moves: dict[int, list[ViewMove]] = {}
        self._below_now: set[tuple[str, str]] = set()
        self._min: dict[tuple[str, str], float] = {}
        self.last_snapshot: Snapshot | None = None
        self._zone_seen = 0.0  # UNIX s of the last zone alert forwarded

    @property
    def nonconforming_distance(self) -> float:
        """m off the plan (same time) beyond which a flying drone shows as non-conforming."""
        c = self.hub.config
        return max(2.0 * c.margin, 0.5 * c.safety_distance)

    async def run(self) -> None:
        """Every ``period`` s: one look at the hub (events always; the snapshot, encoded in a worker
        thread, only while a page is subscribed)."""
        while True:
            t0 = time.thread_time()  # CPU time: a machine busy elsewhere does not slow the view down
            try:
                snap = self.tick(publish=False, snapshot=len(self.bus) > 0)
                spent = time.thread_time() - t0
                if snap is not None:
                    self.bus.publish_text(await asyncio.to_thread(snap.model_dump_json))
            except Exception:  # the view must never stop the hub
                log.exception("live view tick failed")
                spent = time.thread_time() - t0
            # at most VIEW_SHARE of the event loop: a big fleet gets its snapshots less often
            self.effective_period = max(self.period, spent / VIEW_SHARE)
            await asyncio.sleep(self.effective_period)

    def hello(self) -> Hello:
        c = self.hub.config
        return Hello(
            time=time.time(), safety_distance=c.safety_distance, tau=c.tau, margin=c.margin, horizon=c.horizon,
            period=self.period, origin=self.hub.origin.model_dump() if self.hub.origin else None,
            trails={k: [list(p) for p in tr.trail] for k, tr in self._tracks.items()},
        )

    def _event(self, kind: str, drones: list[str], text: str, when: float, **data: Any) -> None:
        self.seq += 1
        self.bus.publish(EventFrame(seq=self.seq, time=when, kind=kind, drones=drones, text=text, data=data), keep=True)

    # -- one look at the hub ---------------------------------------------------------------------

    def tick(self, now: float | None = None, publish: bool = True, snapshot: bool = True) -> Snapshot | None:
        """One look at the hub: events for what changed; the snapshot (published on the bus when
        ``publish``) unless ``snapshot`` is False."""
        hub = self.hub
        now = time.time() if now is None else now
        t_ref = hub.t_ref
        self._forget()
        self._registrations(now)
        self._conflict_events(now)
        self._zone_events()
        self._plans_and_revisions(now)
        stale_after = hub.config.telemetry_stale
        rows: list[tuple[Any, _DroneTrack, str, list[float] | None, list[float] | None, float | None]] = []
        for d in list(hub.drones.values()):
            tr = self._tracks[d.id]
            s = d.sample
            pos = vel = None
            deviation = None
            if s is not None:  # plain floats: this runs for every drone 4 times a second
                age = now - (s.time + t_ref)
                k = min(max(age, 0.0), 1.0)
                vel = s.velocity.tolist()
                pos = [p + v * k for p, v in zip(s.position.tolist(), vel)]
                h = heading_of(vel)
                tr.heading = h if h is not None else tr.heading
                # the hub's conformance check (every tau): how far off its offset-shifted plan it was
                if d.deviation is not None:
                    deviation = math.sqrt(sum(x * x for x in d.deviation.tolist()))
                if age <= stale_after:
                    tr.trail.append((round(now, 2), round(pos[0], 2), round(pos[1], 2), round(pos[2], 2)))
            state = self._state(d, tr, now, pos, deviation)
            if state != tr.state:
                self._state_event(d.id, tr.state, state, now, deviation)
                tr.state = state
            rows.append((d, tr, state, pos, vel, deviation))
        pairs = self._pairs([(r[0].id, r[2], r[3]) for r in rows], now)
        if not snapshot:
            return None
        views = [  # built from the hub's own values: no validation needed (the frame's schema is the model's)
            ViewDrone.model_construct(
                id=d.id, priority=d.priority, state=state, connected=d.conn is not None, revision=d.revision,
                revision_in_use=d.sample.revision if d.sample else None, position=pos, velocity=vel,
                heading=tr.heading, schedule_offset=d.sample.schedule_offset if d.sample else None,
                deviation=deviation, telemetry_time=d.sample.time + t_ref if d.sample else None,
            )
            for d, tr, state, pos, vel, deviation in rows
        ]
        conflicts = [
            ViewConflict(
                id=rec.id, drones=[rec.a, rec.b], detected=rec.detected, time=rec.time, distance=rec.distance,
                status=rec.status, markers=self._markers.get(rec.id, {}), moves=self._moves.get(rec.id, []),
            )
            for rec in hub.conflicts.values() if rec.current or now - rec.updated < SHOW_CLOSED_S
        ]
        self.seq += 1
        snap = Snapshot(seq=self.seq, time=now, drones=views, pairs=pairs, conflicts=conflicts)
        if publish:
            self.bus.publish(snap)
        return snap

    def _zone_events(self) -> None:
        """The hub's zone alerts (a drone reported inside an active prohibited zone, then out) as page events."""
        for ev in list(self.hub.events):
            if ev["kind"] not in ("entered_prohibited_zone", "left_prohibited_zone") or ev["time"] <= self._zone_seen:
                continue
            self._zone_seen = ev["time"]
            verb = "inside" if ev["kind"].startswith("entered") else "out of"
            self._event(ev["kind"], [ev["drone"]], f"{ev['drone']} {verb} prohibited zone {', '.join(ev['zones'])}",
                        ev["time"], zones=ev["zones"])

    def _forget(self) -> None:
        """Drop the tables of drones and conflicts the hub no longer holds."""
        hub = self.hub
        for k in [k for k in self._tracks if k not in hub.drones]:
            del self._tracks[k]
            self.plans.pop(k, None)
        if any(a not in hub.drones or b not in hub.drones for a, b in self._min):
            self._min = {k: v for k, v in self._min.items() if k[0] in hub.drones and k[1] in hub.drones}
        for cid in [c for c in self._conflicts if c not in hub.conflicts]:
            del self._conflicts[cid]
            self._markers.pop(cid, None)
            self._moves.pop(cid, None)

    def _state(self, d: Any, tr: _DroneTrack, now: float, pos: list[float] | None, deviation: float | None) -> str:
        s = d.sample
        if tr.state == "finished" and tr.waypoints is d.hub_waypoints:
            return "finished"
        if tr.span is None or tr.span[0] is not d.waypoints:  # (plan, start, end, final position) per plan
            tr.span = (d.waypoints, d.epoch + float(d.waypoints[0, 3]), d.epoch + float(d.waypoints[-1, 3]),
                       d.hub_waypoints[-1, :3].tolist())
        _, plan_start, plan_end, final = tr.span
        plan_end += max(float(s.schedule_offset), 0.0) if s else 0.0
        if pos is not None and now >= plan_end - 0.5 and math.dist(pos, final) < FINISH_RADIUS:
            return "finished"
        if d.conn is None and now >= plan_end:  # left after its plan ended (lost before: stays lost)
            return "finished" if s is not None and tr.state != "lost" else "lost"
        stale = s is None or now - (s.time + self.hub.t_ref) > self.hub.config.telemetry_stale
        if d.conn is None or (s is not None and stale) or getattr(d, "lost", False):
            return "lost"
        if s is None or now < plan_start:
            return "registered"
        conforming = getattr(d, "conforming", None)  # the hub's own conformance check, when it has one
        if conforming is False or (conforming is None and deviation is not None and deviation > self.nonconforming_distance):
            return "nonconforming"
        return "flying"

    def _state_event(self, drone: str, old: str, new: str, now: float, deviation: float | None) -> None:
        if new == "flying":
            kind, text = {
                "lost": ("drone_recovered", f"{drone} recovered"),
                "nonconforming": ("drone_conforming", f"{drone} back on its plan"),
            }.get(old, ("drone_flying", f"{drone} started its plan"))
        elif new == "lost":
            kind, text = "drone_lost", f"{drone} lost (no link or no fresh telemetry)"
        elif new == "nonconforming":
            kind, text = "drone_nonconforming", f"{drone} non-conforming: {deviation or 0:.1f} m off its plan"
        elif new == "finished":
            kind, text = "drone_finished", f"{drone} finished its plan"
        elif old == "lost":
            kind, text = "drone_recovered", f"{drone} recovered"
        else:
            return
        self._event(kind, [drone], text, now, state=new, previous=old)

    def _registrations(self, now: float) -> None:
        for d in list(self.hub.drones.values()):
            tr = self._tracks.get(d.id)
            if tr is None or tr.registered_at != d.registered_at:
                self._event("drone_registered", [d.id], f"{d.id} registered: priority {d.priority}, "
                            f"{d.waypoints.shape[0]} waypoints, revision {d.revision}", now, priority=d.priority)
                old = tr
                tr = _DroneTrack(d.registered_at)
                if old is not None:
                    tr.trail, tr.acked, tr.revisions_seen = old.trail, old.acked, old.revisions_seen
                self._tracks[d.id] = tr

    def _plans_and_revisions(self, now: float) -> None:
        for d in list(self.hub.drones.values()):
            tr = self._tracks[d.id]
            for r in d.history[tr.revisions_seen:]:
                refs = (r.reason or {}).get("conflicts", [])
                why = ", ".join(f"conflict {c['conflict_id']} with {c['other']}" for c in refs)
                self._event("revision_sent", [d.id] + [c["other"] for c in refs],
                            f"revision {r.revision} sent to {d.id}" + (f" ({why})" if why else ""), r.issued_at,
                            revision=r.revision, conflicts=[c["conflict_id"] for c in refs])
            tr.revisions_seen = len(d.history)
            for r in d.history:
                if r.acked_at is not None and r.revision not in tr.acked:
                    tr.acked.add(r.revision)
                    kind = "revision_acked" if r.accepted else "revision_refused"
                    self._event(kind, [d.id], f"{d.id} {'acked' if r.accepted else 'refused'} revision {r.revision}",
                                r.acked_at, revision=r.revision)
            if tr.waypoints is not d.hub_waypoints:
                self._plan_frame(d, tr)

    def _plan_frame(self, d: Any, tr: _DroneTrack) -> None:
        t_ref = self.hub.t_ref
        new = d.hub_waypoints.copy()
        new[:, 3] += t_ref
        prev = self.plans.get(d.id)
        if prev is not None and prev.revision < d.revision:
            previous = np.asarray(prev.waypoints)
        elif d.revision > 0 and getattr(d, "replaced", None) is not None:  # registered and revised within one tick
            previous = d.replaced.copy()
            previous[:, 3] += t_ref
        else:
            previous = None
        if previous is not None:
            changed, move = revision_change(previous, new)
            for c in (d.reason or {}).get("conflicts", []):
                self._moves.setdefault(c["conflict_id"], []).append(
                    ViewMove(drone=d.id, revision=d.revision, deviation=move["deviation"], bearing=move["bearing"],
                             climb=move["climb"], time=move["time"],
                             direction=bearing_words(move["east"], move["north"], move["climb"]))
                )
        else:
            changed = np.zeros(max(new.shape[0] - 1, 0), dtype=bool)
        frame = PlanFrame(
            drone=d.id, revision=d.revision, priority=d.priority, epoch=d.epoch, waypoints=np.round(new, 3).tolist(),
            previous=np.round(previous, 3).tolist() if previous is not None else None,
            changed=changed.tolist(), reason=d.reason if previous is not None else None,
        )
        self.plans[d.id] = frame
        tr.waypoints = d.hub_waypoints
        tr.revision = d.revision
        self.bus.publish(frame)

    def _conflict_events(self, now: float) -> None:
        hub = self.hub
        for rec in list(hub.conflicts.values()):
            old = self._conflicts.get(rec.id)
            if old == rec.status:
                continue
            self._conflicts[rec.id] = rec.status
            pair = [rec.a, rec.b]
            if old is None:
                markers = {}  # on the plans in conflict: the ones shown before this tick's revisions
                for k in pair:
                    shown = self.plans.get(k)
                    d = hub.drones.get(k)
                    if shown is not None:
                        at = position_at(np.asarray(shown.waypoints), rec.time)
                    elif d is not None:
                        at = position_at(d.hub_waypoints, rec.time - hub.t_ref)
                    else:
                        continue
                    markers[k] = [round(float(v), 3) for v in at]
                self._markers[rec.id] = markers
                self._event("conflict_found", pair, f"conflict {rec.id} found: {rec.a} and {rec.b} predicted "
                            f"{rec.distance:.2f} m apart in {rec.time - now:.1f} s (delta "
                            f"{hub.config.safety_distance:g} m)", rec.detected, conflict=rec.id, distance=rec.distance,
                            at=rec.time)
                if rec.status == "open":
                    continue
            moves = self._moves.get(rec.id, [])
            how = "; ".join(f"{mv.drone} moved {mv.direction} (max {mv.deviation:.1f} m)" for mv in moves)
            kind = {"resolved": "conflict_resolved", "cleared": "conflict_cleared",
                    "unresolved": "conflict_unresolved"}.get(rec.status)
            if kind is not None:
                self._event(kind, pair, f"conflict {rec.id} ({rec.a}, {rec.b}) {rec.status}" + (f": {how}" if how else ""),
                            rec.updated, conflict=rec.id)

    def _pairs(self, drones: list[tuple[str, str, list[float] | None]], now: float) -> list[ViewPair]:
        """Live distance of the pairs that matter (vectorised; ``drones``: (id, state, position)):
        every pair of a small fleet, else the pairs closer than PAIR_RANGE delta, found from grid
        neighbours (never all pairs); alarm events for those below delta while both fly."""
        live = [(i, st, p) for i, st, p in drones if p is not None and st in ("registered", "flying", "nonconforming")]
        if len(live) < 2:
            self._below_now = set()
            return []
        delta = self.hub.config.safety_distance
        positions = np.array([p for _, _, p in live])
        i, j, dist = pair_distances(positions, None if len(live) <= PAIR_ALL_UP_TO else PAIR_RANGE * delta)
        fly = np.array([st != "registered" for _, st, _ in live])
        both = fly[i] & fly[j]
        below = both & (dist < delta)
        show = np.ones_like(below)
        ids = [k for k, _, _ in live]
        key = lambda a, b: tuple(sorted((ids[a], ids[b])))  # noqa: E731
        now_below = {key(a, b): float(d) for a, b, d in zip(i[below].tolist(), j[below].tolist(), dist[below].tolist())}
        present = set(ids)
        for k, d in now_below.items():
            if k not in self._below_now:
                self._event("separation_lost", list(k), f"{k[0]} and {k[1]} {d:.2f} m apart: below delta {delta:g} m",
                            now, distance=d)
        for k in self._below_now:
            if k not in now_below and k[0] in present and k[1] in present:
                d = math.dist(live[ids.index(k[0])][2], live[ids.index(k[1])][2])
                self._event("separation_restored", list(k), f"{k[0]} and {k[1]} {d:.2f} m apart again", now, distance=d)
        self._below_now = set(now_below)
        out = []
        for a, b, d, bf, bl in zip(i[show].tolist(), j[show].tolist(), dist[show].tolist(), both[show].tolist(),
                                   below[show].tolist()):
            k = key(a, b)
            if bf:
                self._min[k] = min(self._min.get(k, math.inf), d)
            out.append(ViewPair(drones=list(k), distance=d, min_distance=self._min.get(k, d), below=bl))
        return out


# ---------------------------------------------------------------------------------------------
# Replay from the journal (blocking reads: call through asyncio.to_thread)


def replay_sets(journal: Any) -> list[dict[str, Any]]:
    return flight_sets([r for r in journal.plans() if r["source"] == "register"])


def replay_data(journal: Any, set_id: str, hub_origin: Any, safety_distance: float) -> dict[str, Any] | None:
    """A finished run from the journal: plans and revisions, telemetry, conflicts (hub frame, UNIX s)."""
    plans = journal.plans()
    sets = flight_sets([r for r in plans if r["source"] == "register"])
    if not sets:
        return None
    chosen = sets[-1] if set_id == "latest" else next((s for s in sets if str(s["id"]) == set_id), None)
    if chosen is None:
        return None
    lo, hi = chosen["start"] - 60.0, chosen["end"] + 60.0
    origin = hub_origin
    drones: dict[str, Any] = {}
    frames: dict[str, Any] = {}
    for r in plans:
        if r["drone_id"] not in chosen["drones"] or not (lo <= r["recorded"] <= hi):
            continue
        o = Origin(**r["origin"]) if r["origin"] else None
        if origin is None and o is not None:
            origin = o
        frames[r["drone_id"]] = o
        wp = np.asarray(r["waypoints"], dtype=float)
        wp[:, :3] = enu_to_frame(wp[:, :3], o, origin)
        wp[:, 3] += r["epoch"]
        dr = drones.setdefault(r["drone_id"], {"priority": r["priority"], "plans": [], "telemetry": []})
        dr["plans"].append({
            "revision": r["revision"], "epoch": r["epoch"], "recorded": r["recorded"], "source": r["source"], "acked": r["acked"],
            "reason": r["reason"], "waypoints": np.round(wp, 3).tolist(),
        })
    rows = journal.query("SELECT * FROM telemetry WHERE time BETWEEN ? AND ? ORDER BY time", (lo, hi))
    by_drone: dict[str, list[list[float]]] = {}
    for t in rows:
        if t["drone_id"] in drones:
            by_drone.setdefault(t["drone_id"], []).append(
                [t["time"], t["x"], t["y"], t["z"], t["vx"], t["vy"], t["vz"], t["schedule_offset"], t["revision"]]
            )
    for k, tel in by_drone.items():
        a = np.asarray(tel, dtype=float)
        a[:, 1:4] = enu_to_frame(a[:, 1:4], frames.get(k), origin)
        drones[k]["telemetry"] = np.round(a, 3).tolist()
    conflicts = [
        c for c in journal.conflicts() if c["drone_a"] in drones and c["drone_b"] in drones and lo <= c["detected"] <= hi
    ]
    return {
        "v": VIEW_VERSION, "type": "replay", "set": chosen, "sets": sets, "safety_distance": safety_distance,
        "origin": origin.model_dump() if origin is not None else None, "drones": drones, "conflicts": conflicts,
    }


# ---------------------------------------------------------------------------------------------
# Routes (added to the hub's app by create_app)


def add_routes(app: FastAPI, hub: Any) -> None:
    """``GET /`` (the page), ``/static/*`` (its files), WebSocket ``/ws/view``, ``GET /replay[/{set}]``.

    ``/replay`` is guarded by the app's read-token middleware (:func:`utm4d.hub.auth.read_allowed`);
    ``/ws/view`` (not HTTP) makes the same check itself."""
    app.mount("/static", StaticFiles(directory=WEB_DIR), name="static")

    @app.get("/", include_in_schema=False)
    async def index() -> FileResponse:
        """The live traffic page (``?replay=<set>|latest`` plays a finished run back)."""
        return FileResponse(WEB_DIR / "index.html", media_type="text/html")

    @app.get("/replay")
    async def replay_list(request: Request) -> dict[str, Any]:
        """Flight sets (runs) in the hub's journal, oldest first (none without a journal)."""
        if hub.journal is None:
            return {"sets": []}
        await hub.journal.flush(timeout=hub.config.journal_wait_s)
        return {"sets": await asyncio.to_thread(replay_sets, hub.journal)}

    @app.get("/replay/{set_id}")
    async def replay(set_id: str, request: Request) -> dict[str, Any]:
        """One flight set (``latest`` or its number): plans, revisions, telemetry and conflicts for replay."""
        if hub.journal is None:
            raise HTTPException(status_code=404, detail="the hub has no journal")
        await hub.journal.flush(timeout=hub.config.journal_wait_s)
        data = await asyncio.to_thread(replay_data, hub.journal, set_id, hub.origin, hub.config.safety_distance)
        if data is None:
            raise HTTPException(status_code=404, detail=f"no flight set {set_id!r} in the journal")
        return data

    @app.websocket("/ws/view")
    async def view(ws: WebSocket) -> None:
        await serve_view(hub, ws)


async def serve_view(hub: Any, ws: Any) -> None:
    """One page's stream: hello, current plans, the event backlog, then live frames."""
    if not read_allowed(hub.config.read_token, ws.headers, ws.query_params):
        await ws.close(code=1008)
        return
    await ws.accept()
    live: LiveView = hub.live
    with hub.view_bus.subscribe() as sub:
        try:
            await ws.send_text(live.hello().model_dump_json())
            for frame in list(live.plans.values()):
                await ws.send_text(frame.model_dump_json())
            for text in list(hub.view_bus.backlog):
                await ws.send_text(text)

            async def pump() -> None:
                async for text in sub:
                    await ws.send_text(text)

            async def drain() -> None:  # the page sends nothing; notice it leaving
                while (await ws.receive())["type"] != "websocket.disconnect":
                    pass

            tasks = [asyncio.create_task(pump()), asyncio.create_task(drain())]
            try:
                await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            finally:
                for t in tasks:
                    t.cancel()
                for t in tasks:
                    with contextlib.suppress(asyncio.CancelledError, Exception):
                        await t
        except Exception as e:  # a page going away is normal
            log.debug("live view subscriber closed: %s", e)
        finally:
            with contextlib.suppress(Exception):
                await ws.close()
