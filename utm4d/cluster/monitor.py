"""The monitor role (``utm4d serve --bus nats://... --role monitor``): tiles, and the hub's cycle on them.

A monitor claims tiles (:mod:`utm4d.cluster.leases`; each tile's preferred monitor by rendezvous
hashing of its block over the live monitors, :func:`utm4d.cluster.tiles.preferred_owner`), consumes
the telemetry of its tiles and of a halo of :func:`utm4d.cluster.tiles.halo_tiles` rings around
them (wide enough that every pair that can come within delta + margin inside the horizon has both
drones in view), and every tau, on a slot grid shared by all monitors (UNIX s = k tau), runs the
single hub's cycle (:meth:`utm4d.hub.Hub._run_cycle`: status, snapshot, :func:`utm4d.hub.cycle.
monitoring_cycle`, conflicts, revisions) on the drones in view, with three differences only:

- it **owns** the drones in its tiles (tile of the newest sample up to the slot instant, else of
  the plan): it revises those only, the others are frozen obstacles ranked so that each pair is
  decided by exactly one monitor (:func:`utm4d.cluster.tiles.effective_priority`, ``decides``);
- a revision is committed to the drone's plan record with a compare-and-set on the revision of
  the record the cycle computed from, and only if no revision of that drone was committed in the
  same slot: two monitors never revise one drone in one cycle, and a drone that registered again
  meanwhile gets nothing (the single hub's stale guard); the drone's gateway delivers it;
- conflicts, events and statistics go to JetStream / NATS (conflict ids from shared blocks).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import time
from typing import Any

import numpy as np
from nats.js import api
from pydantic import BaseModel

from ..hub.config import SPEED_SLACK
from ..hub.cycle import CycleResult
from ..hub.state import ConflictBook, ConflictRecord, Drone, Sample, percentiles
from ..plans import position_at
from .bus import CONFLICTS, DRONES, EVENTS, META, STATS, TEL_STREAM, Bus, BusError, ClusterConfig, cancel_all, dumps, key_of, loads, tile_subjects
from .shared import HISTORY_KEPT, ClusterMember, RemoteLink, sample_of
from .tiles import Tile, decider, dilate, effective_priority, halo_tiles, preferred_owner, reach, tile_of

log = logging.getLogger("utm4d.cluster")

ID_BLOCK = 1000  # conflict ids reserved at a time
GRACE = 0.1  # s after the slot instant before the cycle starts (samples of the slot in flight land)
UNHEARD = 2**62


class SharedConflictBook(ConflictBook):
    """The conflict book over the shared state: ids from blocks reserved in ``utm4d_meta``."""

    def __init__(self, keep: int):
        super().__init__(keep)
        self.free: list[int] = []

    def open(self, a: str, b: str, when: float, at: float, distance: float) -> ConflictRecord:
        if not self.free:
            raise BusError("no conflict id reserved")
        self.next_id = self.free.pop(0)
        return super().open(a, b, when, at, distance)


class Monitor(ClusterMember):
    role = "monitor"

    def __init__(self, cluster: ClusterConfig, bus: Bus, member: str):
        super().__init__(cluster, bus, member)
        self.conflicts = SharedConflictBook(cluster.hub.conflicts_kept)
        self.drones = {}  # the drones in view this cycle (set by _prepare)
        h = cluster.hub
        self.reach_m = reach(h.safety_distance, h.margin, cluster.max_speed * SPEED_SLACK, h.horizon, h.tau,
                             h.conformance_distance_m)
        self.halo = halo_tiles(self.reach_m, cluster.tile_size)
        self.slot = 0
        self._subs: dict[Tile, Any] = {}
        self._prev: dict[str, Sample] = {}  # the sample before the newest, per drone
        self._pending: dict[str, Sample] = {}  # samples of drones whose plan record is not here yet
        self._own: dict[str, tuple[bool, str | None]] = {}  # this cycle: drone -> (mine, its tile's owner)
        self._movable: dict[str, bool] = {}
        self._seq: dict[str, int] = {}  # this cycle: drone -> revision of the plan record computed from
        self._active: set[Tile] = set()
        self._active_at = 0.0
        self._unowned_since: dict[Tile, float] = {}
        self._idle_since: dict[Tile, float] = {}
        self._writes: asyncio.Queue[tuple[str, str, Any]] = asyncio.Queue()
        self.telemetry_in = 0
        self.takeovers: list[dict[str, Any]] = []  # tiles claimed from a dead monitor: when, which

    # -- lifecycle ---------------------------------------------------------------------------------

    @contextlib.asynccontextmanager
    async def running(self):
        await self.bus.setup(self.cluster)
        await self.leases.check_unique()
        await self.leases.heartbeat()
        tasks = [asyncio.create_task(self.leases.run(), name="monitor-leases"),
                 asyncio.create_task(self.bus.maintain(), name="monitor-bus"),
                 asyncio.create_task(self.run_mirrors(), name="monitor-mirrors"),
                 asyncio.create_task(self._writer(), name="monitor-writer")]
        try:
            await asyncio.wait_for(asyncio.gather(self.mirror_ready.wait(), self.leases.ready.wait()), 30)
            await self._reserve_ids()
            tasks.append(asyncio.create_task(self._tiles_loop(), name="monitor-tiles"))
            self._task = asyncio.create_task(self._monitor_loop(), name="monitor-cycles")
            log.info("monitor %s on NATS %s: tiles %g m, halo %d ring(s) (reach %.0f m), %d drones known",
                     self.member, self.bus.url, self.cluster.tile_size, self.halo, self.reach_m, len(self.known))
            yield self
        finally:
            # the cycles and the tile scans first (they change the subscriptions), the writer after its queue
            await cancel_all([self._task, self._cycle, *tasks[4:]], f"monitor {self.member}")
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._flush_writes(), 3)
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self.leases.leave(), 3)
            for sub in list(self._subs.values()):
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(sub.unsubscribe(), 1)
            await cancel_all(tasks, f"monitor {self.member}")

    async def _flush_writes(self) -> None:
        while not self._writes.empty():
            await asyncio.sleep(0.02)

    async def _reserve_ids(self) -> None:
        """Keep a block of conflict ids in hand (compare-and-set on ``utm4d_meta`` ``next_conflict``)."""
        while len(self.conflicts.free) < ID_BLOCK // 2:
            got = await self.bus.get(META, "next_conflict")
            start = int(got[0]) if got else max(self.conflicts.next_id, 1)
            if await self.bus.cas(META, "next_conflict", start + ID_BLOCK, got[1] if got else None) is not None:
                self.conflicts.free.extend(range(start, start + ID_BLOCK))

    # -- telemetry ---------------------------------------------------------------------------------

    async def _on_telemetry(self, msg: Any) -> None:
        row = loads(msg.data)
        now = time.time()
        drone_id, t = row[0], float(row[1]) - self.t_ref
        if now - row[1] < 5.0:  # live (not a replayed last sample): gateway receipt to here, s
            self.telemetry_latency.append(now - float(row[1]), now)
        s = sample_of(row[1:], self.t_ref)
        self.telemetry_in += 1
        d = self.known.get(drone_id)
        if d is None:
            p = self._pending.get(drone_id)
            if p is None or t > p.time:
                self._pending[drone_id] = s
            return
        if d.sample is None or t > d.sample.time:
            if d.sample is not None:
                self._prev[drone_id] = d.sample
            d.sample = s
            d.flown = d.flown or s.in_air
            d.telemetry_count += 1

    def on_registration(self, d: Drone, old: Drone | None) -> None:
        s = self._pending.pop(d.id, None)
        if s is not None and (d.sample is None or s.time > d.sample.time):
            d.sample = s
            d.flown = d.flown or s.in_air

    def _forget_known(self, drone_id: str) -> None:
        super()._forget_known(drone_id)
        self._prev.pop(drone_id, None)
        self._pending.pop(drone_id, None)

    # -- where each drone is ---------------------------------------------------------------------------

    def _position(self, d: Drone, cut: float) -> np.ndarray:
        """Hub-frame position (m) placing ``d`` in a tile at hub second ``cut``: the newest sample up to
        ``cut`` while fresh (the same sample on every monitor), else its plan shifted by its offset."""
        s = d.sample
        if s is not None and s.time > cut:
            s = self._prev.get(d.id) if self._prev.get(d.id) is not None and self._prev[d.id].time <= cut else None
        if s is not None and cut - s.time <= self.config.telemetry_stale:
            return s.position
        off = d.sample.schedule_offset if d.sample is not None else 0.0
        return position_at(d.hub_waypoints, np.array([cut - off]))[0]

    def _tile(self, d: Drone, cut: float) -> Tile:
        p = self._position(d, cut)
        return tile_of(float(p[0]), float(p[1]), self.cluster.tile_size)

    def _active_tiles(self, now_unix: float) -> set[Tile]:
        """Tiles with a drone whose plan is not over, and the ring around each (a drone about to cross
        finds its next tile owned)."""
        if now_unix - self._active_at > self.config.tau / 2:
            cut = now_unix - self.t_ref
            tiles = {self._tile(d, cut) for d in self.known.values() if d.plan_end() > now_unix - self.config.tau}
            self._active, self._active_at = dilate(tiles, 1), now_unix
        return self._active

    # -- tiles ---------------------------------------------------------------------------------------

    async def _tiles_loop(self) -> None:
        while True:
            try:
                await self._rebalance()
                await self._resubscribe()
            except Exception as e:  # noqa: BLE001 - NATS away: try again next round
                log.debug("monitor %s: tiles: %s: %s", self.member, type(e).__name__, e)
            await asyncio.sleep(self.cluster.lease_s / 5.0)

    async def _rebalance(self) -> None:
        now = time.time()
        lease = self.leases
        active = self._active_tiles(now)
        monitors = lease.live("monitor", now)
        block = self.cluster.block
        claims = []
        for tile in active:
            owner = lease.owner(tile, now)
            if owner is not None:
                self._unowned_since.pop(tile, None)
                continue
            since = self._unowned_since.setdefault(tile, now)
            pref = preferred_owner(tile, monitors, block)
            # the preferred monitor takes it; anyone does if it stayed unowned a whole lease
            if pref == self.member or now - since > lease.lease:
                claims.append(tile)
        if claims:
            before = {t: lease.claims.get(t) for t in claims}
            got = await asyncio.gather(*(lease.claim(t) for t in claims), return_exceptions=True)
            taken = [t for t, ok in zip(claims, got) if ok is True]
            dead = sorted({before[t][0] for t in taken if before[t] is not None and before[t][0] != self.member})
            if taken:
                for t in taken:
                    self._unowned_since.pop(t, None)
                if dead:
                    self.takeovers.append({"time": now, "tiles": sorted(taken), "from": dead})
                    log.warning("monitor %s: took over %d tile(s) %s from %s (heartbeat expired)", self.member,
                                len(taken), sorted(taken)[:8], ", ".join(dead))
                else:
                    log.info("monitor %s: claimed %d tile(s) %s", self.member, len(taken), sorted(taken)[:8])
        # hand over tiles another live monitor prefers (once it has been up a whole lease), and idle ones
        for tile in sorted(lease.mine(now)):
            pref = preferred_owner(tile, monitors, block)
            started = lease.members.get(pref or "", {}).get("started", now)
            idle = tile not in active
            if idle:
                self._idle_since.setdefault(tile, now)
            else:
                self._idle_since.pop(tile, None)
            if (pref is not None and pref != self.member and now - started > lease.lease) or \
                    (idle and now - self._idle_since[tile] > 2 * self.config.tau):
                if await lease.release(tile):
                    self._idle_since.pop(tile, None)
                    log.info("monitor %s: released tile %s (%s)", self.member, tile,
                             "idle" if idle else f"preferred by {pref}")

    async def _resubscribe(self) -> None:
        """Live telemetry of our tiles and their halo (one core NATS subscription per tile: interest
        only, no server state), and for each newly watched tile the last sample of every drone seen
        there (one short JetStream consumer for all of them: a takeover starts from the same data)."""
        want = dilate(self.leases.mine(), self.halo)
        for tile in [t for t in self._subs if t not in want]:
            sub = self._subs.pop(tile)
            with contextlib.suppress(Exception):
                await sub.unsubscribe()
        new = sorted(t for t in want if t not in self._subs)
        for tile in new:
            self._subs[tile] = await self.bus.nc.subscribe(tile_subjects(tile), cb=self._on_telemetry)
        if new:
            await self._replay([tile_subjects(t) for t in new])

    async def _replay(self, subjects: list[str]) -> None:
        for k in range(0, len(subjects), 500):
            part = subjects[k:k + 500]
            config = api.ConsumerConfig(filter_subjects=part, deliver_policy=api.DeliverPolicy.LAST_PER_SUBJECT,
                                        ack_policy=api.AckPolicy.NONE, inactive_threshold=30.0, mem_storage=True)
            sub = await self.bus.js.pull_subscribe(part[0], stream=TEL_STREAM, config=config)
            try:
                info = await sub.consumer_info()
                left = int(info.num_pending)
                while left > 0:
                    try:
                        msgs = await sub.fetch(min(left, 1000), timeout=2)
                    except Exception:  # noqa: BLE001 - nothing more in time
                        break
                    for msg in msgs:
                        await self._on_telemetry(msg)
                    left -= len(msgs)
            finally:
                with contextlib.suppress(Exception):
                    await sub.unsubscribe()
                with contextlib.suppress(Exception):
                    await self.bus.js.delete_consumer(TEL_STREAM, sub._consumer)

    # -- the cycle ----------------------------------------------------------------------------------

    async def _monitor_loop(self) -> None:
        """Cycles on the shared slot grid (UNIX s = k tau + GRACE); one late or overrunning is counted."""
        tau = self.config.tau
        grace = min(GRACE, tau / 20.0)
        last = 0
        while True:
            k = max(math.floor((time.time() - grace) / tau) + 1, last + 1)
            await asyncio.sleep(max(k * tau + grace - time.time(), 0.0))
            self.slot = last = k
            start = time.time()
            lag = start - (k * tau + grace)
            self.cycle_lag.append(lag, start)
            res = None
            try:
                await self._reserve_ids()
                res = await self.cycle()
            except asyncio.CancelledError:
                raise
            except Exception:  # noqa: BLE001 - a failing cycle must not stop monitoring
                log.exception("monitor %s: cycle failed", self.member)
            end = time.time()
            self.cycle_wall.append(end - start, start)
            late = end - start > tau or lag > 0.1 * tau
            if late:
                self.cycles_late += 1
                log.warning("monitor %s: cycle %d late: started %.3f s after its slot, took %.3f s", self.member, k,
                            lag, end - start)
            self.last_cycle["late"] = f"started {lag:.3f} s after its slot, took {end - start:.3f} s" if late else None
            rec = {"member": self.member, "slot": k, "time": start, "lag_s": lag, "wall_s": end - start,
                   "duration_s": res.duration if res is not None else None, "cycles": self.cycles,
                   "cycles_late": self.cycles_late, "late": late,
                   "waypoints": res.n_points if res is not None else None,
                   "conflicting_pairs": len(res.events) if res is not None else None,
                   "revisions": self.last_cycle.get("revisions"), "timings_s": res.timings if res is not None else None,
                   "tiles": sorted(self.leases.mine()), "in_view": len(self.drones),
                   "owned": sum(1 for v in self._own.values() if v[0]), "telemetry_in": self.telemetry_in,
                   "telemetry_latency_s": percentiles(self.telemetry_latency.values(start - tau)),
                   "takeovers": self.takeovers[-5:]}
            self.recent_cycles.append(rec)
            with contextlib.suppress(Exception):
                await self.bus.nc.publish(f"{STATS}.{self.member}", dumps(rec))

    def _prepare(self) -> None:
        """The drones in view this slot and which of them are ours (see the module docstring)."""
        now_unix = time.time()
        cut = self.slot * self.config.tau - self.t_ref if self.slot else now_unix - self.t_ref
        mine = self.leases.mine(now_unix)
        area = dilate(mine, self.halo)
        view: dict[str, Drone] = {}
        self._own, self._seq = {}, {}
        for drone_id, d in self.known.items():
            tile = self._tile(d, cut)
            if tile not in area:
                continue
            view[drone_id] = d
            self._own[drone_id] = (tile in mine, self.leases.owner(tile, now_unix))
            self._seq[drone_id] = self.plans[drone_id][1] if drone_id in self.plans else 0
            gw = self.link_alive(drone_id, now_unix)
            d.conn = RemoteLink(gw, drone_id) if gw is not None else None
        self.drones = view

    async def _run_cycle(self) -> CycleResult:
        self._prepare()
        return await super()._run_cycle()

    def _ownership(self, d: Drone, movable: bool) -> tuple[bool, int | None]:
        owned, owner = self._own.get(d.id, (False, None))
        self._movable[d.id] = movable
        rank, _ = effective_priority(d.priority, movable, owned, owner, self.member, UNHEARD)
        return owned, rank

    async def _commit_revisions(self, outbox: list[tuple[Any, BaseModel]]) -> tuple[list[tuple[Any, BaseModel]], bool]:
        """Commit each revision to its plan record (compare-and-set); send (i.e. keep) those that took."""
        results = await asyncio.gather(*(self._commit_one(msg) for _, msg in outbox), return_exceptions=True)
        kept = []
        for (conn, msg), ok in zip(outbox, results):
            if ok is True:
                kept.append((conn, msg))
                continue
            d = self.known.get(msg.id)  # type: ignore[attr-defined]
            got = self.plans.get(msg.id)  # type: ignore[attr-defined]
            if d is not None and got is not None:
                self.reset_plan(d, got[0])  # undo: the drone keeps the plan the shared state holds
            why = f"{type(ok).__name__}: {ok}" if isinstance(ok, BaseException) else "the plan changed meanwhile"
            log.info("monitor %s: revision %d for %s not committed (%s)", self.member, msg.revision, msg.id, why)  # type: ignore[attr-defined]
        return kept, True

    async def _commit_one(self, msg: Any) -> bool:
        got = self.plans.get(msg.id)
        if got is None:
            return False
        base, rev = got
        if rev != self._seq.get(msg.id) or (base.slot is not None and base.slot >= self.slot):
            return False
        rec = dataclasses.replace(
            base, revision=msg.revision, waypoints=[list(map(float, w)) for w in msg.waypoints], source="revision",
            reason=msg.reason.model_dump(), issued_at=msg.issued_at, slot=self.slot,
            history=(base.history + [[msg.revision, msg.issued_at]])[-HISTORY_KEPT:])
        new = await self.bus.cas(DRONES, f"plan.{key_of(msg.id)}", rec.to_json(), rev)
        if new is None:
            return False
        self.plans[msg.id] = (rec, new)
        return True

    def _closable_pairs(self, seen: set[tuple[str, str]]) -> list[tuple[str, str]]:
        """Open pairs this monitor decides (the same rule as the cycle), or whose drones it owns / no
        one knows any more (left, forgotten)."""
        out = []
        live = self.leases.live("monitor")
        for a, b in self.conflicts.open_pairs():
            if (a, b) in seen:
                continue
            da, db = self.drones.get(a), self.drones.get(b)
            if da is not None and db is not None:
                oa, ob = self._own[a], self._own[b]
                who = decider(da.priority, db.priority, self._movable.get(a, False), self._movable.get(b, False),
                              self.member if oa[0] else oa[1], self.member if ob[0] else ob[1], a, b)
                if who == self.member:
                    out.append((a, b))
            elif a not in self.known and b not in self.known:
                if live and live[0] == self.member:
                    out.append((a, b))
            elif (a not in self.known and self._own.get(b, (False,))[0]) or \
                    (b not in self.known and self._own.get(a, (False,))[0]):
                out.append((a, b))
        return out

    def _journal_conflict(self, rec: ConflictRecord) -> None:
        self._writes.put_nowait(("put", str(rec.id), rec.to_dict()))

    def _event(self, kind: str, d: Drone, **detail: Any) -> None:
        if not self._own.get(d.id, (False,))[0]:
            return  # another monitor's drone: its owner says it
        ev = {"time": time.time(), "drone": d.id, "kind": kind, "monitor": self.member, **detail}
        self.events.append(ev)
        self._writes.put_nowait(("event", kind, ev))
        log.warning("drone %s %s%s", d.id, kind.replace("_", "-"),
                    "".join(f", {k} {v:.2f}" if isinstance(v, float) else f", {k} {v}" for k, v in detail.items()))

    def _forget_departed(self, now_unix: float) -> None:
        """Our drones whose plan is over and link gone since ``retention`` s leave the shared state."""
        keep = self.config.retention
        for d in list(self.drones.values()):
            if self._own.get(d.id, (False,))[0] and d.conn is None and \
                    now_unix - max(d.plan_end(), d.left_at or 0.0) > keep:
                self._writes.put_nowait(("forget", d.id, None))
                log.info("drone %s forgotten (plan over and link gone for over %g s)", d.id, keep)

    async def _writer(self) -> None:
        while True:
            kind, key, value = await self._writes.get()
            for attempt in range(20):
                try:
                    if kind == "put":
                        await self.bus.put(CONFLICTS, key, value)
                    elif kind == "event":
                        await self.bus.js.publish(f"{EVENTS}.{key}", dumps(value))
                    elif kind == "forget":
                        await self.bus.delete(DRONES, f"link.{key_of(key)}")
                        await self.bus.delete(DRONES, f"plan.{key_of(key)}")
                    break
                except Exception as e:  # noqa: BLE001 - NATS away: retry, bounded
                    log.debug("monitor %s: %s %s: %s", self.member, kind, key, e)
                    await asyncio.sleep(min(0.1 * 2 ** attempt, 2.0))

    # -- views ----------------------------------------------------------------------------------------

    def health(self) -> dict[str, Any]:
        h = super().health()
        h["cluster"] = self.cluster_view()
        h["tiles"] = sorted(self.leases.mine())
        return h
