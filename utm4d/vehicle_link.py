"""One drone over MAVSDK 4.x (``mavsdk.asyncio``), plus the ENU <-> NED frame conversion.

:class:`VehicleLink` owns one ``Mavsdk`` instance, its plugin objects (kept referenced: a
collected ``OffboardAsync`` stops MAVSDK's setpoint stream) and the tasks consuming telemetry
subscriptions (cancelled and awaited on :meth:`VehicleLink.close`, since subscriptions do not end
on ``destroy()``). Every MAVSDK call runs in the loop's default executor; calls still waiting for
an ACK are awaited before ``destroy()`` (destroying under them hangs the loop).

:class:`FrameTransform` maps the vehicle's local NED frame (origin: its geodetic home, less the
home's local offset) onto the plan's local ENU frame (origin: the plan's ``origin``) through ECEF
with pymap3d; both are rigid, so it is an exact rotation + translation computed once.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import math
import weakref
from dataclasses import dataclass
from typing import Any, Awaitable, Callable

import numpy as np
import pymap3d

log = logging.getLogger("utm4d.fly")

DEFAULT_CONNECT = "udpin://0.0.0.0:14540"  # PX4 SITL's offboard-API port, instance 0
TAKEOFF_ACCEPT_M = 1.5  # m short of the take-off altitude at which PX4's switch to HOLD ends it
WORKERS_PER_DRONE = 6  # executor threads one drone may occupy at once (setpoint + actions + getters)


class VehicleError(RuntimeError):
    """A vehicle refused or failed a step of the flight (message says which)."""


class VehicleTimeout(VehicleError):
    """No healthy, armable vehicle within the timeout (CLI exit code 3)."""


class LinkLost(VehicleError):
    """Telemetry stopped for longer than the allowed time."""


# ---------------------------------------------------------------------------- frames


def _lla(origin: Any) -> tuple[float, float, float]:
    if hasattr(origin, "lat"):
        return float(origin.lat), float(origin.lon), float(getattr(origin, "alt", 0.0))
    lat, lon, alt = origin
    return float(lat), float(lon), float(alt)


@dataclass(frozen=True)
class FrameTransform:
    """Vehicle local NED (m) <-> plan local ENU (m): ``p_enu = R @ p_ned + offset``."""

    rotation: np.ndarray  # (3, 3) NED vector -> plan ENU vector
    offset: np.ndarray  # (3,) plan ENU position of the vehicle's NED origin, m

    @classmethod
    def identity(cls) -> "FrameTransform":
        """Plan in the vehicle's own local frame (a plan without an origin): ENU = swapped NED."""
        r = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
        return cls(r, np.zeros(3))

    @classmethod
    def from_geodetic(cls, ned_origin: Any, plan_origin: Any | None) -> "FrameTransform":
        """``ned_origin``: lat, lon (deg), alt (m) of the vehicle's local NED origin;
        ``plan_origin``: the plan's ENU origin (an ``Origin`` or a lat, lon, alt tuple), or None
        when the plan is written in the vehicle's own local frame."""
        if plan_origin is None:
            return cls.identity()
        lat0, lon0, h0 = _lla(ned_origin)
        lat1, lon1, h1 = _lla(plan_origin)
        offset = np.array(pymap3d.geodetic2enu(lat0, lon0, h0, lat1, lon1, h1), dtype=float)
        # columns: images of the NED unit vectors (north, east, down) in the plan's ENU frame
        cols = []
        for e, n, u in ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0)):
            x, y, z = pymap3d.enu2uvw(e, n, u, lat0, lon0)
            cols.append(pymap3d.uvw2enu(x, y, z, lat1, lon1))
        return cls(np.array(cols, dtype=float).T, offset)

    def ned_to_enu(self, p_ned: np.ndarray) -> np.ndarray:
        """Positions (..., 3) vehicle NED m -> plan ENU m."""
        return np.asarray(p_ned, dtype=float) @ self.rotation.T + self.offset

    def enu_to_ned(self, p_enu: np.ndarray) -> np.ndarray:
        """Positions (..., 3) plan ENU m -> vehicle NED m."""
        return (np.asarray(p_enu, dtype=float) - self.offset) @ self.rotation

    def vel_ned_to_enu(self, v_ned: np.ndarray) -> np.ndarray:
        """Velocities (..., 3) NED m/s -> plan ENU m/s (rotation only)."""
        return np.asarray(v_ned, dtype=float) @ self.rotation.T

    def vel_enu_to_ned(self, v_enu: np.ndarray) -> np.ndarray:
        return np.asarray(v_enu, dtype=float) @ self.rotation


