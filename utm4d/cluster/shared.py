"""What a gateway and a monitor have in common: a :class:`~utm4d.hub.Hub` whose drones mirror the
shared state (the drones bucket: ``plan.<id>`` and ``link.<id>``; the conflicts bucket; the cluster
origin), built from the same records the same way, so both roles and the single hub share every
rule of :mod:`utm4d.hub` (registration, revisions, status, cycle) instead of re-implementing it.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Any

import numpy as np

from ..hub import Hub
from ..hub.auth import TokenStore
from ..hub.state import ConflictRecord, Drone, RevisionRecord, Sample
from ..plans import Origin
from .bus import CONFLICTS, DRONES, META, Bus, ClusterConfig, LinkRecord, PlanRecord, id_of
from .leases import Leases

log = logging.getLogger("utm4d.cluster")

HISTORY_KEPT = 32  # revisions listed per plan record


def sample_of(row: list, t_ref: float) -> Sample:
    """A sample from its shared row [UNIX time, x, y, z, vx, vy, vz, schedule_offset, revision,
    in_air] (hub frame m, m/s, s); ``t_ref`` the UNIX time of hub t = 0. A row of nine (a member
    from before in_air was shared) is in the air, as telemetry without in_air is."""
    return Sample(float(row[0]) - t_ref, np.array(row[1:4], dtype=float), np.array(row[4:7], dtype=float),
                  float(row[7]), int(row[8]), bool(row[9]) if len(row) > 9 else True)


class RemoteLink:
    """Stands for a drone link held by another process (a gateway): the drone can hear revisions,
    which reach it through the shared state (its gateway watches the plan records)."""

    def __init__(self, gateway: str, drone_id: str):
        self.peer = f"gateway {gateway}"
        self.gateway = gateway
        self.drone_id = drone_id
        self.closed = asyncio.Event()

    def send(self, msg: Any) -> bool:  # the revision is in the shared state already
        return True


def conflict_from(d: dict[str, Any]) -> ConflictRecord:
    res = d.get("resolution") or {}
    a, b = d["drones"]
    return ConflictRecord(int(d["id"]), a, b, float(d["detected"]), float(d["updated"]), float(d["time"]),
                          float(d["distance"]), d["status"], list(res.get("revisions", [])), int(d.get("cycles", 1)),
                          continuous=res.get("between_waypoints"))


class ClusterMember(Hub):
    """A Hub over the shared state: ``known`` mirrors every drone of the cluster."""

    role = "member"

    def __init__(self, cluster: ClusterConfig, bus: Bus, member: str, tokens: TokenStore | None = None,
                 info: dict[str, Any] | None = None):
        super().__init__(cluster.hub, tokens or TokenStore(tokens={}), journal=None)
        self.cluster = cluster
        self.bus = bus
        self.member = member
        self.leases = Leases(bus, member, self.role, cluster.lease_s, info)
        self.known: dict[str, Drone] = {}
        self.plans: dict[str, tuple[PlanRecord, int]] = {}  # id -> (record, KV revision)
        self.link_records: dict[str, tuple[LinkRecord, int]] = {}
        self.mirror_ready = asyncio.Event()
        self._ready_parts = {"plans": asyncio.Event(), "conflicts": asyncio.Event()}

    # -- mirrors -------------------------------------------------------------------------------------

    async def run_mirrors(self) -> None:
        """Watch the shared state forever (cancel to stop): origin, drones, conflicts."""
        got = await self.bus.origin()
        if got is not None:
            self._set_origin(got)

        async def ready() -> None:
            await asyncio.gather(*(e.wait() for e in self._ready_parts.values()))
            self.mirror_ready.set()

        async with asyncio.TaskGroup() as tg:
            tg.create_task(self.bus.watch(META, "origin", lambda k, v, r: v and self._set_origin(v)))
            tg.create_task(self.bus.watch(DRONES, ">", self._on_drone_entry, self._ready_parts["plans"]))
            tg.create_task(self.bus.watch(CONFLICTS, ">", self._on_conflict_entry, self._ready_parts["conflicts"]))
            tg.create_task(ready())

    def _set_origin(self, value: dict[str, float]) -> None:
        origin = Origin(**value)
        if self.origin == origin:
            return
        self.origin = origin
        for d in self.known.values():  # the frame changed under them (only before any origin was known)
            d.hub_waypoints = self._to_hub(d, d.waypoints)

    def _on_conflict_entry(self, key: str, value: Any, revision: int) -> None:
        if value is not None:
            self.conflicts.upsert(conflict_from(value))

    def _on_drone_entry(self, key: str, value: Any, revision: int) -> None:
        kind, _, k = key.partition(".")
        drone_id = id_of(k)
        if kind == "plan":
            if value is None:
                self.plans.pop(drone_id, None)
                self._forget_known(drone_id)
                return
            known = self.plans.get(drone_id)
            if known is not None and known[1] >= revision:
                return
            rec = PlanRecord.from_json(value)
            self.plans[drone_id] = (rec, revision)
            self._apply_plan(rec)
        elif kind == "link":
            if value is None:
                self.link_records.pop(drone_id, None)
                return
            known_l = self.link_records.get(drone_id)
            if known_l is not None and known_l[1] >= revision:
                return
            rec_l = LinkRecord.from_json(value)
            self.link_records[drone_id] = (rec_l, revision)
            d = self.known.get(drone_id)
            if d is not None:
                self._apply_link(d, rec_l)

    def _forget_known(self, drone_id: str) -> None:
        d = self.known.pop(drone_id, None)
        if d is not None:
            self.forgotten += 1

    def drone_from(self, rec: PlanRecord, old: Drone | None = None) -> Drone:
        d = Drone(
            id=rec.id, priority=int(rec.priority), max_speed=float(rec.max_speed),
            origin=Origin(**rec.origin) if rec.origin else None, epoch=float(rec.epoch),
            waypoints=np.asarray(rec.waypoints, dtype=float), revision=int(rec.revision),
            registered_at=float(rec.registered_at), reason=rec.reason if rec.source == "revision" else None,
            registration=int(rec.registration), declared=dict(rec.declared), overridden=list(rec.overridden),
            px4_limits={str(k): float(v) for k, v in (rec.px4_limits or {}).items()},
        )
        d.hub_waypoints = self._to_hub(d, d.waypoints)
        d.history = [RevisionRecord(int(r), float(t)) for r, t in rec.history]
        if old is not None:  # the same drone registered again: its flight goes on
            d.sample, d.telemetry_count = old.sample, old.telemetry_count
        link = self.link_records.get(rec.id)
        if link is not None:
            self._apply_link(d, link[0])
        return d

    def _apply_plan(self, rec: PlanRecord) -> None:
        """A plan record changed: a new registration replaces the drone, a revision updates it."""
        d = self.known.get(rec.id)
        if d is None or d.registration != rec.registration:
            self.known[rec.id] = self.drone_from(rec, d)
            self.on_registration(self.known[rec.id], d)
            return
        if rec.revision == d.revision and np.array_equal(np.asarray(rec.waypoints, dtype=float), d.waypoints):
            return
        self.reset_plan(d, rec)

    def reset_plan(self, d: Drone, rec: PlanRecord) -> None:
        """Make ``d``'s plan the record's (after a revision, or to undo one that did not take)."""
        issued = rec.revision > d.revision and rec.source == "revision"
        wp = np.asarray(rec.waypoints, dtype=float)
        if issued:
            d.replaced = d.hub_waypoints
        d.revision, d.waypoints = int(rec.revision), wp
        d.hub_waypoints = self._to_hub(d, wp)
        d.reason = rec.reason if rec.source == "revision" else None
        have = {r.revision for r in d.history}
        for r, t in rec.history:
            if int(r) not in have:
                d.history.append(RevisionRecord(int(r), float(t), reason=rec.reason if int(r) == rec.revision else None))
        d.history = [r for r in d.history if r.revision <= d.revision]
        if issued:
            self.on_revision(d, rec)

    def _apply_link(self, d: Drone, rec: LinkRecord) -> None:
        if rec.registration != d.registration:
            return
        for r in d.history:
            a = rec.acks.get(str(r.revision))
            if a is not None and r.acked_at is None:
                r.acked_at, r.accepted = float(a[0]), bool(a[1])
        d.left_at = rec.left_at
        if rec.last is not None and (d.sample is None or rec.last[0] - self.t_ref > d.sample.time):
            d.sample = sample_of(rec.last, self.t_ref)
            d.flown = d.flown or d.sample.in_air
        self.on_link(d, rec)

    # -- hooks for the roles ------------------------------------------------------------------

    def on_registration(self, d: Drone, old: Drone | None) -> None:
        """A drone registered (anywhere in the cluster)."""

    def on_revision(self, d: Drone, rec: PlanRecord) -> None:
        """A revision of ``d`` was committed (by a monitor)."""

    def on_link(self, d: Drone, rec: LinkRecord) -> None:
        """The record of ``d``'s link changed."""

    # -- helpers -----------------------------------------------------------------------------------

    def link_alive(self, drone_id: str, now: float | None = None) -> str | None:
        """The gateway holding the drone's link, if that link is up and its gateway alive."""
        got = self.link_records.get(drone_id)
        d = self.known.get(drone_id)
        if got is None or d is None:
            return None
        rec = got[0]
        if rec.registration != d.registration or not rec.connected:
            return None
        return rec.gateway if self.leases.alive(rec.gateway, now) else None

    def sample_list(self, d: Drone) -> list[float] | None:
        s = d.sample
        if s is None:
            return None
        return [s.time + self.t_ref, *map(float, s.position), *map(float, s.velocity), float(s.schedule_offset),
                int(s.revision), bool(s.in_air)]

    def cluster_view(self) -> dict[str, Any]:
        now = time.time()
        members = []
        for k, v in sorted(self.leases.members.items()):
            members.append({"id": k, "role": v.get("role"), "alive": self.leases.alive(k, now),
                            "port": v.get("port"), "pid": v.get("pid"),
                            "tiles": sorted(t for t, (o, _) in self.leases.claims.items() if o == k)
                            if v.get("role") == "monitor" else None})
        unowned = sorted(t for t in self.leases.claims if self.leases.owner(t, now) is None)
        return {"member": self.member, "role": self.role, "bus": self.bus.url, "bus_connected": self.bus.connected,
                "members": members, "tiles_claimed": len(self.leases.claims), "tiles_without_live_owner": unowned,
                "tile_size": self.cluster.tile_size, "block": self.cluster.block}
