"""The cluster's shared state on NATS JetStream: the connection, the buckets and streams, subjects, keys.

Everything the roles share lives here (nothing else is shared: gateways and monitors are stateless):

========================  ==================  =====================================================
what                      where               written by
========================  ==================  =====================================================
cluster settings, origin  KV ``utm4d_meta``   the first component to start / register (create-only)
each drone's plan         KV ``utm4d_drones`` gateway (registration), monitor (revision, compare-and-set
 ``plan.<id>``                                 on the key's revision: the stale-revision guard)
each drone's link         KV ``utm4d_drones`` the gateway holding it (connected, acks, last sample)
 ``link.<id>``
conflicts ``<id>``        KV ``utm4d_conflicts`` the monitor deciding the pair
members, tile claims      KV ``utm4d_leases`` each member (heartbeat), monitors (claims, CAS)
telemetry                 stream ``UTM4D_TEL`` gateways, on ``utm4d.tel.<i>.<j>.<id>`` (tile i, j);
                                               the last sample per drone and tile is kept
drone status events       stream ``UTM4D_EVENTS`` monitors
cycle statistics          ``utm4d.stats.<member>`` (core NATS)   monitors
samples for read views    ``utm4d.view.<member>`` (core NATS)    gateways, once a second
========================  ==================  =====================================================

Drone ids may hold dots, which NATS reads as token separators: :func:`key_of` escapes them.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import nats
import nats.errors
import nats.js.errors
from nats.js import api

from ..hub.config import HubConfig
from .tiles import DEFAULT_MAX_SPEED, DEFAULT_TILE_SIZE

log = logging.getLogger("utm4d.cluster")

META, DRONES, CONFLICTS, LEASES = "utm4d_meta", "utm4d_drones", "utm4d_conflicts", "utm4d_leases"
TEL_STREAM, EVENTS_STREAM = "UTM4D_TEL", "UTM4D_EVENTS"
TEL, EVENTS, STATS, VIEW = "utm4d.tel", "utm4d.events", "utm4d.stats", "utm4d.view"
PLAN_HISTORY = 16  # revisions of each plan kept in the drones bucket
WRITE_TIMEOUT = 5.0  # s for one JetStream write


class BusError(Exception):
    """The shared state cannot be reached or disagrees with this component (one line)."""


def key_of(drone_id: str) -> str:
    """A drone id as one NATS subject token / KV key part (dots escaped; '=' is never in an id)."""
    return drone_id.replace(".", "=2E")


def id_of(key: str) -> str:
    return key.replace("=2E", ".")


def dumps(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def loads(data: bytes) -> Any:
    return json.loads(data)


@dataclass
class ClusterConfig:
    """The settings every component of one cluster must share (checked against ``utm4d_meta``)."""

    hub: HubConfig
    tile_size: float = DEFAULT_TILE_SIZE  # m
    block: int = 1  # tiles per side of an ownership block
    max_speed: float = DEFAULT_MAX_SPEED  # m/s, the fastest plan admitted
    lease: float | None = None  # s a member's heartbeat is valid; None: min(tau / 2, 2.5 s)
    replicas: int = 1  # JetStream replicas of the buckets and streams (3 on a 3-node NATS cluster)

    @property
    def lease_s(self) -> float:
        return min(self.hub.tau / 2.0, 2.5) if self.lease is None else float(self.lease)

    def shared(self) -> dict[str, Any]:
        """What must agree across the cluster (the tokens, ports and logging need not)."""
        h = self.hub
        return {
            "safety_distance": h.safety_distance, "tau": h.tau, "horizon": h.horizon, "margin": h.margin,
            "cell": list(h.cell) if h.cell else None, "freeze": h.freeze_s, "clearance": h.clearance_m,
            "direction": h.direction, "mode": h.mode, "min_altitude": h.min_altitude,
            "max_altitude": h.max_altitude, "lost_after": h.lost_after, "tile_size": self.tile_size,
            "block": self.block, "max_speed": self.max_speed, "lease": self.lease_s,
        }


OPTION_OF = {  # shared setting -> the command-line option that sets it (for the mismatch error)
    "safety_distance": "--delta", "tau": "--tau", "horizon": "--horizon", "margin": "--margin", "cell": "--cell",
    "freeze": "--freeze", "clearance": "--margin", "direction": "--direction", "mode": "--mode",
    "min_altitude": "--min-altitude", "max_altitude": "--max-altitude", "lost_after": "--lost-after",
    "tile_size": "--tile-size", "block": "--block", "max_speed": "--cluster-max-speed", "lease": "--lease",
}


class Bus:
    """One component's connection to the cluster (owned: ``await Bus.connect(...)``, ``await bus.close()``)."""

    def __init__(self, nc: Any, url: str, name: str):
        self.nc = nc
        self.js = nc.jetstream(timeout=WRITE_TIMEOUT)
        self.url = url
        self.name = name
        self.kv: dict[str, Any] = {}
        self.disconnected_since: float | None = None
        self.reconnects = 0
        self.reconnected = asyncio.Event()
        self._generation = asyncio.Event()  # set (and replaced) at every reconnect
        self._cfg: ClusterConfig | None = None

    @classmethod
    async def connect(cls, url: str, name: str, timeout: float = 30.0) -> "Bus":
        """Connect (retrying until ``timeout`` s: NATS may still be starting) and reconnect forever after."""
        holder: dict[str, Bus] = {}

        async def on_error(e: Exception) -> None:
            log.debug("nats %s: %s: %s", url, type(e).__name__, e)

        async def on_disconnect() -> None:
            bus = holder.get("bus")
            if bus is not None and bus.disconnected_since is None:
                bus.disconnected_since = time.time()
                log.warning("nats %s: disconnected; reconnecting", url)

        async def on_reconnect() -> None:
            bus = holder.get("bus")
            if bus is not None:
                bus.reconnects += 1
                bus.reconnected.set()
                bus._generation.set()
                bus._generation = asyncio.Event()
                if bus.disconnected_since is not None:
                    log.warning("nats %s: reconnected after %.1f s", url, time.time() - bus.disconnected_since)
                bus.disconnected_since = None

        deadline = time.monotonic() + timeout
        last: Exception | None = None
        while True:
            try:
                nc = await nats.connect(
                    [u.strip() for u in url.split(",")],  # a NATS cluster: any of its servers
                    name=name, error_cb=on_error, disconnected_cb=on_disconnect, reconnected_cb=on_reconnect,
                    max_reconnect_attempts=-1, reconnect_time_wait=0.25, connect_timeout=2, allow_reconnect=True,
                    ping_interval=5, max_outstanding_pings=3, pending_size=64 * 1024 * 1024,
                )
                break
            except (OSError, nats.errors.Error, asyncio.TimeoutError) as e:
                last = e
                if time.monotonic() > deadline:
                    raise BusError(f"--bus {url}: cannot connect to NATS within {timeout:g} s "
                                   f"({type(last).__name__}: {last})") from None
                await asyncio.sleep(0.2)
        bus = cls(nc, url, name)
        holder["bus"] = bus
        return bus

    async def close(self) -> None:
        try:
            await asyncio.wait_for(self.nc.drain(), 5)
        except Exception:  # noqa: BLE001 - closing anyway
            pass
        if not self.nc.is_closed:
            await self.nc.close()

    @property
    def connected(self) -> bool:
        return bool(self.nc.is_connected)

    # -- buckets and streams ------------------------------------------------------------------

    async def setup(self, cfg: ClusterConfig) -> None:
        """Create (or open) the buckets and streams, then check this component's settings against the
        cluster's (the first component records them). :class:`BusError` on a mismatch."""
        r = max(int(cfg.replicas), 1)
        file, memory = api.StorageType.FILE, api.StorageType.MEMORY
        specs = [
            (META, dict(history=1, storage=file)),
            (DRONES, dict(history=PLAN_HISTORY, storage=file)),
            (CONFLICTS, dict(history=1, storage=file)),
            (LEASES, dict(history=1, storage=memory)),
        ]
        for name, kw in specs:
            self.kv[name] = await self._bucket(name, replicas=r, **kw)
        await self._stream(api.StreamConfig(
            name=TEL_STREAM, subjects=[f"{TEL}.>"], storage=memory, max_msgs_per_subject=1, num_replicas=r,
            max_age=max(cfg.hub.retention, 10.0), discard=api.DiscardPolicy.OLD))
        await self._stream(api.StreamConfig(
            name=EVENTS_STREAM, subjects=[f"{EVENTS}.>"], storage=file, max_msgs=10_000, num_replicas=r,
            discard=api.DiscardPolicy.OLD))
        await self.check_settings(cfg)
        self._cfg = cfg

    async def next_reconnect(self) -> None:
        """Return at the next reconnect (consumers created before it may be gone with a restarted NATS)."""
        await self._generation.wait()

    async def maintain(self) -> None:
        """After each reconnect, create again what a restarted NATS lost (the in-memory buckets and
        streams: leases, telemetry), forever (a task of the role that owns this bus)."""
        while True:
            await self.reconnected.wait()
            self.reconnected.clear()
            for attempt in range(40):
                try:
                    if self._cfg is not None:
                        await self.setup(self._cfg)
                    break
                except Exception as e:  # noqa: BLE001 - JetStream still recovering
                    log.debug("nats %s: set-up after reconnect: %s", self.url, e)
                    await asyncio.sleep(0.25)

    async def _bucket(self, name: str, **kw: Any) -> Any:
        try:
            return await self.js.key_value(name)
        except (nats.js.errors.BucketNotFoundError, nats.js.errors.NotFoundError):
            pass
        try:
            return await self.js.create_key_value(bucket=name, **kw)
        except nats.js.errors.BadRequestError:  # created meanwhile by another component
            return await self.js.key_value(name)

    async def _stream(self, config: Any) -> None:
        try:
            await self.js.stream_info(config.name)
            return
        except nats.js.errors.NotFoundError:
            pass
        try:
            await self.js.add_stream(config)
        except nats.js.errors.BadRequestError:
            await self.js.stream_info(config.name)

    async def check_settings(self, cfg: ClusterConfig) -> None:
        mine = cfg.shared()
        meta = self.kv[META]
        try:
            await meta.create("settings", dumps(mine))
            return
        except nats.js.errors.KeyWrongLastSequenceError:
            pass
        theirs = loads((await meta.get("settings")).value)
        for k, v in mine.items():
            w = theirs.get(k)
            same = (w == v) if not isinstance(v, float) or not isinstance(w, (int, float)) else math.isclose(v, w)
            if not same:
                raise BusError(f"{OPTION_OF.get(k, k)}: {v!r} differs from the cluster's {w!r} (NATS {self.url}: "
                               f"every gateway and monitor of one cluster runs with the same settings)")

    async def origin(self, proposed: dict[str, float] | None = None) -> dict[str, float] | None:
        """The cluster frame's origin (the first registered plan's origin); ``proposed`` becomes it if
        there is none yet."""
        meta = self.kv[META]
        if proposed is not None:
            try:
                await meta.create("origin", dumps(proposed))
                return proposed
            except nats.js.errors.KeyWrongLastSequenceError:
                pass
        try:
            return loads((await meta.get("origin")).value)
        except nats.js.errors.KeyNotFoundError:
            return None

    # -- reads and writes -----------------------------------------------------------------------

    async def get(self, bucket: str, key: str) -> tuple[Any, int] | None:
        """(decoded value, revision) of a key, or None if absent or deleted."""
        try:
            e = await self.kv[bucket].get(key)
        except nats.js.errors.KeyNotFoundError:
            return None
        return loads(e.value), e.revision

    async def put(self, bucket: str, key: str, value: Any) -> int:
        return await self.kv[bucket].put(key, dumps(value))

    async def cas(self, bucket: str, key: str, value: Any, last: int | None) -> int | None:
        """Compare-and-set: write ``value`` iff the key's revision is still ``last`` (None / 0: the
        key must not exist). The new revision, or None if someone wrote first."""
        kv = self.kv[bucket]
        try:
            if not last:
                return await kv.create(key, dumps(value))
            return await kv.update(key, dumps(value), last=last)
        except nats.js.errors.KeyWrongLastSequenceError:
            return None

    async def delete(self, bucket: str, key: str, last: int | None = None) -> bool:
        try:
            await self.kv[bucket].delete(key, last=last)
            return True
        except (nats.js.errors.KeyWrongLastSequenceError, nats.js.errors.APIError):
            return False

    async def watch(self, bucket: str, keys: str, on_entry: Callable[[str, Any, int], Any],
                    ready: asyncio.Event | None = None) -> None:
        """Feed every current and future entry of ``keys`` (a KV pattern) to ``on_entry(key, value,
        revision)`` (value None: deleted), forever; ``ready`` is set once the current ones are in.
        Restarts the watch (from the current values) if it fails, e.g. across a NATS restart."""
        async def feed(watcher: Any) -> None:
            async for e in watcher:
                if e is None:
                    if ready is not None:
                        ready.set()
                    continue
                deleted = e.operation in ("DEL", "PURGE")
                try:
                    on_entry(e.key, None if deleted else loads(e.value), e.revision)
                except Exception:  # noqa: BLE001 - a bad entry must not stop the watch
                    log.exception("%s %s: entry %s not applied", bucket, keys, e.key)

        while True:
            watcher = None
            try:
                watcher = await self.kv[bucket].watch(keys)
                reader = asyncio.ensure_future(feed(watcher))
                again = asyncio.ensure_future(self.next_reconnect())
                try:
                    await asyncio.wait({reader, again}, return_when=asyncio.FIRST_COMPLETED)
                finally:
                    for t in (reader, again):
                        t.cancel()
                    await asyncio.gather(reader, again, return_exceptions=True)
                if reader.done() and not reader.cancelled() and reader.exception() is not None:
                    raise reader.exception()  # type: ignore[misc]
                raise nats.errors.Error("watch ended or NATS reconnected")
            except asyncio.CancelledError:
                if watcher is not None:
                    with _quiet():
                        await asyncio.wait_for(watcher.stop(), 1)
                raise
            except Exception as e:  # noqa: BLE001 - NATS down, restarted: watch again
                log.debug("watch %s %s: %s: %s; again in 0.5 s", bucket, keys, type(e).__name__, e)
                if watcher is not None:
                    with _quiet():
                        await asyncio.wait_for(watcher.stop(), 1)
                await asyncio.sleep(0.5)