def ned_origin_of(home_lla: tuple[float, float, float], home_local_ned=(0.0, 0.0, 0.0)) -> tuple[float, float, float]:
    """Geodetic origin of the local NED frame, from HOME_POSITION's geodetic and local position."""
    n, e, d = (float(v) for v in home_local_ned)
    if not all(math.isfinite(v) for v in (n, e, d)) or (n == 0.0 and e == 0.0 and d == 0.0):
        return tuple(float(v) for v in home_lla)  # type: ignore[return-value]
    lat, lon, alt = pymap3d.ned2geodetic(-n, -e, -d, *home_lla)
    return float(lat), float(lon), float(alt)


# ---------------------------------------------------------------------------- executor

_sized: "weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, int]" = weakref.WeakKeyDictionary()


def ensure_executor(drones: int, loop: asyncio.AbstractEventLoop | None = None) -> None:
    """Give the loop a default executor large enough for ``drones`` vehicles (MAVSDK runs every
    call there; an undersized pool serialises the drones' setpoints behind slow ACKs)."""
    loop = loop or asyncio.get_running_loop()
    workers = max(8, WORKERS_PER_DRONE * drones + 4)
    if _sized.get(loop, 0) >= workers:
        return
    old = getattr(loop, "_default_executor", None)  # the smaller pool, if the loop made one
    loop.set_default_executor(concurrent.futures.ThreadPoolExecutor(workers, thread_name_prefix="mavsdk"))
    _sized[loop] = workers
    if old is not None:
        old.shutdown(wait=False)  # its running calls finish; its idle threads exit


def normalise_url(url: str) -> str:
    """Accept ``udpin://0.0.0.0:P``/``udpin://127.0.0.1:P``; reject MAVSDK's invalid
    ``udpin://:P`` with a clear message; ``udp://:P`` is MAVSDK 1.x syntax for the same."""
    if url.startswith("udpin://:"):
        return "udpin://0.0.0.0:" + url[len("udpin://:"):]
    if url.startswith("udp://:"):
        return "udpin://0.0.0.0:" + url[len("udp://:"):]
    return url


# ---------------------------------------------------------------------------- the link


@dataclass
class Telemetry:
    """Latest vehicle state (NED, m, m/s) and when it arrived (loop time, s)."""

    position_ned: np.ndarray | None = None
    velocity_ned: np.ndarray | None = None
    stamp: float = -math.inf
    flight_mode: str = "UNKNOWN"
    armed: bool = False
    landed_state: str = "UNKNOWN"
    health: Any = None
    home: Any = None
    connected: bool = False
    status_text: str = ""


