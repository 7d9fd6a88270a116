"""The drone side of the hub link (paper Fig. 4, UAV <-> UTM): register, stream telemetry, take revisions.

:class:`HubClient` is owned by the flight (``async with HubClient(...) as hub:``). It connects to the
hub's WebSocket with exponential back-off, registers the plan it flies (and, on a reconnect, the
revision it flies), sends the latest state given to :meth:`HubClient.update` at the hub's telemetry
rate, and receives ``plan_revision`` messages: a revision not newer than the one in use is never
applied (acked as refused); a newer one is validated, becomes the current plan, is handed to the
flight loop (``plan_updates`` queue of (n, 4) waypoint arrays and/or the ``on_revision`` callback)
and acked. If the hub goes away the drone keeps flying its current plan; the client reconnects
(both logged). A rejected registration (unknown id, bad token, bad plan) is final:
:attr:`HubClient.rejected`.

Clearance: :func:`flight_link` (what ``utm4d fly --hub`` and the demo use) yields only once the hub
has accepted the plan, so the drone never takes off without it; it raises :class:`NoClearance`
when the hub rejects the plan or does not accept it within the clearance timeout.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
import time
from dataclasses import dataclass
from typing import Any, Callable
from urllib.parse import urlsplit, urlunsplit

import numpy as np
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from . import messages as m
from .plans import Plan, PlanError, validate_waypoints

log = logging.getLogger("utm4d.hub_client")

DRONE_PATH = "/ws/drone"
SPEED_SLACK = 1.05  # accept revisions up to 5 % above max_speed (the hub's own slack)


def drone_link_urls(hub: str) -> list[str]:
    """``http://a:p[,http://b:q...]``: a hub, or the gateways of a cluster (any of them will do; the
    client moves to the next one when its link is lost) -> their ``ws://.../ws/drone`` URLs."""
    parts = [h.strip() for h in hub.split(",")]
    if not all(parts):
        raise ValueError(f"--hub: expected http://HOST:PORT[,http://HOST:PORT...], got {hub!r}")
    return [_one_link_url(h) for h in parts]


def drone_link_url(hub: str) -> str:
    """``http://host:port`` (the hub's base URL) -> ``ws://host:port/ws/drone``; ws(s):// kept. A
    list (a cluster's gateways, comma-separated) is checked whole; its first URL is returned."""
    return drone_link_urls(hub)[0]


def _one_link_url(hub: str) -> str:
    u = urlsplit(hub if "://" in hub else f"http://{hub}")
    scheme = {"http": "ws", "https": "wss", "ws": "ws", "wss": "wss"}.get(u.scheme)
    if scheme is None or not u.netloc:
        raise ValueError(f"--hub: expected http://HOST:PORT, got {hub!r}")
    path = u.path.rstrip("/")
    if not path.endswith(DRONE_PATH):
        path += DRONE_PATH
    return urlunsplit((scheme, u.netloc, path, "", ""))


async def _first_of(*coros: Any) -> None:
    """Run coroutines as tasks until the first ends; cancel and await the others; re-raise its error."""
    tasks = [asyncio.ensure_future(c) for c in coros]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    for t in done:
        if not t.cancelled() and t.exception() is not None:
            raise t.exception()  # type: ignore[misc]


class HubRejected(Exception):
    """The hub refused the registration (reason from the hub)."""


class NoClearance(Exception):
    """No take-off: the hub rejected the plan, or did not accept it in time (``fly`` exits 4)."""


DEFAULT_CLEARANCE_TIMEOUT = 30.0  # s to wait for the hub's `accepted` before giving up (no take-off)


@dataclass
class RevisionUpdate:
    """A revision applied by the client: the new plan (own ENU frame, plan s) and why."""

    revision: int
    plan: Plan
    reason: m.RevisionReason
    received_at: float  # UNIX s


@dataclass
class _State:
    t: float  # plan s
    position: list[float]  # ENU m
    velocity: list[float]  # ENU m/s
    schedule_offset: float  # s, > 0 = late
    stamp: float  # UNIX s of the sample


