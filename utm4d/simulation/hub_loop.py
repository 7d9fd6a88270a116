"""The hub in the loop, in fast time (issue 27, item 3): the ``hub`` policy of ``utm4d simulate``.

The :class:`~utm4d.hub.service.Hub` that ``utm4d serve`` runs (its monitoring cycle,
deconfliction, revisions, acks and clearance, the authority's ranks) on a
:class:`~utm4d.clock.VirtualClock`, and every drone of the :class:`~.flights.FlightBatch` linked
to it by the protocol's own messages (:mod:`utm4d.messages`: register, accepted / rejected,
telemetry, plan_revision, ack) over an in-memory link that hands them to the same handlers as
the WebSocket (:mod:`utm4d.hub.protocol`). The simulation moves the clock; the hub runs one cycle
every tau of it (what its monitoring loop does on the wall clock), so no sleep decides anything.

A drone registers (files the plan as filed) REGISTER_LEAD s before its plan starts, takes off only
once accepted (a refused plan is not flown), streams telemetry every ``telemetry_period`` s from
then on (before it appears at its first waypoint: that waypoint and how late it is; then its
measured position and velocity, the revision it flies, how late it is), applies
each revision it receives and acks it, and closes its link once done. Link faults, each off by
default and seeded (:class:`LinkFaults`): telemetry frames lost, a one-way latency, drones whose
link goes down for good mid-flight, and drones that ignore revisions (neither apply nor ack them).
"""

from __future__ import annotations

import asyncio
import collections
import math
import time
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from .. import messages as m
from ..clock import VirtualClock
from ..hub import protocol
from ..hub.auth import TokenStore
from ..hub.config import SLOT_TOLERANCE, HubConfig
from ..hub.service import Hub
from .flights import DONE, WAITING, FlightBatch

EPOCH = 1.8e9  # UNIX s of the plan clock's t = 0 in a simulation (any fixed value: runs repeat exactly)
TOKEN = "simulated-drone-token"
REGISTER_LEAD = 120.0  # s before its plan starts a drone files it (or at the simulation's start if later)


@dataclass(frozen=True)
class LinkFaults:
    """What the link does to the protocol, each off by default: ``loss`` the fraction of telemetry
    frames lost (each independently), ``latency`` s one way (every message, both ways),
    ``dropout`` the fraction of drones whose link goes down for good at a uniformly drawn time in
    their flight, ``ignore`` the fraction of non-conforming drones that ignore every revision
    (never apply nor ack one), ``offplan`` the fraction that leave their plan at a drawn moment
    of their flight and fly straight on at the speed they had (a fly-away: still reporting,
    deaf to revisions); ``seed``; ``drop_at`` and ``leave_at`` name drones whose link goes down,
    or who leave their plan, at a given plan clock time (s): scripted faults."""

    loss: float = 0.0
    latency: float = 0.0
    dropout: float = 0.0
    ignore: float = 0.0
    offplan: float = 0.0
    seed: int = 0
    drop_at: tuple[tuple[str, float], ...] = ()  # (drone id, plan clock s): that drone's link goes down then
    leave_at: tuple[tuple[str, float], ...] = ()  # (drone id, plan clock s): that drone leaves its plan then

    def check(self) -> None:
        for name in ("loss", "dropout", "ignore", "offplan"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 1):
                raise ValueError(f"{name}: must be a fraction in [0, 1] (got {v!r})")
        if not (math.isfinite(self.latency) and 0 <= self.latency <= 10):
            raise ValueError(f"latency: must be a number of s in [0, 10] (got {self.latency!r})")


class MemoryConnection:
    """One drone's link, in memory: what the hub sends is queued for the drone (delivered
    ``latency`` s later by the simulation)."""

    def __init__(self, index: int, peer: str, wire: collections.deque, clock: VirtualClock):
        self.index = index
        self.peer = peer
        self.drone_id: str | None = None
        self.closed = asyncio.Event()
        self._wire = wire  # (sent at UNIX s, drone, message), shared by every connection: FIFO
        self.clock = clock

    def send(self, msg: Any) -> bool:
        if self.closed.is_set():
            return False
        self._wire.append((self.clock.time(), self.index, msg))
        return True