class VehicleLink:
    """One drone through MAVSDK. Use ``async with VehicleLink(url) as v: await v.connect(...)``."""

    def __init__(self, url: str = DEFAULT_CONNECT, *, name: str = "drone"):
        self.url = normalise_url(url)
        self.name = name
        self.telemetry = Telemetry()
        self._mavsdk: Any = None
        self._system: Any = None
        self.action: Any = None
        self.offboard: Any = None
        self.telem: Any = None
        self._tasks: list[asyncio.Task] = []
        self._inflight: set[asyncio.Task] = set()
        self._changed = asyncio.Event()
        self.offboard_streaming = False

    async def __aenter__(self) -> "VehicleLink":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    # ------------------------------------------------------------ calls into MAVSDK
    async def _call(self, coro: Awaitable[Any]) -> Any:
        """Run one MAVSDK call so that close() can wait for it even if our caller is cancelled."""
        task = asyncio.ensure_future(coro)
        self._inflight.add(task)
        task.add_done_callback(self._inflight.discard)
        return await asyncio.shield(task)

    # ------------------------------------------------------------ connect
    async def connect(self, timeout_s: float = 30.0, *, drones_in_process: int = 1) -> None:
        """Discover the autopilot and wait until it is healthy and armable, or raise
        :class:`VehicleTimeout` after ``timeout_s`` seconds."""
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        ensure_executor(drones_in_process)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            await self._call(self._mavsdk.add_any_connection(self.url))
        except Exception as e:
            raise VehicleError(f"{self.name}: cannot open {self.url}: {e}") from None
        system = await self._mavsdk.first_autopilot(timeout_s=max(0.1, deadline - loop.time()))
        if system is None:
            raise VehicleTimeout(f"{self.name}: no vehicle found on {self.url} within {timeout_s:g} s")
        self._system = system
        self.action = ActionAsync(system)
        self.offboard = OffboardAsync(system)
        self.telem = TelemetryAsync(system)
        self._start_subscriptions()
        log.info("%s: autopilot found on %s (sysid %d)", self.name, self.url, await system.get_system_id())
        try:
            await self.wait_for(self._ready, max(0.1, deadline - loop.time()))
        except asyncio.TimeoutError:
            h = self.telemetry.health
            what = "no health report" if h is None else ", ".join(
                k for k, v in vars(h).items() if v is False) or "no home position"
            raise VehicleTimeout(f"{self.name}: vehicle on {self.url} not healthy and armable within "
                                 f"{timeout_s:g} s ({what})") from None

    def _ready(self) -> bool:
        t, h = self.telemetry, self.telemetry.health
        return (h is not None and h.is_armable and h.is_local_position_ok and h.is_global_position_ok
                and t.home is not None and t.position_ned is not None)

    def _start_subscriptions(self) -> None:
        t = self.telemetry
        loop = asyncio.get_running_loop()

        def on_pv(pv):
            p, v = pv.position, pv.velocity
            t.position_ned = np.array([p.north_m, p.east_m, p.down_m])
            t.velocity_ned = np.array([v.north_m_s, v.east_m_s, v.down_m_s])
            t.stamp = loop.time()

        def setter(attr: str, conv: Callable[[Any], Any] = lambda x: x):
            def f(value):
                setattr(t, attr, conv(value))
            return f

        subs = [
            (self.telem.subscribe_position_velocity_ned, on_pv),
            (self.telem.subscribe_flight_mode, setter("flight_mode", lambda m: m.name)),
            (self.telem.subscribe_armed, setter("armed", bool)),
            (self.telem.subscribe_landed_state, setter("landed_state", lambda s: s.name)),
            (self.telem.subscribe_health, setter("health")),
            (self.telem.subscribe_home, setter("home")),
            (self.telem.subscribe_status_text, self._on_status_text),
            (self._system.is_connected_state, self._on_connected),
        ]
        for gen, handler in subs:
            self._tasks.append(asyncio.create_task(self._consume(gen, handler),
                                                   name=f"{self.name}-{gen.__name__}"))

    async def _consume(self, gen: Callable[[], Any], handler: Callable[[Any], None]) -> None:
        async for value in gen():
            handler(value)
            self._changed.set()

    def _on_status_text(self, st) -> None:
        self.telemetry.status_text = st.text
        log.info("%s: vehicle says: %s", self.name, st.text)

    def _on_connected(self, connected: bool) -> None:
        if connected != self.telemetry.connected:
            self.telemetry.connected = connected
            if not connected:
                log.warning("%s: MAVSDK reports the vehicle disconnected", self.name)

    async def wait_for(self, predicate: Callable[[], bool], timeout_s: float, what: str | None = None) -> None:
        """Wait until ``predicate()`` holds (re-checked on every telemetry update). On timeout:
        :class:`VehicleError` "``what`` not seen within ..." if ``what`` is given, else
        ``asyncio.TimeoutError``."""
        # Not asyncio.wait_for in the loop: Python 3.11's loses a cancellation that arrives as its
        # inner future completes (telemetry sets _changed 10-50 times a second), and this loop then
        # never ends: a cancelled flight hung its owner's teardown (seen on real PX4 in CI).
        # asyncio.wait and asyncio.timeout always let the cancellation through.
        try:
            async with asyncio.timeout(timeout_s):
                while not predicate():
                    self._changed.clear()
                    changed = asyncio.ensure_future(self._changed.wait())
                    try:
                        await asyncio.wait({changed}, timeout=0.25)
                    finally:
                        changed.cancel()
        except TimeoutError:
            if what is None:
                raise
            raise VehicleError(f"{self.name}: {what} not seen within {timeout_s:g} s") from None

    # ------------------------------------------------------------ geometry
    def frame(self, plan_origin: Any | None) -> FrameTransform:
        """The vehicle-NED -> plan-ENU transform through the vehicle's geodetic home."""
        h = self.telemetry.home
        if plan_origin is None:
            return FrameTransform.identity()
        if h is None or not math.isfinite(h.latitude_deg):
            raise VehicleError(f"{self.name}: vehicle reported no home position")
        origin = ned_origin_of((h.latitude_deg, h.longitude_deg, h.absolute_altitude_m),
                               (h.local_north_m, h.local_east_m, h.local_down_m))
        return FrameTransform.from_geodetic(origin, plan_origin)

    # ------------------------------------------------------------ actions
    async def arm(self) -> None:
        from mavsdk.asyncio.plugins.action import ActionError
        try:
            await self._call(self.action.arm())
        except ActionError as e:
            raise VehicleError(f"{self.name}: arming refused: {e.result.name}") from None
        await self.wait_for(lambda: self.telemetry.armed, 5.0, "armed state")

    async def takeoff(self, altitude_m: float, timeout_s: float = 60.0) -> None:
        """Take off to ``altitude_m`` above home and wait until there (in HOLD)."""
        from mavsdk.asyncio.plugins.action import ActionError
        try:
            await self._call(self.action.set_takeoff_altitude(float(altitude_m)))
            await self._call(self.action.takeoff())
        except ActionError as e:
            raise VehicleError(f"{self.name}: takeoff refused: {e.result.name}") from None
        t = self.telemetry
        # the landed state (EXTENDED_SYS_STATE, 5 Hz) leaves TAKING_OFF when the takeoff is done;
        # the flight mode comes with the 1 Hz HEARTBEAT and may still show the old one. PX4's
        # take-off altitude is above home, whose local NED z is not always 0 (EKF height drift
        # before arming): measured from there. PX4 may also end its take-off (AUTO.TAKEOFF -> HOLD)
        # short of the target by its acceptance radius, and hold there
        loop = asyncio.get_running_loop()
        since = loop.time()

        def done() -> bool:
            if t.position_ned is None or t.landed_state != "IN_AIR":
                return False
            alt = self.home_down() - float(t.position_ned[2])
            return alt >= altitude_m - 0.3 or (t.flight_mode == "HOLD" and alt >= altitude_m - TAKEOFF_ACCEPT_M
                                               and loop.time() - since > 3.0)

        await self.wait_for(done, timeout_s, f"takeoff to {altitude_m:.1f} m")

    def home_down(self) -> float:
        """The home position's local NED down coordinate (m; 0 when unknown)."""
        h = self.telemetry.home
        d = getattr(h, "local_down_m", 0.0) if h is not None else 0.0
        return float(d) if d is not None and math.isfinite(d) else 0.0

    async def start_offboard_position(self, position_ned: np.ndarray) -> None:
        """Stream a position setpoint, then switch to offboard and wait for the mode."""
        await self.set_position_ned(position_ned)
        await asyncio.sleep(0.1)  # let MAVSDK's 20 Hz stream run before asking for the mode
        await self.start_offboard()

    async def start_offboard(self) -> None:
        """Switch to offboard (a setpoint must already stream) and wait for the flight mode:
        ``offboard.is_active()`` only says that MAVSDK streams, not what the vehicle does."""
        from mavsdk.asyncio.plugins.offboard import OffboardError
        try:
            await self._call(self.offboard.start())
        except OffboardError as e:
            raise VehicleError(f"{self.name}: offboard refused: {e.result.name}") from None
        await self.wait_for(lambda: self.telemetry.flight_mode == "OFFBOARD", 5.0, "offboard flight mode")

    async def set_position_ned(self, position_ned: np.ndarray, yaw_deg: float = 0.0) -> None:
        from mavsdk.asyncio.plugins.offboard import PositionNedYaw
        n, e, d = (float(v) for v in position_ned)
        await self._call(self.offboard.set_position_ned(PositionNedYaw(n, e, d, yaw_deg)))
        self.offboard_streaming = True

    async def set_velocity_ned(self, velocity_ned: np.ndarray, yaw_deg: float = 0.0) -> None:
        from mavsdk.asyncio.plugins.offboard import VelocityNedYaw
        n, e, d = (float(v) for v in velocity_ned)
        await self._call(self.offboard.set_velocity_ned(VelocityNedYaw(n, e, d, yaw_deg)))
        self.offboard_streaming = True

    async def set_position_velocity_ned(self, position_ned: np.ndarray, velocity_ned: np.ndarray,
                                        acceleration_ned: np.ndarray | None = None,
                                        yaw_deg: float = 0.0) -> None:
        """A trajectory setpoint: NED position (m) with velocity (m/s) and optionally acceleration
        (m/s^2) feed-forward; PX4's position controller tracks it on board."""
        from mavsdk.asyncio.plugins.offboard import AccelerationNed, PositionNedYaw, VelocityNedYaw
        n, e, d = (float(x) for x in position_ned)
        vn, ve, vd = (float(x) for x in velocity_ned)
        pos, vel = PositionNedYaw(n, e, d, yaw_deg), VelocityNedYaw(vn, ve, vd, yaw_deg)
        if acceleration_ned is None:
            await self._call(self.offboard.set_position_velocity_ned(pos, vel))
        else:
            an, ae, ad = (float(x) for x in acceleration_ned)
            await self._call(self.offboard.set_position_velocity_acceleration_ned(pos, vel, AccelerationNed(an, ae, ad)))
        self.offboard_streaming = True

    async def hold(self) -> None:
        """Leave offboard into hold (stops MAVSDK's setpoint stream)."""
        from mavsdk.asyncio.plugins.action import ActionError
        from mavsdk.asyncio.plugins.offboard import OffboardError
        try:
            if self.offboard_streaming:
                self.offboard_streaming = False
                await self._call(self.offboard.stop())
            else:
                await self._call(self.action.hold())
        except (OffboardError, ActionError) as e:
            log.warning("%s: hold: %s", self.name, e)

    async def land(self, timeout_s: float = 90.0) -> None:
        """Land and wait until on the ground and disarmed."""
        from mavsdk.asyncio.plugins.action import ActionError
        try:
            await self._call(self.action.land())
        except ActionError as e:
            raise VehicleError(f"{self.name}: land refused: {e.result.name}") from None
        t = self.telemetry
        await self.wait_for(lambda: t.landed_state == "ON_GROUND" and not t.armed, timeout_s,
                            "landed and disarmed")

    # ------------------------------------------------------------ shutdown
    async def close(self) -> None:
        """Cancel the subscription tasks, wait for calls awaiting ACKs, then destroy MAVSDK."""
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            try:
                await task
            except (asyncio.CancelledError, Exception):
                pass
        self._tasks.clear()
        if self._inflight:
            await asyncio.wait(set(self._inflight), timeout=10.0)
        self.action = self.offboard = self.telem = None
        self._system = None
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None
