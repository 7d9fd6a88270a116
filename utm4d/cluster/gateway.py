"""The gateway role (``utm4d serve --bus nats://... --role gateway``): drone links and read views.

It is the single hub's drone side unchanged (``/ws/drone``, :mod:`utm4d.hub.link`: tokens, the
authority's ranks, bad input, rate limits) and its read API and live page (:mod:`utm4d.hub.api`),
over the shared state instead of its own memory:

- a registration is answered ``accepted`` only once its plan record is in JetStream (written with
  a compare-and-set, revision = max(the drone's, the cluster's)); NATS unreachable: the link is
  closed with 1013 (try again) and the drone's client retries, it never takes off uncleared;
- telemetry is checked as by the hub, then published on the subject of the tile the drone is in;
- revisions reach the drone from the plan records the monitors commit (the gateway watches them):
  only to the registration they were computed for;
- acks and the link's end go to the drone's ``link.<id>`` record.

Stateless: all it keeps is rebuilt from JetStream, so a drone may reconnect to any gateway.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import secrets
import time
from typing import Any


from .. import messages as m
from ..hub.auth import Grant, TokenStore
from ..hub.state import Drone
from ..plans import Plan
from .bus import DRONES, EVENTS, STATS, VIEW, Bus, ClusterConfig, cancel_all, LinkRecord, PlanRecord, dumps, key_of, loads, tel_subject
from .shared import HISTORY_KEPT, ClusterMember, RemoteLink, sample_of
from .tiles import tile_of

log = logging.getLogger("utm4d.cluster")

VIEW_PERIOD = 1.0  # s between the samples a gateway shares with the others' read views
REGISTRATION_COMMIT_TIMEOUT = 15.0  # s for the plan record to be in JetStream before the drone is asked to retry
TEL_QUEUE = 200_000  # samples queued for NATS at most (beyond: dropped and counted)


class Gateway(ClusterMember):
    role = "gateway"

    def __init__(self, cluster: ClusterConfig, tokens: TokenStore, bus: Bus, member: str, port: int | None = None):
        super().__init__(cluster, bus, member, tokens, info={"port": port})
        self.drones = self.known  # the read API and the live view see the whole cluster
        self._declared: dict[str, int] = {}  # drone id -> revision it registered with
        self._tel: asyncio.Queue[tuple[str, bytes]] = asyncio.Queue(TEL_QUEUE)
        self._jobs: asyncio.Queue[Any] = asyncio.Queue()
        self.telemetry_published = 0
        self.telemetry_dropped = 0
        self.revisions_delivered = 0
        self.monitor_stats: dict[str, dict[str, Any]] = {}

    # -- lifecycle ---------------------------------------------------------------------------------

    @contextlib.asynccontextmanager
    async def running(self):
        await self.bus.setup(self.cluster)
        await self.leases.check_unique()
        await self.leases.heartbeat()
        tasks = [
            asyncio.create_task(self.leases.run(), name="gateway-leases"),
            asyncio.create_task(self.bus.maintain(), name="gateway-bus"),
            asyncio.create_task(self.run_mirrors(), name="gateway-mirrors"),
            asyncio.create_task(self._publisher(), name="gateway-telemetry"),
            asyncio.create_task(self._writer(), name="gateway-writer"),
            asyncio.create_task(self._view_feed(), name="gateway-view-feed"),
            asyncio.create_task(self._follow(), name="gateway-follow"),
            asyncio.create_task(self.live.run(), name="gateway-live-view"),
        ]
        try:
            await asyncio.wait_for(self.mirror_ready.wait(), 30)
            await self._adopt_orphans()
            log.info("gateway %s on NATS %s: %d drones in the shared state", self.member, self.bus.url, len(self.known))
            yield self
        finally:
            for d in list(self.known.values()):  # links we hold end with us
                if d.conn is not None and not isinstance(d.conn, RemoteLink):
                    self.detach(d.conn)
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._drain(), 3)
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self.leases.leave(), 3)
            await cancel_all(tasks, f"gateway {self.member}")

    async def _drain(self) -> None:
        while not self._jobs.empty() or not self._tel.empty():
            await asyncio.sleep(0.02)
        await self.bus.nc.flush(timeout=2)

    async def _adopt_orphans(self) -> None:
        """Links a previous run of this gateway id left marked connected are gone: say so."""
        for drone_id, (rec, _) in list(self.link_records.items()):
            if rec.gateway == self.member and rec.connected:
                self._jobs.put_nowait(("end", drone_id, rec.registration, None))

    # -- registration ----------------------------------------------------------------------------

    def admit(self, msg: m.Register, plan: Plan) -> Grant | str:
        g = super().admit(msg, plan)
        if isinstance(g, Grant) and g.max_speed > self.cluster.max_speed:
            self.rejections += 1
            return (f"bad plan: max_speed: {g.max_speed:g} m/s is over this cluster's {self.cluster.max_speed:g} m/s "
                    f"(--cluster-max-speed: the monitors' halo is sized for it)")
        return g

    def register(self, msg: m.Register, plan: Plan, conn: Any, granted: Grant) -> Drone:
        d = super().register(msg, plan, conn, granted)
        d.registration = secrets.randbits(62) + 1  # unique cluster-wide (a counter is per process)
        self._declared[d.id] = int(msg.revision)
        return d

    async def confirm_registration(self, d: Drone) -> bool:
        """Write the plan record (compare-and-set) and the link record; True once JetStream has them."""
        try:
            await asyncio.wait_for(self._commit_registration(d), REGISTRATION_COMMIT_TIMEOUT)
            return True
        except Exception as e:  # noqa: BLE001 - NATS down or slow: the drone retries, uncleared
            log.warning("gateway %s: registration of %s not recorded in the shared state (%s: %s); "
                        "the drone is asked to retry", self.member, d.id, type(e).__name__, e)
            if self.known.get(d.id) is d:
                d.conn = None
            self.unjournalled["registrations"] += 1
            return False

    async def _commit_registration(self, d: Drone) -> None:
        if d.origin is not None and self.origin is None:
            got = await self.bus.origin(d.origin.model_dump())
            if got is not None:
                self._set_origin(got)
                d.hub_waypoints = self._to_hub(d, d.waypoints)
        key = f"plan.{key_of(d.id)}"
        for _ in range(20):
            got = await self.bus.get(DRONES, key)
            base = PlanRecord.from_json(got[0]) if got else None
            revision = max(self._declared.get(d.id, 0), base.revision if base else 0)
            rec = PlanRecord(
                id=d.id, priority=d.priority, max_speed=d.max_speed, origin=d.origin.model_dump() if d.origin else None,
                epoch=d.epoch, waypoints=d.waypoints.tolist(), revision=revision, registration=d.registration,
                registered_at=d.registered_at, declared=d.declared, overridden=d.overridden,
                history=(base.history if base else [])[-HISTORY_KEPT:], px4_limits=dict(d.px4_limits),
            )
            rev = await self.bus.cas(DRONES, key, rec.to_json(), got[1] if got else None)
            if rev is not None:
                break
        else:
            raise RuntimeError("plan record kept changing")
        d.revision = revision
        self.plans[d.id] = (rec, rev)
        link = LinkRecord(d.id, d.registration, self.member, True, time.time())
        lrev = await self.bus.put(DRONES, f"link.{key_of(d.id)}", link.to_json())
        self.link_records[d.id] = (link, lrev)

    def on_registration(self, d: Drone, old: Drone | None) -> None:
        """A registration from the shared state: ours (already in place) or elsewhere (the drone
        moved to another gateway: close our link to it)."""
        if old is not None and old.conn is not None and not isinstance(old.conn, RemoteLink):
            if old.registration != d.registration:
                log.warning("drone %s registered again elsewhere: closing its link here (%s)", d.id, old.conn.peer)
                old.conn.closed.set()
        gw = self.link_alive(d.id)
        d.conn = RemoteLink(gw, d.id) if gw is not None and gw != self.member else d.conn

    def _apply_plan(self, rec: PlanRecord) -> None:
        d = self.known.get(rec.id)
        if d is not None and d.registration == rec.registration and d.conn is not None \
                and not isinstance(d.conn, RemoteLink):
            # our own drone: the record is ours (registration) or a monitor's revision
            if rec.revision > d.revision and rec.source == "revision":
                self.reset_plan(d, rec)
            return
        super()._apply_plan(rec)

    def on_revision(self, d: Drone, rec: PlanRecord) -> None:
        if d.conn is None or isinstance(d.conn, RemoteLink) or rec.reason is None:
            return
        msg = m.PlanRevision(id=d.id, revision=rec.revision, waypoints=rec.waypoints,
                             reason=m.RevisionReason(**rec.reason), issued_at=rec.issued_at or time.time())
        if d.conn.send(msg):
            self.revisions_delivered += 1
            log.info("revision %d delivered to %s", rec.revision, d.id)

    def on_link(self, d: Drone, rec: LinkRecord) -> None:
        if d.conn is not None and not isinstance(d.conn, RemoteLink):
            return  # our link: we are the writer
        d.conn = RemoteLink(rec.gateway, d.id) if rec.connected and rec.gateway != self.member else None

    # -- link events -----------------------------------------------------------------------------------

    def telemetry(self, d: Drone, msg: m.Telemetry) -> m.Error | None:
        err = super().telemetry(d, msg)
        if err is None and d.sample is not None:
            s = d.sample
            tile = tile_of(float(s.position[0]), float(s.position[1]), self.cluster.tile_size)
            body = dumps([d.id, msg.time, *map(float, s.position), *msg.velocity, float(msg.schedule_offset),
                          int(msg.revision), bool(msg.in_air)])
            try:
                self._tel.put_nowait((tel_subject(tile, d.id), body))
            except asyncio.QueueFull:
                self.telemetry_dropped += 1
        return err

    def ack(self, d: Drone, msg: m.Ack) -> m.Error | None:
        err = super().ack(d, msg)
        if err is None:
            rec = next(r for r in d.history if r.revision == msg.revision)
            self._jobs.put_nowait(("ack", d.id, d.registration, (msg.revision, rec.acked_at, bool(msg.accepted))))
        return err

    def detach(self, conn: Any) -> None:
        d = self.known.get(conn.drone_id or "")
        mine = d is not None and d.conn is conn
        super().detach(conn)
        if mine and d is not None:
            self._jobs.put_nowait(("end", d.id, d.registration, self.sample_list(d)))

    # -- tasks ---------------------------------------------------------------------------------------

    async def _publisher(self) -> None:
        nc = self.bus.nc
        while True:
            subject, body = await self._tel.get()
            try:
                await nc.publish(subject, body)
                self.telemetry_published += 1
            except Exception as e:  # noqa: BLE001 - NATS away: the sample is lost (the next one follows)
                self.telemetry_dropped += 1
                log.debug("telemetry not published: %s", e)

    async def _writer(self) -> None:
        """Link records (acks, link ends) in order, each a read-modify-compare-and-set."""
        while True:
            kind, drone_id, registration, arg = await self._jobs.get()
            for attempt in range(50):
                try:
                    if await self._write_link(kind, drone_id, registration, arg):
                        break
                except Exception as e:  # noqa: BLE001 - NATS away: retry (bounded)
                    log.debug("link record of %s: %s", drone_id, e)
                    await asyncio.sleep(min(0.1 * 2 ** attempt, 2.0))
            else:
                log.warning("gateway %s: link record of %s (%s) not written", self.member, drone_id, kind)

    async def _write_link(self, kind: str, drone_id: str, registration: int, arg: Any) -> bool:
        key = f"link.{key_of(drone_id)}"
        got = await self.bus.get(DRONES, key)
        if got is None:
            return True
        rec = LinkRecord.from_json(got[0])
        if rec.registration != registration:
            return True  # the drone registered again since: that link's record is not ours to change
        if kind == "ack":
            rev, at, ok = arg
            rec.acks[str(rev)] = [at, ok]
            if len(rec.acks) > HISTORY_KEPT:
                for k in sorted(rec.acks, key=int)[:-HISTORY_KEPT]:
                    del rec.acks[k]
        else:
            if rec.gateway != self.member:
                return True
            rec.connected, rec.left_at, rec.last = False, time.time(), arg if arg is not None else rec.last
        new = await self.bus.cas(DRONES, key, rec.to_json(), got[1])
        if new is not None:
            self.link_records[drone_id] = (rec, new)
        return new is not None

    async def _view_feed(self) -> None:
        """Share our drones' latest samples with the other gateways' read views, and take theirs."""
        async def on_view(msg: Any) -> None:
            if msg.subject == f"{VIEW}.{self.member}":
                return
            for row in loads(msg.data):
                drone_id, count, s = row[0], row[1], row[2:]
                d = self.known.get(drone_id)
                if d is None or (d.conn is not None and not isinstance(d.conn, RemoteLink)):
                    continue
                t = s[0] - self.t_ref
                if d.sample is None or t > d.sample.time:
                    d.sample = sample_of(s, self.t_ref)
                    d.flown = d.flown or d.sample.in_air
                    d.telemetry_count = int(count)

        sub = await self.bus.nc.subscribe(f"{VIEW}.>", cb=on_view)
        try:
            while True:
                await asyncio.sleep(VIEW_PERIOD)
                rows = [[d.id, d.telemetry_count, *self.sample_list(d)] for d in self.known.values()
                        if d.sample is not None and d.conn is not None and not isinstance(d.conn, RemoteLink)]
                if rows:
                    with contextlib.suppress(Exception):
                        await self.bus.nc.publish(f"{VIEW}.{self.member}", dumps(rows))
        finally:
            with contextlib.suppress(Exception):
                await sub.unsubscribe()

    async def _follow(self) -> None:
        """The monitors' drone status events and cycle statistics, for the read API."""
        from nats.js import api

        def on_stats(msg: Any) -> None:
            st = loads(msg.data)
            self.monitor_stats[st["member"]] = st
            self.cycles = sum(int(v.get("cycles", 0)) for v in self.monitor_stats.values())
            self.last_cycle = {k: st.get(k) for k in ("time", "duration_s", "waypoints", "conflicting_pairs",
                                                      "revisions", "late", "member")}

        async def on_stats_msg(msg: Any) -> None:
            on_stats(msg)

        async def on_event(msg: Any) -> None:
            ev = loads(msg.data)
            d = self.known.get(ev.get("drone", ""))
            kind = ev.get("kind")
            if d is not None:
                if kind == "lost":
                    d.lost = True
                elif kind == "reconnected":
                    d.lost = False
                elif kind == "non_conforming":
                    d.conforming = False
                elif kind == "conforming":
                    d.conforming, d.deviation = True, None
            self.events.append(ev)

        stats = await self.bus.nc.subscribe(f"{STATS}.>", cb=on_stats_msg)
        events = None
        try:
            while True:  # (again after each reconnect: a restarted NATS lost the consumer)
                while events is None:
                    try:
                        events = await self.bus.js.subscribe(f"{EVENTS}.>", cb=on_event, ordered_consumer=True,
                                                             deliver_policy=api.DeliverPolicy.NEW)
                    except Exception as e:  # noqa: BLE001 - stream not ready yet / NATS away
                        log.debug("events: %s", e)
                        await asyncio.sleep(0.5)
                await self.bus.next_reconnect()
                with contextlib.suppress(Exception):
                    await events.unsubscribe()
                events = None
        finally:
            for s in (stats, events):
                if s is not None:
                    with contextlib.suppress(Exception):
                        await s.unsubscribe()

    # -- read views ------------------------------------------------------------------------------

    def health(self) -> dict[str, Any]:
        h = super().health()
        view = self.cluster_view()
        monitors = [mb for mb in view["members"] if mb["role"] == "monitor" and mb["alive"]]
        degraded = list(h["degraded"])
        if not self.bus.connected:
            degraded.append(f"bus: not connected to NATS {self.bus.url} (registrations wait; revisions resume on reconnect)")
        if not monitors:
            degraded.append("monitoring: no live monitor in the cluster")
        if view["tiles_without_live_owner"]:
            degraded.append(f"monitoring: {len(view['tiles_without_live_owner'])} claimed tile(s) without a live owner")
        h.update(status="degraded" if degraded else "ok", degraded=degraded, cluster=view)
        return h

    async def stats(self, since: float | None = None) -> dict[str, Any]:
        st = await super().stats(since)
        local = [d for d in self.known.values() if d.conn is not None and not isinstance(d.conn, RemoteLink)]
        st["connected"] = len(local)
        st["cluster"] = {
            **self.cluster_view(),
            "gateway": {"links": len(local), "telemetry_published": self.telemetry_published,
                        "telemetry_dropped": self.telemetry_dropped, "revisions_delivered": self.revisions_delivered},
            "monitors": self.monitor_stats,
        }
        return st
