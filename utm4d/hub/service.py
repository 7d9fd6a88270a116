"""The hub (paper section 3, Fig. 4, ground segment): its state, the drone-link events, the monitoring loop.

Drones register their plan with their token (the authority, :mod:`utm4d.hub.auth`, decides their
rank) and stream telemetry. Every ``tau`` seconds the hub builds each drone's estimated 4D
trajectory inside the horizon, runs the grid monitoring and the deconfliction in a worker thread
(:mod:`utm4d.hub.cycle`), merges the revised waypoints into the plans of the drones that had to
move (the lower priority ones), journals them (one commit per cycle) and pushes numbered
``plan_revision`` messages to them. One cycle runs at a time.

Times inside the hub are "hub seconds": UNIX seconds minus the hub's start time ``t_ref`` (keeps the
grid arithmetic small). Positions inside are ENU metres in the hub frame (the origin of the first
plan that has one; :mod:`utm4d.hub.frames`).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import math
import time
from typing import Any

import numpy as np
from pydantic import BaseModel

from .. import messages as m
from ..clock import WALL, Clock
from ..monitoring import cell_size
from ..plans import Origin, Plan, PlanError, position_at, validate_waypoints
from .auth import Authority, Grant, TokenStore, grant
from .config import SLOT_LEAD, SLOT_TOLERANCE, HubConfig
from .cycle import CycleResult, DroneSnapshot, monitoring_cycle
from .frames import enu_to_frame
from .journal import Journal
from .liveview import EventBus, LiveView
from .state import ConflictBook, ConflictRecord, Drone, RevisionRecord, Ring, Sample, percentiles
from .zones import HubZones

log = logging.getLogger("utm4d.hub")

LATE_START = 0.1  # fraction of tau: a cycle starting later than this after its due time is late


class Hub:
    """The hub's state and monitoring loop. ``async with hub.running():`` owns the loop and journal."""

    def __init__(self, config: HubConfig, tokens: TokenStore, journal: Journal | None = None,
                 zones: HubZones | None = None, clock: Clock = WALL):
        self.config = config
        self.clock = clock  # every time the hub stamps, compares or waits on (utm4d.clock)
        self.zones = zones if zones is not None else HubZones()  # UAS geographical zones (hub.zones)
        self.in_zone: dict[str, list[str]] = {}  # drone -> active prohibited zones it was last reported in
        self.tokens = tokens
        self.journal = journal
        self.t_ref = self.clock.time()  # UNIX s; hub seconds are relative to this
        self.origin: Origin | None = None
        self.drones: dict[str, Drone] = {}
        self.conflicts = ConflictBook(config.conflicts_kept)
        self.cycles = 0
        self.last_cycle: dict[str, Any] = {}
        self.rejections = 0
        self.bad_messages = 0
        self.rate_limited = 0
        self.registrations = 0  # counter: each registration's epoch for the stale-revision guard
        self.forgotten = 0  # drones dropped from memory after the retention period
        self.unjournalled = {"registrations": 0, "revisions": 0}  # answered / sent before their commit
        self.cycles_late = 0  # started over LATE_START tau after their due time, or overran tau
        self._task: asyncio.Task[None] | None = None
        self._cycle: asyncio.Task[CycleResult] | None = None  # the cycle in flight (single flight)
        # drone status events (lost / reconnected / non_conforming / conforming), newest last
        self.events: collections.deque[dict[str, Any]] = collections.deque(maxlen=1000)
        # link and cycle statistics (bounded rings, s)
        self.telemetry_latency = Ring(100_000)
        self.cycle_durations = Ring(10_000)  # compute (worker thread)
        self.cycle_wall = Ring(10_000)  # the whole cycle: status, compute, apply, journal, send
        self.cycle_lag = Ring(10_000)  # start minus due time
        self.recent_cycles: collections.deque[dict[str, Any]] = collections.deque(maxlen=50)
        self.telemetry_received = 0
        # live traffic view (issue 7): frames for the page on /ws/view (utm4d.hub.liveview)
        self.view_bus = EventBus()
        self.live = LiveView(self)

    # -- lifecycle -----------------------------------------------------------------------------

    @contextlib.asynccontextmanager
    async def running(self):
        if self.journal is not None:
            await self.journal.open()
            try:
                self.restore(await asyncio.to_thread(self.journal.restore))
            except Exception as e:  # noqa: BLE001 - an unreadable journal: start empty, degraded
                log.error("journal %s: cannot restore from it (%s: %s); starting empty, drones re-register",
                          self.journal.path, type(e).__name__, e)
        self._task = asyncio.create_task(self._monitor_loop(), name="utm4d-monitor")
        view_task = asyncio.create_task(self.live.run(), name="utm4d-live-view")
        try:
            yield self
        finally:
            for task in (view_task, self._task, self._cycle):
                if task is not None:
                    task.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await task
            self._task = self._cycle = None
            if self.journal is not None:
                await self.journal.close()

    async def _monitor_loop(self) -> None:
        """A cycle every tau on a fixed schedule; one late or overrunning is counted and logged."""
        clock = self.clock
        tau = self.config.tau
        due = clock.monotonic()
        while True:
            start, start_unix = clock.monotonic(), clock.time()
            lag = start - due
            self.cycle_lag.append(lag, start_unix)
            res = None
            try:
                res = await self.cycle()
            except asyncio.CancelledError:
                raise
            except Exception:  # a bug in one cycle must not stop monitoring
                log.exception("monitoring cycle failed")
            end = clock.monotonic()
            self.cycle_wall.append(end - start, start_unix)
            self.recent_cycles.append({
                "time": start_unix, "lag_s": lag, "wall_s": end - start,
                "compute_s": res.duration if res is not None else None,
                "timings_s": res.timings if res is not None else None,
                "waypoints": res.n_points if res is not None else None,
                "conflicting_pairs": len(res.events) if res is not None else None,
                "revisions": self.last_cycle.get("revisions"),
            })
            due += tau
            late = end > due or lag > LATE_START * tau
            self.last_cycle["late"] = f"started {lag:.3f} s after its due time, took {end - start:.3f} s" if late else None
            if late:
                self.cycles_late += 1
                log.warning("monitoring cycle late: %s (tau %g s)", self.last_cycle["late"], tau)
            if end > due:
                due = end  # re-phase: never a burst of catch-up cycles
            await clock.sleep(max(due - clock.monotonic(), 0.0))

    def restore(self, state: dict[str, Any]) -> None:
        """Reload drones, plans, revision numbers, last telemetry and conflicts from the journal.

        Restored drones have no link: they count as lost (monitored on their last plan shifted by
        their last schedule offset, never revised) until they register again, which they do with
        back-off; revision numbers continue from the highest journalled one.
        """
        if not state["drones"]:
            return
        if self.origin is None and state["origin"] is not None:
            self.origin = Origin(**state["origin"])
        now = self.clock.time()
        for drone_id, r in state["drones"].items():
            p = r["plan"]
            reg = (r.get("registration") or {}).get("reason") or {}
            d = Drone(
                id=drone_id, priority=int(p["priority"]), max_speed=float(p["max_speed"]),
                origin=Origin(**p["origin"]) if p["origin"] else None, epoch=float(p["epoch"]),
                waypoints=np.asarray(p["waypoints"], dtype=float), revision=int(r["revision"]),
                registered_at=float(p["recorded"]), reason=p["reason"] if p["source"] == "revision" else None,
                lost=True, restored=True, left_at=now, declared=reg.get("declared") or {},
                overridden=reg.get("overridden") or [],
                px4_limits=dict((self.tokens.authority(drone_id) or Authority("")).px4 or {}),  # as the authority says now
            )
            d.hub_waypoints = self._to_hub(d, d.waypoints)
            d.history = [
                RevisionRecord(
                    int(v["revision"]), float(v["recorded"]), v["acked"],
                    None if v["acked"] is None else bool(1 if v["accepted"] is None else v["accepted"]), v["reason"],
                )
                for v in r["revisions"]
            ]
            t = r["telemetry"]
            if t is not None:
                pos = enu_to_frame(np.array([[t["x"], t["y"], t["z"]]]), d.origin, self.origin)[0]
                d.sample = Sample(float(t["time"]) - self.t_ref, pos, np.array([t["vx"], t["vy"], t["vz"]]),
                                  float(t["schedule_offset"]), int(t["revision"]))
            self.drones[drone_id] = d
        for c in state["conflicts"]:
            res = c["resolution"] or {}
            self.conflicts.restore(ConflictRecord(
                int(c["id"]), c["drone_a"], c["drone_b"], float(c["detected"]), float(c["updated"]),
                float(c["time"]), float(c["distance"]), c["status"], list(res.get("revisions", [])),
                int(res.get("cycles", 1)), continuous=res.get("between_waypoints"),
            ))
        self.conflicts.next_id = max(self.conflicts.next_id, int(state["next_conflict"]))
        log.info(
            "restored from the journal: %d drones (%s), %d conflicts; waiting for the drones to reconnect",
            len(state["drones"]), ", ".join(f"{k} r{v['revision']}" for k, v in state["drones"].items()),
            len(state["conflicts"]),
        )

    @property
    def _next_conflict(self) -> int:
        return self.conflicts.next_id

    def _event(self, kind: str, d: Drone, **detail: Any) -> None:
        """A drone status change: kept for /traffic and /conflicts, journalled and logged."""
        ev = {"time": self.clock.time(), "drone": d.id, "kind": kind, **detail}
        self.events.append(ev)
        if self.journal is not None:
            self.journal.record_event(ev["time"], d.id, kind, detail or None)
        log.warning("drone %s %s%s", d.id, kind.replace("_", "-"),
                    "".join(f", {k} {v:.2f}" if isinstance(v, float) else f", {k} {v}" for k, v in detail.items()))

    # -- health and statistics -------------------------------------------------------------------

    def health(self) -> dict[str, Any]:
        """Liveness and what is degraded right now (the journal failing, cycles late)."""
        degraded = []
        journal = self.journal.status() if self.journal is not None else None
        if journal is not None and not journal["ok"]:
            degraded.append(f"journal: {journal['fault']} (since {journal['since'] and time.ctime(journal['since'])}; "
                            f"{journal['rows_pending']} rows held, {journal['rows_lost']} lost; the hub monitors and "
                            f"sends revisions unjournalled)")
        if self.last_cycle.get("late"):
            degraded.append(f"monitoring: the last cycle was late ({self.last_cycle['late']})")
        return {"ok": True, "status": "degraded" if degraded else "ok", "degraded": degraded,
                "drones": len(self.drones), "cycles": self.cycles, "journal": journal}

    async def stats(self, since: float | None = None) -> dict[str, Any]:
        """Link and monitoring figures: telemetry latency (hub receipt - sample time), cycle times,
        counts; percentiles over the samples since ``since`` (UNIX s; default: all kept), computed
        in a worker thread (off the event loop)."""
        rings = {"cycle_s": self.cycle_durations, "cycle_wall_s": self.cycle_wall,
                 "cycle_start_lag_s": self.cycle_lag, "telemetry_latency_s": self.telemetry_latency}
        pct = await asyncio.to_thread(lambda: {k: percentiles(r.values(since)) for k, r in rings.items()})
        return {
            "time": self.clock.time(),
            "drones": len(self.drones),
            "connected": sum(d.conn is not None for d in self.drones.values()),
            "lost": sorted(d.id for d in self.drones.values() if d.lost),
            "non_conforming": sorted(d.id for d in self.drones.values() if not d.conforming),
            "cycles": self.cycles,
            "cycles_late": self.cycles_late,
            **pct,
            "telemetry_received": self.telemetry_received,
            "telemetry_per_drone": {d.id: d.telemetry_count for d in self.drones.values()},
            "bad_messages": self.bad_messages,
            "rejections": self.rejections,
            "rate_limited": self.rate_limited,
            "forgotten_drones": self.forgotten,
            "unjournalled": dict(self.unjournalled),
            "journal_errors": self.journal.errors if self.journal is not None else 0,
            "journal": self.journal.status() if self.journal is not None else None,
            "recent_cycles": list(self.recent_cycles)[-20:],
        }

    # -- frames and clocks ---------------------------------------------------------------------

    def now(self) -> float:
        """Hub seconds."""
        return self.clock.time() - self.t_ref

    def _to_hub(self, d: Drone, wp: np.ndarray) -> np.ndarray:
        out = np.empty_like(wp)
        out[:, :3] = enu_to_frame(wp[:, :3], d.origin, self.origin)
        out[:, 3] = wp[:, 3] + (d.epoch - self.t_ref)
        return out

    def _from_hub(self, d: Drone, wp: np.ndarray) -> np.ndarray:
        out = np.empty_like(wp)
        out[:, :3] = enu_to_frame(wp[:, :3], self.origin, d.origin)
        out[:, 3] = wp[:, 3] - (d.epoch - self.t_ref)
        return out

    # -- drone link events -----------------------------------------------------------------------

    def authenticate(self, msg: m.Register, peer: str) -> str | None:
        """None if the drone may register, else the reason for the rejection (never names the token)."""
        if not self.tokens.verify(msg.id, msg.token):
            self.rejections += 1
            why = "unknown drone id" if msg.id not in self.tokens else "bad token"
            log.warning("drone link %s: register as %r rejected: %s", peer, msg.id, why)
            return "unknown drone id or bad token"
        return None

    def admit(self, msg: m.Register, plan: Plan) -> Grant | str:
        """The rank the authority grants this plan (:func:`utm4d.hub.auth.grant`), or why it is refused
        (plan already over or absurdly far ahead, too fast for the authority or for ``--cell``)."""
        now = self.clock.time()
        start, end = msg.epoch + float(plan.waypoints[0, 3]), msg.epoch + float(plan.waypoints[-1, 3])
        if end < now - self.config.lost_after:
            return f"bad plan: waypoints[-1].t: plan ended {now - end:.0f} s ago"
        if start > now + self.config.max_plan_lead:
            return f"bad plan: waypoints[0].t: plan starts in {start - now:.0f} s (max {self.config.max_plan_lead:g} s)"
        wp = plan.waypoints
        plan_speed = float((np.linalg.norm(np.diff(wp[:, :3], axis=0), axis=1) / np.diff(wp[:, 3])).max())
        g = grant(self.tokens.authority(msg.id) or Authority(msg.token), int(plan.priority), float(plan.max_speed),
                  plan_speed, self.config.max_declared_priority)
        if isinstance(g, str):
            self.rejections += 1
            return g
        why = self._zone_refusal(plan, float(msg.epoch))
        if why is not None:
            self.rejections += 1
            return why
        speeds = [d.max_speed for d in self.drones.values() if d.id != plan.id] + [g.max_speed]
        try:
            cell_size(self.config.safety_distance + self.config.margin, self.config.tau, speeds, self.config.cell)
        except ValueError as e:
            return f"bad plan: max_speed {g.max_speed:g} m/s: {e}"
        return g

    def _zone_refusal(self, plan: Plan, epoch: float) -> str | None:
        """Why a plan cannot be flown for the zones: its first or last waypoint inside an active
        prohibited zone (never moved, so no revision can fix it). A plan that only crosses one is
        accepted and revised by the next cycle, before it gets there."""
        frame = self.origin or plan.origin
        index = self.zones.index(frame)
        if index is None:
            return None
        from ..zones import PROHIBITED, merge_events, zone_pieces

        wp = plan.waypoints.copy()
        wp[:, :3] = enu_to_frame(wp[:, :3], plan.origin, frame)
        real = index.select(index.restriction == PROHIBITED)
        ev = merge_events(zone_pieces(wp, np.zeros(wp.shape[0], dtype=np.int64), np.array([0, wp.shape[0]]),
                                      np.array([epoch]), real))
        for z, a, b in zip(ev.zone.tolist(), ev.t_enter.tolist(), ev.t_exit.tolist()):
            for i, t, what in ((0, a, "take-off"), (wp.shape[0] - 1, b, "landing")):
                if abs(t - wp[i, 3]) <= 1e-6:
                    return (f"bad plan: waypoints[{i}]: inside prohibited zone {real.zones[z].id} while it applies "
                            f"(a {what} point is never moved)")
        return None

    def register(self, msg: m.Register, plan: Plan, conn: Any, granted: Grant) -> Drone:
        """Adopt the drone's plan (the one it flies) at the granted rank. Revision numbers stay
        monotonic across reconnects."""
        now_unix = self.clock.time()
        old = self.drones.get(msg.id)
        if self.origin is None and plan.origin is not None:
            self.origin = plan.origin
        self.registrations += 1
        d = Drone(
            id=msg.id,
            priority=granted.priority,
            max_speed=granted.max_speed,
            origin=plan.origin,
            epoch=float(msg.epoch),
            waypoints=plan.waypoints,
            revision=max(msg.revision, old.revision if old else 0),
            registered_at=now_unix,
            conn=conn,
            history=old.history if old else [],
            registration=self.registrations,
            declared={"priority": int(plan.priority), "max_speed": float(plan.max_speed)},
            overridden=list(granted.overridden),
            px4_limits=dict(granted.px4),
        )
        d.hub_waypoints = self._to_hub(d, d.waypoints)
        if old is not None and (old.lost or old.restored):
            self._event("reconnected", d, revision=d.revision, was_restored=old.restored)
        if old is not None and old.conn is not None and old.conn is not conn:
            log.warning("drone %s registered again from %s: closing its previous link %s", d.id, conn.peer, old.conn.peer)
            old.conn.closed.set()
        self.drones[d.id] = d
        log.info(
            "drone %s registered from %s: priority %d, max_speed %g m/s, %d waypoints, t %.1f..%.1f s, revision %d%s",
            d.id, conn.peer, d.priority, d.max_speed, d.waypoints.shape[0], d.waypoints[0, 3], d.waypoints[-1, 3],
            msg.revision, "".join(f"; {o['field']} {o['declared']} -> {o['applied']} ({o['why']})" for o in d.overridden),
        )
        if self.journal is not None:
            self.journal.record_plan(
                d.id, msg.revision, d.epoch, d.priority, d.max_speed, d.waypoints.tolist(),
                d.origin.model_dump() if d.origin else None, "register",
                {"declared": d.declared, "overridden": d.overridden}, recorded=now_unix,
            )
        return d

    async def journal_commit(self, what: str) -> bool:
        """Write-ahead: wait (at most ``journal_wait``) for what was queued so far to be committed.
        False (counted, the caller goes on) when the journal is failing or slow."""
        if self.journal is None:
            return True
        ok = await self.journal.flush(timeout=self.config.journal_wait_s)
        if not ok:
            self.unjournalled[what] += 1
        return ok

    async def confirm_registration(self, d: Drone) -> bool:
        """Before ``accepted``: the registration is journalled (waited for at most ``journal_wait``;
        accepted unjournalled past it). False: not recorded where the monitoring sees it, the drone
        must retry (never for the single hub)."""
        await self.journal_commit("registrations")
        return True

    def detach(self, conn: Any) -> None:
        d = self.drones.get(conn.drone_id or "")
        if d is not None and d.conn is conn:
            d.conn = None
            d.left_at = self.clock.time()
            log.info("drone %s disconnected (%s)", d.id, conn.peer)

    def telemetry(self, d: Drone, msg: m.Telemetry) -> m.Error | None:
        """Take a sample; an :class:`m.Error` (sample dropped, state untouched) if it is not credible."""
        now_unix = self.clock.time()
        if abs(msg.time - now_unix) > self.config.max_clock_skew:
            return m.Error(code="schema", message=f"time: {msg.time - now_unix:+.1f} s from the hub clock "
                           f"(max {self.config.max_clock_skew:g} s)", ref="telemetry")
        if msg.revision > d.revision:
            return m.Error(code="state", message=f"revision: {msg.revision} was never issued to {d.id} "
                           f"(latest {d.revision})", ref="telemetry")
        vx, vy, vz = msg.velocity
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        if speed > max(3.0 * d.max_speed, d.max_speed + 10.0):
            return m.Error(code="schema", message=f"velocity: {speed:.1f} m/s absurd for max_speed "
                           f"{d.max_speed:g} m/s", ref="telemetry")
        t = msg.time - self.t_ref
        if d.sample is not None and t <= d.sample.time:
            # replayed or out of order: keep the newest
            return m.Error(code="state", message="time: not newer than the last sample (replayed or out of order)",
                           ref="telemetry")
        self.telemetry_latency.append(now_unix - msg.time, now_unix)
        self.telemetry_received += 1
        pos = np.array(msg.position, dtype=float)
        if d.origin is not None and self.origin is not None and d.origin != self.origin:
            pos = enu_to_frame(pos[None], d.origin, self.origin)[0]
        d.sample = Sample(t, pos, np.array(msg.velocity, dtype=float), float(msg.schedule_offset), msg.revision,
                          msg.in_air)
        d.telemetry_count += 1
        d.flown = d.flown or msg.in_air
        if self.journal is not None:
            self.journal.record_telemetry(d.id, msg.time, msg.position, msg.velocity, msg.schedule_offset, msg.revision)
        return None

    def ack(self, d: Drone, msg: m.Ack) -> m.Error | None:
        rec = next((r for r in d.history if r.revision == msg.revision), None)
        if rec is None:
            return m.Error(code="state", message=f"no revision {msg.revision} was sent to {d.id}", ref="ack")
        if rec.acked_at is not None:
            return m.Error(code="state", message=f"revision {msg.revision} already acked (replayed ack)", ref="ack")
        rec.acked_at = self.clock.time()
        rec.accepted = msg.accepted
        log.info(
            "drone %s %s revision %d%s", d.id, "acked" if msg.accepted else "refused", msg.revision,
            f": {msg.detail}" if msg.detail else "",
        )
        if self.journal is not None:
            self.journal.record_ack(d.id, msg.revision, rec.acked_at, msg.accepted)
        return None

    # -- monitoring ------------------------------------------------------------------------------

    def _update_status(self, now: float) -> None:
        """Mark drones lost (link gone or silent past ``lost_after``) and check conformance.

        Conformance: the last fresh sample against the plan shifted by the reported schedule offset;
        off by more than ``conformance_distance`` m, or ``|schedule_offset|`` above
        ``conformance_offset`` s, is non-conforming. A drone whose (shifted) plan is over is never lost.
        """
        cfg = self.config
        for d in self.drones.values():
            s = d.sample
            offset = s.schedule_offset if s is not None else 0.0
            over = float(d.hub_waypoints[-1, 3]) + offset < now + cfg.tau  # finished (within tau of the end)
            last_heard = s.time if s is not None else d.registered_at - self.t_ref
            # silence counts once the plan has started (before it a drone may be taking off, quiet)
            started = float(d.hub_waypoints[0, 3]) + offset <= now
            silent = started and now - max(last_heard, float(d.hub_waypoints[0, 3]) + offset) > cfg.lost_after
            lost = not over and (d.conn is None or silent)
            if lost != d.lost:
                d.lost = lost
                if not lost and d.conn is None:
                    log.info("drone %s: plan over while lost", d.id)
                elif lost:
                    why = "link closed" if d.conn is None else f"silent {now - last_heard:.1f} s"
                    self._event("lost", d, reason=why, schedule_offset=float(offset))
                else:
                    self._event("reconnected", d, revision=d.revision)
            conforming = d.conforming
            if s is not None and now - s.time <= cfg.telemetry_stale and not lost:
                wp = d.hub_waypoints.copy()
                wp[:, 3] += offset
                if wp[0, 3] <= s.time <= wp[-1, 3]:
                    d.deviation = s.position - position_at(wp, np.array([s.time]))[0]
                    dist = float(np.linalg.norm(d.deviation))
                    conforming = dist <= cfg.conformance_distance_m and abs(offset) <= cfg.conformance_offset_s
                else:
                    conforming, d.deviation = True, None
            if conforming != d.conforming:
                d.conforming = conforming
                dist = float(np.linalg.norm(d.deviation)) if d.deviation is not None else 0.0
                self._event("conforming" if conforming else "non_conforming", d, distance=dist,
                            schedule_offset=float(offset), max_distance=cfg.conformance_distance_m,
                            max_offset=cfg.conformance_offset_s)
        self._zone_alerts(now)

    def _zone_alerts(self, now: float) -> None:
        """Conformance to the zones: a drone reported inside an active prohibited zone (as
        published) raises an ``entered_prohibited_zone`` event (and a warning), once per entry;
        ``left_prohibited_zone`` once out. One vectorised check for the whole fleet."""
        index = self.zones.index(self.origin)
        fresh = [d for d in self.drones.values() if index is not None and d.sample is not None and not d.lost
                 and now - d.sample.time <= self.config.telemetry_stale]
        inside = self.zones.containing_all(index, [d.sample.position for d in fresh],
                                           [d.sample.time + self.t_ref for d in fresh]) if fresh else []
        now_in = {d.id: z for d, z in zip(fresh, inside) if z}
        for drone_id in sorted(set(now_in) | set(self.in_zone)):
            d = self.drones.get(drone_id)
            zones, was = now_in.get(drone_id, []), self.in_zone.get(drone_id, [])
            if d is not None and zones and zones != was:
                log.warning("drone %s: inside prohibited zone %s", d.id, ", ".join(zones))
                self._event("entered_prohibited_zone", d, zones=zones,
                            position=[float(v) for v in d.sample.position])
            elif d is not None and was and not zones:
                self._event("left_prohibited_zone", d, zones=was)
        self.in_zone = now_in

    def _forget_departed(self, now_unix: float) -> None:
        """Drop drones whose plan is over and whose link is gone since ``retention`` s (they left:
        landed, or went away for good); their history stays in the journal. A lost drone whose plan
        is not over stays monitored."""
        keep = self.config.retention
        gone = [d.id for d in self.drones.values()
                if d.conn is None and now_unix - max(d.plan_end(), d.left_at or 0.0) > keep]
        for drone_id in gone:
            del self.drones[drone_id]
            if self.journal is not None:
                self.journal.forget(drone_id)
            self.forgotten += 1
            log.info("drone %s forgotten (plan over and link gone for over %g s; history in the journal)",
                     drone_id, keep)

    def _snapshot(self, now: float) -> list[DroneSnapshot]:
        snaps = []
        for d in self.drones.values():
            s = d.sample
            fresh = s is not None and now - s.time <= self.config.telemetry_stale
            anchor = None
            offset = 0.0
            waypoints = d.hub_waypoints
            grounded = reslot = False
            if s is not None and fresh:
                dt = min(max(now - s.time, 0.0), self.config.tau)
                anchor = s.position + s.velocity * dt
                offset = s.schedule_offset
                # on the ground, not yet flown, its plan not over: waiting to take off. Predicted on
                # its plan only, and it may be held there (a ground hold) rather than met where it waits
                grounded = not s.in_air and not d.flown and now < float(waypoints[-1, 3]) + offset
                if grounded:
                    anchor = None
                    if offset > SLOT_TOLERANCE and self.config.mode == "continuous":
                        # late on the ground: a new take-off slot (its plan from now + SLOT_LEAD s,
                        # resolved with the rest this cycle) rather than a take-off into conflicts
                        # it was separated from on time, then a catch-up at max speed
                        waypoints = waypoints.copy()
                        waypoints[:, 3] += now + SLOT_LEAD - float(waypoints[0, 3])
                        offset, reslot = 0.0, True
            elif s is not None:
                offset = s.schedule_offset
            if not d.conforming and d.deviation is not None and fresh:
                # it is not where its plan says: estimate the plan carried along with its deviation
                waypoints = d.hub_waypoints.copy()
                waypoints[:, :3] += d.deviation
            movable = d.conn is not None and not d.lost and d.conforming
            owned, rank = self._ownership(d, movable)
            snaps.append(DroneSnapshot(d.id, d.priority, d.max_speed, waypoints, offset, anchor, movable, owned, rank,
                                       px4_limits=d.px4_limits, grounded=grounded, reslot=reslot))
        return snaps

    def _ownership(self, d: Drone, movable: bool) -> tuple[bool, int | None]:
        """(may this hub revise it, the rank to resolve it at; None: its priority). The single hub owns
        every drone; a cluster monitor (utm4d.cluster.monitor) only those in its tiles."""
        return True, None

    async def cycle(self) -> CycleResult:
        """One monitoring cycle (single flight: a call while one runs gets that one's result)."""
        if self._cycle is None or self._cycle.done():
            self._cycle = asyncio.create_task(self._run_cycle(), name="utm4d-cycle")
        return await asyncio.shield(self._cycle)

    async def _run_cycle(self) -> CycleResult:
        """Compute in a worker thread, then apply: conflicts, revisions (journalled with one commit,
        then sent)."""
        t_start = time.perf_counter()
        now = self.now()
        now_unix = now + self.t_ref
        self._update_status(now)
        self._forget_departed(now_unix)
        drones = list(self.drones.values())
        snaps = self._snapshot(now)
        # the stale guard: a revision computed for a registration and revision is applied to that
        # same registration and revision only (a drone that re-registered meanwhile is skipped)
        epochs = [(d.registration, d.revision) for d in drones]
        t_compute = time.perf_counter()
        self.zones.reload_if_changed()
        index = self.zones.index(self.origin)
        zones = {"zones": (index, self.t_ref)} if index is not None else {}
        res = await asyncio.to_thread(monitoring_cycle, snaps, now, self.config, **zones)
        t_apply = time.perf_counter()
        self.cycles += 1
        self.cycle_durations.append(res.duration, now_unix)
        by_pair = self._track_conflicts(res, snaps, now, now_unix)
        outbox: list[tuple[Any, BaseModel]] = []
        for k, wp_hub in res.revised.items():
            d = drones[k]
            if (self.drones.get(d.id) is not d or (d.registration, d.revision) != epochs[k] or d.conn is None
                    or d.lost or not d.conforming):
                continue  # re-registered, gone or lost meanwhile (a lost drone is never revised)
            msg = self._issue_revision(d, wp_hub, [snaps[o].id for o in sorted(res.moved_pairs.get(k, ()))],
                                       by_pair, res)
            if msg is not None:
                outbox.append((d.conn, msg))
        for ia, ib, tm, dist in res.continuous:
            a, b = sorted((snaps[ia].id, snaps[ib].id))
            rec = by_pair.get((a, b))
            if rec is not None:
                rec.continuous = {"distance": dist, "time": tm + self.t_ref}
            log.warning(
                "%s and %s: %.2f m apart between waypoints at t+%.1f s (below delta %.1f m)%s",
                a, b, dist, tm - now, self.config.safety_distance, f" (conflict {rec.id})" if rec else "",
            )
        for rec in by_pair.values():
            self._journal_conflict(rec)
        for k, zone, why in res.zone_unresolved:
            log.warning("drone %s: left in prohibited zone %s: %s", snaps[k].id, zone, why)
        for k, why in res.over_limits:
            log.warning("revision for %s sent over its dynamic limits (separation first): %s", snaps[k].id, why)
        journalled = True
        t_journal = time.perf_counter()
        if outbox:
            outbox, journalled = await self._commit_revisions(outbox)
        t_send = time.perf_counter()
        for conn, out in outbox:
            conn.send(out)
        res.timings.update(status_and_snapshot=t_compute - t_start, apply=t_journal - t_apply,
                           journal_wait=t_send - t_journal, send=time.perf_counter() - t_send)
        self.last_cycle = {
            "time": now_unix,
            "duration_s": res.duration,
            "timings_s": res.timings,
            "waypoints": res.n_points,
            "conflicting_pairs": len(res.events),
            "revisions": len(outbox),
            "revisions_journalled": journalled,
            "iterations": res.iterations,
            "remaining": res.remaining,
            "over_dynamic_limits": [{"drone": snaps[k].id, "reason": why} for k, why in res.over_limits],
            "zone_infringements": [
                {"drone": snaps[k].id, "zone": z, "t_enter": a + self.t_ref, "t_exit": b + self.t_ref}
                for k, z, a, b in res.zone_infringements
            ],
            "below_delta_between_waypoints": [
                {"drones": sorted((snaps[a].id, snaps[b].id)), "time": tm + self.t_ref, "distance": dist}
                for a, b, tm, dist in res.continuous
            ],
        }
        return res

    async def _commit_revisions(self, outbox: list[tuple[Any, BaseModel]]) -> tuple[list[tuple[Any, BaseModel]], bool]:
        """Write-ahead, one commit for the whole cycle: a revision a drone holds is journalled. The
        revisions to send, and whether they were committed before (a cluster monitor writes each to
        the shared state instead, and sends only those that took)."""
        journalled = await self.journal_commit("revisions")
        if not journalled:
            self.unjournalled["revisions"] += len(outbox) - 1
            log.warning("%d revision(s) sent before their journal commit (journal %s)", len(outbox),
                        self.journal.fault if self.journal is not None and self.journal.fault else "slow")
        return outbox, journalled

    def _closable_pairs(self, seen: set[tuple[str, str]]) -> list[tuple[str, str]]:
        """Current conflicts this hub closes this cycle: every open pair it no longer detects."""
        return [p for p in self.conflicts.open_pairs() if p not in seen]

    def _track_conflicts(self, res: CycleResult, snaps: list[DroneSnapshot], now: float,
                         now_unix: float) -> dict[tuple[str, str], ConflictRecord]:
        """One current record per drone pair, closed when the pair is no longer detected."""
        seen: set[tuple[str, str]] = set()
        by_pair: dict[tuple[str, str], ConflictRecord] = {}
        for e in res.events:
            a, b = sorted((snaps[e.a].id, snaps[e.b].id))
            seen.add((a, b))
            rec = self.conflicts.of_pair((a, b))
            if rec is None:
                rec = self.conflicts.open(a, b, now_unix, e.time + self.t_ref, e.distance)
                log.info(
                    "conflict %d: %s and %s %.2f m apart at t+%.1f s (delta %.1f m)",
                    rec.id, a, b, e.distance, e.time - now, self.config.safety_distance,
                )
            else:
                rec.updated, rec.time, rec.distance = now_unix, e.time + self.t_ref, e.distance
                rec.cycles += 1
            rec.status = "open"
            by_pair[(a, b)] = rec
        for pair in self._closable_pairs(seen):
            self._journal_conflict(self.conflicts.close(pair, now_unix))
        for ia, ib in res.unresolved:
            rec = by_pair.get(tuple(sorted((snaps[ia].id, snaps[ib].id))))  # type: ignore[arg-type]
            if rec is not None:
                if not rec.warned:
                    rec.warned = True
                    # predicted at or beyond delta: only the tracking margin is eaten into (typically
                    # a re-estimated pair just under delta + margin inside the freeze window)
                    level = logging.INFO if rec.distance >= self.config.safety_distance else logging.WARNING
                    log.log(level, "conflict %d: %s and %s not fully resolved this cycle (%.2f m at t+%.1f s%s)",
                            rec.id, rec.a, rec.b, rec.distance, rec.time - now_unix,
                            ", within the margin only" if level == logging.INFO else "")
                rec.status = "unresolved"
        return by_pair

    def _issue_revision(
        self, d: Drone, wp_hub: np.ndarray, others: list[str], by_pair: dict[tuple[str, str], ConflictRecord],
        res: CycleResult,
    ) -> m.PlanRevision | None:
        """Adopt and journal a revision; the message to send (None: infeasible, not sent)."""
        wp = self._from_hub(d, wp_hub)
        try:
            validate_waypoints(wp, d.max_speed, "<revision>", d.id)  # the cycle keeps it within (utm4d.kinematics)
        except PlanError as e:
            log.error("revision for %s not sent, infeasible: %s", d.id, e)
            for o in others:
                rec = by_pair.get(tuple(sorted((d.id, o))))  # type: ignore[arg-type]
                if rec is not None:
                    rec.status = "unresolved"
            return None
        revision = d.revision + 1
        refs = []
        for o in others:
            rec = by_pair.get(tuple(sorted((d.id, o))))  # type: ignore[arg-type]
            if rec is None:
                continue
            refs.append(
                m.ConflictRef(
                    conflict_id=rec.id, other=o, t=rec.time - d.epoch, time=rec.time, distance=rec.distance,
                    other_priority=self.drones[o].priority if o in self.drones else 0,
                )
            )
            rec.revisions.append({"drone": d.id, "revision": revision, "issued_at": res.now + self.t_ref})
        reason = m.RevisionReason(
            conflicts=refs, safety_distance=self.config.safety_distance, margin=self.config.margin,
            detected_at=res.now + self.t_ref,
        )
        msg = m.PlanRevision(id=d.id, revision=revision, waypoints=wp.tolist(), reason=reason, issued_at=self.clock.time())
        d.replaced = d.hub_waypoints
        d.revision, d.waypoints, d.hub_waypoints = revision, wp, wp_hub
        d.reason = reason.model_dump()
        d.history.append(RevisionRecord(revision, msg.issued_at, reason=d.reason))
        if self.journal is not None:
            self.journal.record_plan(
                d.id, revision, d.epoch, d.priority, d.max_speed, wp.tolist(),
                d.origin.model_dump() if d.origin else None, "revision", d.reason, recorded=msg.issued_at,
            )
        log.info(
            "revision %d for %s (conflicts %s with %s)", revision, d.id,
            ",".join(str(r.conflict_id) for r in refs), ",".join(others),
        )
        return msg

    def _journal_conflict(self, rec: ConflictRecord) -> None:
        if self.journal is not None:
            self.journal.record_conflict(
                rec.id, rec.a, rec.b, rec.detected, rec.updated, rec.time, rec.distance, rec.status,
                {"revisions": rec.revisions, "cycles": rec.cycles, "between_waypoints": rec.continuous},
            )

    # -- read API views --------------------------------------------------------------------------

    def traffic_view(self) -> dict[str, Any]:
        drones = []
        for d in self.drones.values():
            s = d.sample
            pos = enu_to_frame(s.position[None], self.origin, d.origin)[0].tolist() if s else None
            drones.append(
                {
                    "id": d.id,
                    "priority": d.priority,
                    "max_speed": d.max_speed,
                    "connected": d.conn is not None,
                    "revision": d.revision,
                    "acked_revision": max((r.revision for r in d.history if r.acked_at and r.accepted), default=None),
                    "revision_in_use": s.revision if s else None,
                    "epoch": d.epoch,
                    "telemetry_time": s.time + self.t_ref if s else None,
                    "position": pos,
                    "velocity": s.velocity.tolist() if s else None,
                    "schedule_offset": s.schedule_offset if s else None,
                    "plan_end": d.epoch + float(d.waypoints[-1, 3]),
                    "lost": d.lost,
                    "conforming": d.conforming,
                    "deviation": float(np.linalg.norm(d.deviation)) if d.deviation is not None else None,
                    "telemetry_count": d.telemetry_count,
                }
            )
        return {
            "time": self.clock.time(),
            "origin": self.origin.model_dump() if self.origin else None,
            "safety_distance": self.config.safety_distance,
            "tau": self.config.tau,
            "horizon": self.config.horizon,
            "margin": self.config.margin,
            "freeze": self.config.freeze_s,
            "direction": self.config.direction,
            "min_altitude": self.config.min_altitude,
            "max_altitude": self.config.max_altitude,
            "cycles": self.cycles,
            "last_cycle": self.last_cycle,
            "drones": drones,
            "events": list(self.events)[-100:],
        }

    def plan_view(self, drone_id: str) -> dict[str, Any] | None:
        d = self.drones.get(drone_id)
        if d is None:
            return None
        auth = self.tokens.authority(drone_id)
        return {
            "id": d.id,
            "revision": d.revision,
            "priority": d.priority,
            "max_speed": d.max_speed,
            "declared": d.declared or None,
            "authority": {"priority": auth.priority, "max_speed": auth.max_speed} if auth is not None else None,
            "px4_limits": dict(d.px4_limits),  # the drone's own PX4 limits its revisions keep (hub.auth)
            "overridden": d.overridden,
            "origin": d.origin.model_dump() if d.origin else None,
            "epoch": d.epoch,
            "waypoints": d.waypoints.tolist(),
            "reason": d.reason,
            "history": [
                {"revision": r.revision, "issued_at": r.issued_at, "acked_at": r.acked_at, "accepted": r.accepted}
                for r in d.history
            ],
        }