async def cancel_all(tasks: list[Any], what: str, timeout: float = 5.0) -> None:
    """Cancel ``tasks`` and wait for them (bounded): cancelled again while any still runs, since a
    cancellation can be lost (Python 3.11's ``asyncio.wait_for`` swallows one that arrives as its inner
    call completes, and a retrying loop then runs on); logged if some outlive ``timeout`` s."""
    pending = {t for t in tasks if t is not None and not t.done()}
    deadline = time.monotonic() + timeout
    while pending and time.monotonic() < deadline:
        for t in pending:
            t.cancel()
        _, pending = await asyncio.wait(pending, timeout=0.5)
    if pending:
        log.warning("%s: %d task(s) did not stop: %s", what, len(pending), ", ".join(t.get_name() for t in pending))
    for t in tasks:
        if t is not None and t.done() and not t.cancelled() and t.exception() is not None:
            log.debug("%s: task %s ended with %r", what, t.get_name(), t.exception())


class _quiet:
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: Any) -> bool:
        return exc[0] is not None and not issubclass(exc[0], asyncio.CancelledError)


def tel_subject(tile: tuple[int, int], drone_id: str) -> str:
    return f"{TEL}.{tile[0]}.{tile[1]}.{key_of(drone_id)}"


def tile_subjects(tile: tuple[int, int]) -> str:
    return f"{TEL}.{tile[0]}.{tile[1]}.>"