class HubClient:
    """One drone's link to the hub. Start with ``async with`` (or ``start``/``stop``)."""

    def __init__(
        self,
        hub_url: str,
        plan: Plan,
        token: str,
        *,
        epoch: float | None = None,
        revision: int = 0,
        plan_updates: "asyncio.Queue[np.ndarray] | None" = None,
        on_revision: Callable[[RevisionUpdate], Any] | None = None,
        telemetry_period: float = 0.5,
        backoff: tuple[float, float] = (0.5, 10.0),
        open_timeout: float = 5.0,
    ):
        self.urls = drone_link_urls(hub_url)  # several: a cluster's gateways, tried in turn
        self._at = 0
        self.plan = plan
        self.token = token
        self.epoch = epoch  # UNIX s of plan t = 0; None: taken from the first update()
        self.revision = revision
        self.plan_updates = plan_updates
        self.on_revision = on_revision
        self.telemetry_period = telemetry_period
        self.backoff = backoff
        self.open_timeout = open_timeout
        self.revisions: asyncio.Queue[RevisionUpdate] = asyncio.Queue()
        self.connected = asyncio.Event()
        self.accepted = asyncio.Event()
        self.rejected: str | None = None
        self.connects = 0
        self.telemetry_sent = 0
        self.stale_revisions = 0
        self.errors: list[m.Error] = []
        self.granted: m.Accepted | None = None  # the hub's last `accepted` (rank, overrides)
        self.link_lost_at: float | None = None  # UNIX s the link to the hub went down after an acceptance
        self.accepted_at: float | None = None  # UNIX s of the hub's last acceptance (first or on reconnecting)
        self._state: _State | None = None
        self._sent_stamp = -1.0
        self._have_epoch = asyncio.Event()
        if epoch is not None:
            self._have_epoch.set()
        self._task: asyncio.Task[None] | None = None

    @property
    def url(self) -> str:
        """The drone-link URL in use (or tried next)."""
        return self.urls[self._at]

    # -- lifecycle -----------------------------------------------------------------------------

    async def start(self) -> "HubClient":
        self._task = asyncio.create_task(self._run(), name=f"hub-client-{self.plan.id}")
        return self

    async def stop(self) -> None:
        if self._task is None:
            return
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task
        self._task = None

    async def __aenter__(self) -> "HubClient":
        return await self.start()

    async def __aexit__(self, *exc: Any) -> None:
        await self.stop()

    async def wait_accepted(self, timeout: float | None = None) -> None:
        """Wait for the first accepted registration; raises :class:`HubRejected` if refused."""
        waiter = asyncio.ensure_future(self.accepted.wait())
        try:
            assert self._task is not None, "start() first"
            await asyncio.wait({waiter, self._task}, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
        finally:
            waiter.cancel()
        if self.rejected is not None:
            raise HubRejected(self.rejected)
        if not self.accepted.is_set():
            raise asyncio.TimeoutError(f"hub {self.url}: not registered within {timeout} s")

    # -- from the flight loop --------------------------------------------------------------------

    def update(
        self, t: float, position: Any, velocity: Any, schedule_offset: float = 0.0, epoch: float | None = None
    ) -> None:
        """The drone's state at plan time ``t`` s (ENU m, m/s; offset s > 0 = late). Never blocks.

        Until the plan's ``epoch`` (UNIX s of t = 0) is known the client does not register; it is
        taken from ``epoch`` or else from this first sample (now - t).
        """
        now = time.time()
        if self.epoch is None:
            self.epoch = float(epoch) if epoch is not None else now - t
            self._have_epoch.set()
        self._state = _State(
            float(t), [float(v) for v in position], [float(v) for v in velocity], float(schedule_offset), now
        )

    # -- the link ----------------------------------------------------------------------------------

    async def _run(self) -> None:
        await self._have_epoch.wait()
        delay = self.backoff[0]
        while True:
            try:
                async with connect(
                    self.url, open_timeout=self.open_timeout, max_size=m.MAX_MESSAGE_BYTES, ping_interval=5,
                    ping_timeout=5, compression=None,
                ) as ws:
                    self.connects += 1
                    self.connected.set()
                    try:
                        if await self._session(ws):
                            delay = self.backoff[0]
                    finally:
                        self.connected.clear()
            except HubRejected as e:
                self.rejected = str(e)
                if self.accepted.is_set():
                    log.error("hub %s rejected %s on reconnecting: %s (it keeps flying revision %d without the hub)",
                              self.url, self.plan.id, e, self.revision)
                else:
                    log.error("hub %s rejected %s: %s", self.url, self.plan.id, e)
                return
            except (OSError, ConnectionClosed, InvalidHandshake, asyncio.TimeoutError, m.ProtocolError) as e:
                if self.accepted.is_set() and self.link_lost_at is None:
                    self.link_lost_at = time.time()
                    log.warning("hub %s: link lost (%s: %s): %s keeps flying its current plan (revision %d), "
                                "reconnecting", self.url, type(e).__name__, e, self.plan.id, self.revision)
                else:
                    log.warning("hub %s: link down (%s: %s); retrying in %.1f s", self.url, type(e).__name__, e, delay)
            except InvalidURI as e:
                self.rejected = str(e)
                log.error("hub %s: %s", self.url, e)
                return
            if len(self.urls) > 1:  # another gateway of the cluster: at once, then with back-off
                self._at = (self._at + 1) % len(self.urls)
                if self._at != 0:
                    log.warning("hub: trying the next gateway %s", self.url)
                    continue
            await asyncio.sleep(delay * random.uniform(0.8, 1.2))
            delay = min(delay * 2, self.backoff[1])

    async def _session(self, ws: Any) -> bool:
        """Register and run telemetry + revisions until the link drops. True if it was accepted."""
        assert self.epoch is not None
        reg = m.Register(
            id=self.plan.id, token=self.token, epoch=self.epoch, plan=m.PlanBody.from_plan(self.plan),
            revision=self.revision,
        )
        await ws.send(m.dump(reg))
        reply = m.parse_hub_message(await asyncio.wait_for(ws.recv(), self.open_timeout))
        if isinstance(reply, m.Rejected):
            raise HubRejected(reply.reason)
        if isinstance(reply, m.Error):
            raise HubRejected(f"{reply.code}: {reply.message}")
        if not isinstance(reply, m.Accepted):
            raise m.ProtocolError("state", f"expected accepted, got {reply.type}")
        period = min(self.telemetry_period, reply.telemetry_period)
        self.granted = reply
        self.accepted_at = time.time()
        self.accepted.set()
        if self.link_lost_at is not None:
            log.warning("hub %s: link back after %.1f s: %s registered again (revision %d)", self.url,
                        time.time() - self.link_lost_at, self.plan.id, self.revision)
            self.link_lost_at = None
        else:
            log.info("hub %s: %s cleared (accepted, revision %d, priority %s, max_speed %s m/s)", self.url,
                     self.plan.id, self.revision, reply.priority, reply.max_speed)
        for o in reply.overridden:
            log.warning("hub %s: the authority overrode %s's %s: declared %g, flown at %g (%s)", self.url,
                        self.plan.id, o.field, o.declared, o.applied, o.why)
        await _first_of(self._telemetry_loop(ws, period), self._receive_loop(ws))
        return True

    async def _telemetry_loop(self, ws: Any, period: float) -> None:
        while True:
            s = self._state
            if s is not None and s.stamp > self._sent_stamp:
                msg = m.Telemetry(
                    time=s.stamp, position=s.position, velocity=s.velocity, schedule_offset=s.schedule_offset,
                    revision=self.revision,
                )
                await ws.send(m.dump(msg))
                self._sent_stamp = s.stamp
                self.telemetry_sent += 1
            await asyncio.sleep(period)

    async def _receive_loop(self, ws: Any) -> None:
        async for text in ws:
            try:
                msg = m.parse_hub_message(text)
            except m.ProtocolError as e:
                log.warning("hub %s: bad message: %s", self.url, e)
                await ws.send(m.dump(e.to_error()))
                continue
            if isinstance(msg, m.PlanRevision):
                await ws.send(m.dump(self._take_revision(msg)))
            elif isinstance(msg, m.Error):
                self.errors.append(msg)
                log.warning("hub %s: error %s: %s", self.url, msg.code, msg.message)

    def _take_revision(self, msg: m.PlanRevision) -> m.Ack:
        """Apply a revision if it is newer than the one in use and flyable; the ack to send."""
        if msg.id != self.plan.id:
            return m.Ack(revision=msg.revision, accepted=False, detail=f"revision is for {msg.id}, not {self.plan.id}")
        if msg.revision <= self.revision:
            self.stale_revisions += 1
            log.warning("hub %s: stale revision %d ignored (flying %d)", self.url, msg.revision, self.revision)
            return m.Ack(revision=msg.revision, accepted=False, detail=f"stale: flying revision {self.revision}")
        wp = np.asarray(msg.waypoints, dtype=float)
        try:
            validate_waypoints(wp, self.plan.max_speed * SPEED_SLACK, "<plan_revision>", self.plan.id)
        except PlanError as e:
            log.warning("hub %s: revision %d refused: %s", self.url, msg.revision, e)
            return m.Ack(revision=msg.revision, accepted=False, detail=str(e)[:500])
        update = RevisionUpdate(msg.revision, self.plan.with_waypoints(wp), msg.reason, time.time())
        if self.on_revision is not None:
            try:
                self.on_revision(update)
            except Exception as e:  # the flight refused it: keep flying the current plan
                log.warning("hub %s: revision %d refused by the flight: %s", self.url, msg.revision, e)
                return m.Ack(revision=msg.revision, accepted=False, detail=f"flight refused: {e}"[:500])
        self.revision = msg.revision
        self.plan = update.plan
        if self.plan_updates is not None:
            self.plan_updates.put_nowait(wp)
        self.revisions.put_nowait(update)
        who = ", ".join(f"{c.other} (conflict {c.conflict_id}, {c.distance:.1f} m)" for c in msg.reason.conflicts)
        log.info("hub %s: %s flies revision %d (%s)", self.url, self.plan.id, msg.revision, who or "no reason given")
        return m.Ack(revision=msg.revision, accepted=True)


#: s, the reconnection back-off of a drone in flight (first, cap): with the cap at 2 s a drone is
#: monitored again within about 2 s of its hub's return (restart, failover), not up to 10 s later,
#: longer than a cycle and its freeze window, when a conflict may be a few seconds ahead
FLIGHT_BACKOFF = (0.5, 2.0)


@contextlib.asynccontextmanager
async def flight_link(hub_url: str, plan: Plan, token: str, start: Any = None,
                      clearance_timeout: float = DEFAULT_CLEARANCE_TIMEOUT,
                      backoff: tuple[float, float] = FLIGHT_BACKOFF):
    """A :class:`HubClient` wired to :func:`utm4d.flight.fly`: yields its ``plan_updates`` / ``on_sample``
    once the hub has **cleared** the plan (accepted it), never before.

    ``start`` (datetime; default the plan's ``start``) is the plan's t = 0: the hub needs it to
    clear the plan before take-off. Raises :class:`NoClearance` if the hub rejects the plan or does
    not accept it within ``clearance_timeout`` s (it keeps retrying until then). The follower's
    ``time_error`` (negative = behind) is sent as ``schedule_offset`` (positive = behind).
    """
    if start is None and getattr(plan, "start", None) is not None:
        start = plan.start
    if start is None:
        raise ValueError("--hub: the plan needs a start time (plan `start:` or --start-at): the hub clears "
                         "a plan at its times, before take-off")
    from datetime import timezone

    epoch = (start if start.tzinfo is not None else start.replace(tzinfo=timezone.utc)).timestamp()
    updates: asyncio.Queue[np.ndarray] = asyncio.Queue()
    client = HubClient(hub_url, plan, token, epoch=epoch, plan_updates=updates, backoff=backoff)

    def on_sample(s: Any) -> None:
        client.update(s.t, s.position, s.velocity, -float(s.time_error), getattr(s, "epoch", None))

    async with client:
        try:
            await client.wait_accepted(clearance_timeout)
        except HubRejected as e:
            raise NoClearance(f"hub {client.url} rejected plan {plan.id}: {e}; not flown") from None
        except asyncio.TimeoutError:
            raise NoClearance(f"hub {client.url}: no clearance for plan {plan.id} within {clearance_timeout:g} s "
                              f"(hub unreachable or silent); not taken off") from None
        yield {"plan_updates": updates, "on_sample": on_sample, "client": client}