class HubInTheLoop:
    """The hub and the drones' side of the protocol for one :class:`FlightBatch`, stepped with it.

    ``plans`` (filed, plan clock s), ``ids``, ``priority`` (the authority's ranks: the drones
    declare none), ``max_speed`` (m/s), ``config`` the hub's, ``faults``; ``start`` (plan clock s)
    the first tick of the flights, when the hub starts."""

    def __init__(self, plans: Sequence[np.ndarray], ids: Sequence[str], priority: Sequence[int],
                 max_speed: Sequence[float], config: HubConfig, faults: LinkFaults = LinkFaults(), *,
                 start: float):
        faults.check()
        self.n = len(plans)
        self.ids = list(ids)
        self.plans = [np.asarray(w, dtype=float) for w in plans]
        self.config = config
        self.faults = faults
        # the hub starts REGISTER_LEAD s before the flights (its first cycles see the plans as filed)
        self.start = float(start)
        self.clock = VirtualClock(EPOCH + min(self.start, min(float(w[0, 3]) for w in self.plans) - REGISTER_LEAD))
        tokens = {i: {"token": TOKEN, "priority": int(p), "max_speed": float(v)}
                  for i, p, v in zip(self.ids, priority, max_speed)}
        self.hub = Hub(config, TokenStore(tokens=tokens), clock=self.clock)
        rng = np.random.default_rng([faults.seed, 2727])
        self._loss_rng = np.random.default_rng([faults.seed, 2728])
        self.ignores = rng.random(self.n) < faults.ignore
        rogue = np.random.default_rng([faults.seed, 2729])  # its own stream: adding it moves no other draw
        self.offplan = rogue.random(self.n) < faults.offplan
        self.offplan_fraction = rogue.random(self.n)  # where in its flight it leaves its plan
        self.left_plan_at = np.full(self.n, np.nan)  # plan clock s it did
        self.drops = rng.random(self.n) < faults.dropout
        self.drop_fraction = rng.random(self.n)  # where in its flight a dropping link goes down
        self.drop_time = np.full(self.n, np.inf)  # plan clock s a scripted fault takes a link down
        self.leave_time = np.full(self.n, np.inf)  # plan clock s a scripted fault takes a drone off its plan
        for field_name, times in (("drop_at", self.drop_time), ("leave_at", self.leave_time)):
            for name, when in getattr(faults, field_name):
                if name not in self.ids:
                    raise ValueError(f"{field_name}: no drone {name!r} in the traffic")
                times[self.ids.index(name)] = float(when)
        self.conns: list[MemoryConnection | None] = [None] * self.n
        self.state = np.zeros(self.n, dtype=np.int8)  # 0 not yet registered, 1 cleared, 2 refused, 3 link closed
        self.revision = np.zeros(self.n, dtype=np.int64)  # the revision each drone flies
        self.revisions_sent = np.zeros(self.n, dtype=np.int64)  # by the hub (the hub forgets drones that left)
        self.revisions_received = np.zeros(self.n, dtype=np.int64)  # by a drone still flying
        # the two directions of the link: (sent at UNIX s, drone, message), oldest first (one
        # latency for every message: first in, first delivered)
        self._to_hub: collections.deque[tuple[float, int, Any]] = collections.deque()
        self._to_drone: collections.deque[tuple[float, int, Any]] = collections.deque()
        self.next_cycle: float | None = None
        self._started = False  # the hub's time before the first flight tick has been run
        self.cycle_wall: list[float] = []  # s, each cycle on this machine (compute, apply, send)
        self.cycle_compute: list[float] = []  # s, its monitoring + deconfliction
        self.sent = {"telemetry": 0, "acks": 0}
        self.lost = {"telemetry": 0, "dropped_links": 0}
        self.refused: dict[str, str] = {}
        self._telemetry_every: int | None = None
        self.slot_wait = np.zeros(self.n)  # s each drone waited on the ground for a new take-off slot
        self.no_slot = np.zeros(self.n, dtype=bool)  # drones that never got one (never took off)

    # ---------------------------------------------------------------- the protocol's two ends
    async def _register(self, fb: FlightBatch, i: int) -> None:
        conn = MemoryConnection(i, f"sim:{self.ids[i]}", self._to_drone, self.clock)
        w = self.plans[i]
        body = m.PlanBody(priority=0, max_speed=float(fb.max_speed[i]), waypoints=w.tolist())
        msg = m.Register(id=self.ids[i], token=TOKEN, epoch=EPOCH, plan=body, revision=0)
        reply, _ = await protocol.register(self.hub, msg, conn)
        if isinstance(reply, m.Accepted):
            self.conns[i] = conn
            self.state[i] = 1
        else:
            self.state[i] = 2
            self.refused[self.ids[i]] = reply.reason if isinstance(reply, m.Rejected) else "no clearance (retry)"
            fb.cancel(np.array([i]))  # no clearance: not taken off

    def _deliver_to_hub(self) -> None:
        due = self.clock.time() - self.faults.latency + 1e-9
        wire = self._to_hub
        while wire and wire[0][0] <= due:
            _, i, msg = wire.popleft()
            conn = self.conns[i]
            if conn is not None and not conn.closed.is_set():
                protocol.receive(self.hub, conn, self.ids[i], msg)

    def _deliver_to_drones(self, fb: FlightBatch) -> None:
        due = self.clock.time() - self.faults.latency + 1e-9
        wire = self._to_drone
        revised: dict[int, np.ndarray] = {}
        while wire and wire[0][0] <= due:
            _, i, msg = wire.popleft()
            if not isinstance(msg, m.PlanRevision):
                continue
            self.revisions_sent[i] += 1
            if self.state[i] != 1 or fb.phase[i] == DONE:
                continue
            self.revisions_received[i] += 1
            if self.ignores[i] or np.isfinite(self.left_plan_at[i]):
                continue  # non-conforming: flies on as it likes, says nothing
            revised[i] = np.asarray(msg.waypoints, dtype=float)
            self.revision[i] = msg.revision
            self._to_hub.append((self.clock.time(), i, m.Ack(revision=msg.revision, accepted=True)))
            self.sent["acks"] += 1
        fb.revise(revised)  # applied, then acked (the acks above reach the hub after this tick)

    def _close(self, i: int, dropped: bool = False) -> None:
        conn = self.conns[i]
        if conn is not None:
            conn.closed.set()
            self.hub.detach(conn)
            self.conns[i] = None
        self.state[i] = 3
        if dropped:
            self.lost["dropped_links"] += 1

    def _leave_plans(self, fb: FlightBatch, t: float) -> None:
        """Off-plan drones whose moment has come: from where they are, straight on at their
        velocity until their plan's end (their own change: the hub is not told)."""
        due = np.isnan(self.left_plan_at) & (fb.phase != WAITING) & (fb.phase != DONE)
        due &= (self.offplan & (t >= fb.t0 + self.offplan_fraction * (fb.t_end - fb.t0))) | (t >= self.leave_time)
        away: dict[int, np.ndarray] = {}
        for i in np.flatnonzero(due).tolist():
            p, v = fb.vehicle.position[i], fb.vehicle.velocity[i]
            end = max(float(fb.t_end[i]), t + 1.0)
            away[i] = np.array([[*p, t], [*(p + v * (end - t)), end]])
            self.left_plan_at[i] = t
        fb.revise(away)

    def reaction_times(self) -> list[float]:
        """s from each off-plan drone leaving its plan to the first revision the hub sent another
        drone for a conflict with it (none: it never came near enough to need one)."""
        out = []
        for i in np.flatnonzero(np.isfinite(self.left_plan_at)).tolist():
            left = EPOCH + float(self.left_plan_at[i])
            me = self.ids[i]
            sent = [r["issued_at"] for c in self.hub.conflicts.values() if me in (c.a, c.b)
                    for r in c.revisions if r["drone"] != me and r["issued_at"] >= left]
            if sent:
                out.append(min(sent) - left)
        return out

    def _telemetry(self, fb: FlightBatch, t: float) -> None:
        """Every cleared drone not yet done: in the air, its measured state and lateness; before it
        appears (on its way to its first waypoint), that waypoint, at rest, late by the time past
        its plan's start (so the hub knows of a late take-off as soon as it is late)."""
        rows = np.flatnonzero((self.state == 1) & (fb.phase != DONE))
        if rows.size == 0:
            return
        waiting = fb.phase[rows] == WAITING
        p = fb.hold_at[rows]
        v = np.zeros((rows.size, 3))
        late = np.maximum(t - fb.t0[rows], 0.0)
        there = np.flatnonzero(~waiting)
        if there.size:
            r = rows[there]
            p[there] = fb.vehicle.measured_position()[r]
            v[there] = fb.vehicle.measured_velocity()[r]
            late[there] = fb.lateness(t, p[there], r)
        keep = self._loss_rng.random(rows.size) >= self.faults.loss
        self.lost["telemetry"] += int((~keep).sum())
        stamp = self.clock.time()
        wire = self._to_hub
        air = ~waiting  # not yet there: not in the airspace (as a drone on the ground says)
        for i, pj, vj, lj, rj, aj in zip(rows[keep].tolist(), p[keep].tolist(), v[keep].tolist(), late[keep].tolist(),
                                         self.revision[rows[keep]].tolist(), air[keep].tolist()):
            wire.append((stamp, i, m.Telemetry(time=stamp, position=pj, velocity=vj, schedule_offset=lj, revision=rj,
                                               in_air=aj)))
        self.sent["telemetry"] += int(rows.size)

    # ---------------------------------------------------------------- one step, before each tick
    async def _register_due(self, fb: FlightBatch, t: float) -> None:
        """Drones that file their plan by plan clock ``t`` s (REGISTER_LEAD s before it starts, or
        once they appear)."""
        due = np.flatnonzero((self.state == 0) & ((fb.phase != WAITING) | (fb.k_hold <= fb.k)
                                                 | (fb.t0 - REGISTER_LEAD <= t)))
        for i in due.tolist():
            await self._register(fb, i)
        if self.next_cycle is None and due.size:
            self.next_cycle = self.clock.time()

    async def _cycle(self) -> None:
        w0 = time.perf_counter()
        res = await self.hub.cycle()
        self.cycle_wall.append(time.perf_counter() - w0)
        self.cycle_compute.append(res.duration)
        self.next_cycle += self.config.tau

    async def _preroll(self, fb: FlightBatch) -> None:
        """Before the first flight tick: the plans filed, the hub's cycles every tau on them, the
        drones waiting (not yet in the air) reporting and taking the revisions as they come."""
        end = EPOCH + fb.t
        period = self.config.telemetry_period
        t = self.clock.time()
        while t < end - 1e-9:
            self.clock.set(t)
            await self._register_due(fb, t - EPOCH)
            self._deliver_to_hub()
            self._telemetry(fb, t - EPOCH)
            self._deliver_to_hub()
            if self.next_cycle is not None and t >= self.next_cycle - 1e-9:
                await self._cycle()
            self._deliver_to_drones(fb)
            t = min(t + period, end)

    async def step(self, fb: FlightBatch) -> None:
        """Everything the protocol does at the plan clock's next tick ``fb.t``: time, registrations,
        deliveries, telemetry, the hub's cycle when due, link closes."""
        t = fb.t
        if not self._started:
            self._started = True
            await self._preroll(fb)
        self.clock.set(EPOCH + t)
        await self._register_due(fb, t)
        for i in np.flatnonzero((self.state == 1) & (fb.phase == DONE)).tolist():
            self._close(i)  # landed: the link closes
        up = self.state == 1
        span = fb.t_end - fb.t0
        gone = up & (((fb.phase != WAITING) & self.drops & (t >= fb.t0 + self.drop_fraction * span))
                     | (t >= self.drop_time))
        for i in np.flatnonzero(gone).tolist():
            self._close(i, dropped=True)
        if self.offplan.any() or np.isfinite(self.leave_time).any():
            self._leave_plans(fb, t)
        self._deliver_to_hub()
        if self._telemetry_every is None:
            self._telemetry_every = max(1, int(round(self.config.telemetry_period / fb.period)))
        if fb.k % self._telemetry_every == 0:
            self._telemetry(fb, t)
            self._deliver_to_hub()  # zero latency: the sample is there for a cycle at this instant
        if self.next_cycle is not None and self.clock.time() >= self.next_cycle - 1e-9:
            await self._cycle()
        self._deliver_to_drones(fb)
        self._wait_for_slots(fb, t)

    def _wait_for_slots(self, fb: FlightBatch, t: float) -> None:
        """Drones entering in flight that are ready more than SLOT_TOLERANCE s after their plan's
        start do not take off on their own: they wait on the ground for the new take-off slot the
        hub sends (a revision whose plan starts later); one the hub never re-slots (its link gone)
        never takes off."""
        if fb.entry != "inflight":
            return
        wait = (self.state != 0) & (fb.phase == WAITING) & (fb.k_fly <= fb.k) & (t - fb.t0 > SLOT_TOLERANCE)
        if not wait.any():
            return
        fb.k_fly[wait] = fb.k + 1
        fb.k_hold[wait] = fb.k + 1
        self.slot_wait[wait] += fb.period
        stuck = wait & (fb.k >= fb.k_last)
        self.no_slot |= stuck
        fb.cancel(np.flatnonzero(stuck))

    def report(self) -> dict[str, Any]:
        """Revisions, refusals, messages and the hub's cycle times."""
        hub = self.hub
        wall = np.array(self.cycle_wall)
        compute = np.array(self.cycle_compute)
        q = lambda a, p: float(np.percentile(a, p)) if a.size else None  # noqa: E731
        issued = self.revisions_sent
        return {
            "hub": {
                "cycles": len(self.cycle_wall),
                "cycle_wall_s": {"p50": q(wall, 50), "p99": q(wall, 99), "max": float(wall.max()) if wall.size else None},
                "cycle_compute_s": {"p50": q(compute, 50), "max": float(compute.max()) if compute.size else None},
                "revisions_issued": int(issued.sum()),
                "revisions_per_drone": {"mean": float(issued.mean()) if issued.size else 0.0,
                                        "max": int(issued.max()) if issued.size else 0},
                "drones_revised": int((issued > 0).sum()),
                "refused": self.refused,
                "bad_messages": hub.bad_messages,
                "conflicts_recorded": hub.conflicts.next_id - 1,
                "takeoff_slots": {"drones_waited": int((self.slot_wait > 0).sum()),
                                  "wait_s": _spread(self.slot_wait[self.slot_wait > 0]),
                                  "never_took_off": int(self.no_slot.sum())},
            },
            "link": {
                "latency_s": self.faults.latency,
                "telemetry_sent": self.sent["telemetry"],
                "telemetry_lost": self.lost["telemetry"],
                "telemetry_received": hub.telemetry_received,
                "acks_sent": self.sent["acks"],
                "links_dropped": self.lost["dropped_links"],
                "drones_ignoring_revisions": int(self.ignores.sum()),
                "revisions_ignored": int(self.revisions_received[self.ignores].sum()),
                "drones_off_plan": int(np.isfinite(self.left_plan_at).sum()),
                "reaction_s": _spread(np.array(self.reaction_times())),
            },
        }


def _spread(a: np.ndarray) -> dict[str, Any]:
    """n, p50, max of some durations (s)."""
    if not a.size:
        return {"n": 0, "p50": None, "max": None}
    return {"n": int(a.size), "p50": float(np.median(a)), "max": float(a.max())}