@dataclass
class PlanRecord:
    """``plan.<id>`` in the drones bucket: the plan the drone flies (its own frame, plan s), its rank
    and revision. ``registration``: a random id per registration (the stale-revision guard);
    ``slot``: the cycle slot (UNIX s // tau) of the last revision (one revision per drone per cycle)."""

    id: str
    priority: int
    max_speed: float
    origin: dict[str, float] | None
    epoch: float
    waypoints: list[list[float]]
    revision: int
    registration: int
    registered_at: float
    source: str = "register"  # register | revision
    reason: dict[str, Any] | None = None
    issued_at: float | None = None
    slot: int | None = None
    declared: dict[str, Any] = field(default_factory=dict)
    overridden: list[dict[str, Any]] = field(default_factory=list)
    history: list[list[Any]] = field(default_factory=list)  # [[revision, issued_at]] of revisions, last 32
    px4_limits: dict[str, float] = field(default_factory=dict)  # the authority's PX4 limits for it (hub.auth)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "PlanRecord":
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


@dataclass
class LinkRecord:
    """``link.<id>`` in the drones bucket: which gateway holds the drone's link (if any), its acks,
    and its last sample when the link closed (hub frame of the cluster, UNIX s)."""

    id: str
    registration: int
    gateway: str
    connected: bool
    since: float
    left_at: float | None = None
    acks: dict[str, list[Any]] = field(default_factory=dict)  # revision -> [acked_at, accepted]
    last: list[float] | None = None  # [time, x, y, z, vx, vy, vz, schedule_offset, revision, in_air] (sample_of)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "LinkRecord":
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})
