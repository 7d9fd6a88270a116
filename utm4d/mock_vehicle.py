"""Mocked PX4 multicopter speaking MAVLink 2 over UDP (``utm4d sim``).

What MAVSDK can see of a PX4 SITL instance, reproduced with pymavlink's encoder/decoder on an
asyncio datagram endpoint (no blocking sockets, so several mocks share one event loop with the
hub and the ``fly`` tasks):

- instance ``i`` streams to ``127.0.0.1:base_port + i`` with system id ``i + 1``, like PX4 SITL's
  offboard-API link; MAVSDK finds it with ``udpin://0.0.0.0:<port>``;
- HEARTBEAT as a PX4 quadrotor with PX4 custom modes (main << 16 | sub << 24), SYS_STATUS with
  the pre-arm-check bit (MAVSDK's ``is_armable``), EXTENDED_SYS_STATE, ATTITUDE,
  LOCAL_POSITION_NED, GLOBAL_POSITION_INT, GPS_RAW_INT, HOME_POSITION, AUTOPILOT_VERSION at
  PX4-like rates (ATTITUDE and GLOBAL_POSITION_INT slower: see DEFAULT_RATES);
  SET_MESSAGE_INTERVAL / REQUEST_MESSAGE honoured; PARAM_SET echoed;
- COMMAND_LONG arm/disarm, takeoff, land, DO_SET_MODE with PX4's COMMAND_ACK results;
- SET_POSITION_TARGET_LOCAL_NED (type_mask honoured); offboard refused unless setpoints already
  stream, and the COM_OF_LOSS_T failsafe to hold; land detection and auto-disarm.

The vehicle itself is the shared :class:`utm4d.vehicle_model.VehicleModel` (ENU), integrated in
real time at 100 Hz; this module converts between its ENU frame and MAVLink's local NED, whose
origin is the vehicle's own home on the ground (as on a PX4 that booted there).
"""

from __future__ import annotations

import asyncio
import logging
import math
from dataclasses import dataclass, field, replace
from typing import Any, Sequence

import numpy as np
import pymap3d
from pymavlink.dialects.v20 import common as mavlink

from .options import parse_number_options
from .vehicle_model import PX4_PARAMETERS, PX4Params, VehicleModel

log = logging.getLogger("utm4d.sim")

DEFAULT_BASE_PORT = 14540  # PX4 SITL's offboard-API port for instance 0
DEFAULT_HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL's default home (lat deg, lon deg, alt m)
PHYSICS_DT = 0.01  # s, model integration step in real time (100 Hz)
MAX_CATCH_UP = 0.25  # s, most physics time integrated after a stalled event loop
GEODETIC_PIVOT_M = 20.0  # m (|dn| + |de| + |dd|) from the last exact geodetic conversion

# PX4 custom modes: custom_mode = main << 16 | sub << 24
PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO = 1, 2, 3, 4
PX4_MAIN_ACRO, PX4_MAIN_OFFBOARD, PX4_MAIN_STABILIZED = 5, 6, 7
PX4_SUB_READY, PX4_SUB_TAKEOFF, PX4_SUB_LOITER, PX4_SUB_MISSION = 1, 2, 3, 4
PX4_SUB_RTL, PX4_SUB_LAND = 5, 6

#: the mock's flight modes and their PX4 (main, sub) custom mode
MODES: dict[str, tuple[int, int]] = {
    "HOLD": (PX4_MAIN_AUTO, PX4_SUB_LOITER),
    "TAKEOFF": (PX4_MAIN_AUTO, PX4_SUB_TAKEOFF),
    "LAND": (PX4_MAIN_AUTO, PX4_SUB_LAND),
    "OFFBOARD": (PX4_MAIN_OFFBOARD, 0),
    "POSCTL": (PX4_MAIN_POSCTL, 0),
    "RTL": (PX4_MAIN_AUTO, PX4_SUB_RTL),
}

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (set = ignore)
_IGNORE_POS = 0b111
_IGNORE_VEL = 0b111000
_IGNORE_ACC = 0b111000000
_IGNORE_YAW = 1024
_FORCE_DISARM_MAGIC = 21196.0  # PX4's "force" value in MAV_CMD_COMPONENT_ARM_DISARM param2

_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
)

_CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
PX4_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # v1.15.0 official

#: default stream rates (Hz), close to PX4's "onboard" MAVLink mode except ATTITUDE and
#: GLOBAL_POSITION_INT, which PX4 streams at 50-100 Hz and utm4d never reads (it flies on
#: LOCAL_POSITION_NED): at 50 Hz they cost every mocked flight half its CPU in MAVSDK's processing
#: (``utm4d demo --scenario 2``: 57 -> 31 CPU-s); a client may ask for more (SET_MESSAGE_INTERVAL).
#: message id -> (name, Hz)
DEFAULT_RATES: dict[int, tuple[str, float]] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: ("HEARTBEAT", 1.0),
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: ("SYS_STATUS", 5.0),
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: ("EXTENDED_SYS_STATE", 5.0),
    mavlink.MAVLINK_MSG_ID_ATTITUDE: ("ATTITUDE", 10.0),  # PX4: 50-100 Hz (see above)
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: ("LOCAL_POSITION_NED", 30.0),
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: ("GLOBAL_POSITION_INT", 10.0),  # PX4: 50 Hz
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: ("GPS_RAW_INT", 5.0),
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: ("HOME_POSITION", 0.5),
    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: ("AUTOPILOT_VERSION", 0.0),
}

#: extra PX4 parameters the mock knows besides :class:`PX4Params` (name -> default)
EXTRA_PARAMS: dict[str, float] = {
    "COM_DISARM_LAND": 2.0,  # s on the ground after landing before auto-disarm
    "COM_DISARM_PRFLT": 10.0,  # s armed on the ground without takeoff before auto-disarm
    "MPC_LAND_ALT1": 10.0,  # m, above: descend at MPC_Z_VEL_MAX_DN
    "MPC_LAND_ALT2": 5.0,  # m, below: descend at MPC_LAND_SPEED
    "MPC_LAND_ALT3": 1.0,  # m, below: descend at MPC_LAND_CRWL
    "MPC_LAND_CRWL": 0.3,  # m/s, the last metre of a landing
    "NAV_ACC_RAD": 2.0,
    "COM_FAIL_ACT_T": 5.0,  # s a failsafe holds before its action (RTL: the climb)
    "RTL_RETURN_ALT": 30.0,  # m above home, the RTL climb (PX4's multicopter default, rc.mc_defaults)
    "MPC_XY_CRUISE": 5.0,  # m/s, RTL horizontal speed
}
#: s from the land detector's ON_GROUND to the auto-disarm, less than COM_DISARM_LAND: PX4's
#: detector reports ON_GROUND about a second after its "maybe landed" starts the disarm timer
#: (PX4 SITL: disarmed 1.0 s after ON_GROUND with COM_DISARM_LAND 2 s)
LAND_DETECT_LAG = 1.0


def _exposed(name: str) -> bool:
    """Whether the mock shows the :class:`PX4Params` field ``name`` as a PX4 parameter: only the
    fields PX4 has (:data:`PX4_PARAMETERS`), not the model's own terms (dead times, lags, delays,
    anti-windup, the disturbances, the hold wander, the EKF drift)."""
    return name in PX4_PARAMETERS


def parse_params(items: Sequence[str] | None) -> tuple[PX4Params, dict[str, float]]:
    """``NAME=VALUE`` texts (``utm4d sim --param``) as the ``params`` and ``extra_params`` of
    :func:`fleet_configs`: any parameter the mock shows (of :class:`PX4Params` or EXTRA_PARAMS),
    ValueError naming the text."""
    def refuse(key: str) -> str | None:
        known = key in EXTRA_PARAMS or (key in PX4Params.__dataclass_fields__ and _exposed(key))
        return None if known else f"the mock has no parameter {key!r}"

    values = parse_number_options("--param", items, refuse)
    model = {k: v for k, v in values.items() if k not in EXTRA_PARAMS}
    return replace(PX4Params(), **model), {k: v for k, v in values.items() if k in EXTRA_PARAMS}


def ned_to_enu(v: np.ndarray) -> np.ndarray:
    """Swap a local NED vector (north, east, down) to ENU (east, north, up); also the inverse."""
    v = np.asarray(v, dtype=float)
    return np.array([v[1], v[0], -v[2]])


enu_to_ned = ned_to_enu  # the swap is its own inverse


@dataclass
class MockConfig:
    """One mocked vehicle: instance index, where it sends, where it stands, its disturbances."""

    instance: int = 0
    home: tuple[float, float, float] = DEFAULT_HOME  # lat deg, lon deg, alt m (ground)
    target_host: str = "127.0.0.1"
    target_port: int | None = None  # default DEFAULT_BASE_PORT + instance
    local_port: int = 0  # own UDP port (0 = any free one)
    sysid: int | None = None  # default instance + 1, as PX4 SITL
    params: PX4Params = field(default_factory=PX4Params)
    wind_mps: float = 0.0
    noise_m: float = 0.0
    seed: int | None = None
    armable_after_s: float = 1.0  # s after start before pre-arm checks pass (PX4 SITL: ~5 s)
    rates: dict[int, float] = field(default_factory=dict)  # msg id -> Hz overrides
    name: str | None = None
    #: overrides of EXTRA_PARAMS (name -> value; e.g. a quicker MPC_LAND_CRWL for tests that
    #: check plumbing, not flight figures); a name the mock does not know is a ValueError
    extra_params: dict[str, float] = field(default_factory=dict)

    @property
    def port(self) -> int:
        return self.target_port if self.target_port is not None else DEFAULT_BASE_PORT + self.instance

    @property
    def system_id(self) -> int:
        return self.sysid if self.sysid is not None else self.instance + 1


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, owner: "MockVehicle"):
        self.owner = owner

    def datagram_received(self, data: bytes, addr) -> None:
        self.owner._datagram(data, addr)

    def error_received(self, exc: Exception) -> None:  # ICMP unreachable etc.: nobody listens yet
        pass


class _Setpoint:
    """Last SET_POSITION_TARGET_LOCAL_NED: NED position / velocity / acceleration (None = ignored),
    yaw (rad)."""

    __slots__ = ("time", "position", "velocity", "yaw", "acceleration")

    def __init__(self, t: float, position, velocity, yaw, acceleration=None):
        self.time, self.position, self.velocity, self.yaw = t, position, velocity, yaw
        self.acceleration = acceleration  # NED m/s^2 feed-forward, or None


class MockVehicle:
    """A mocked PX4 quadrotor on one UDP port. Owned by the caller: ``await start()`` /
    ``await stop()`` (or ``async with``)."""

    def __init__(self, config: MockConfig | None = None, **kwargs: Any):
        self.config = config or MockConfig(**kwargs)
        c = self.config
        self.sysid = c.system_id
        self.compid = mavlink.MAV_COMP_ID_AUTOPILOT1
        self.label = c.name or f"vehicle {self.sysid}"
        self.home = tuple(float(v) for v in c.home)
        self.model = VehicleModel(c.params, position=(0.0, 0.0, 0.0), wind_mps=c.wind_mps,
                                  noise_m=c.noise_m, seed=c.seed)
        self.params: dict[str, tuple[float, int]] = {}
        for name, value in vars(c.params).items():
            if _exposed(name):
                self.params[name] = (float(value), mavlink.MAV_PARAM_TYPE_REAL32)
        unknown = sorted(set(c.extra_params) - set(EXTRA_PARAMS))
        if unknown:
            raise ValueError(f"{self.label}: extra_params: unknown parameter(s) {', '.join(unknown)}")
        for name, value in {**EXTRA_PARAMS, **c.extra_params}.items():
            self.params.setdefault(name, (float(value), mavlink.MAV_PARAM_TYPE_REAL32))
        self._param_names = sorted(self.params)
        # state
        self.armed = False
        self.mode = "HOLD"
        self._mode_since = 0.0  # s (mock clock) when the mode began
        self._failsafe_from_offboard = False  # the mode is an offboard-loss failsafe
        self.landed_state = mavlink.MAV_LANDED_STATE_ON_GROUND
        self.link_up = True  # tests: False drops all traffic both ways (a link loss)
        self._yaw = 0.0  # rad, NED heading
        self._setpoint: _Setpoint | None = None
        self._sp_count = 0
        self._hold_sp: np.ndarray | None = None  # ENU m
        self._takeoff_alt = 0.0  # m above home
        self._armed_at = 0.0
        self._ground_since: float | None = None
        self._low_since: float | None = None
        self._took_off = False
        self._acc_enu = np.zeros(3)
        self._prev_vel = np.zeros(3)
        self._intervals: dict[int, float] = {}  # msg id -> s (0 = off)
        for mid, (_, hz) in DEFAULT_RATES.items():
            hz = c.rates.get(mid, hz)
            self._intervals[mid] = 1.0 / hz if hz > 0 else 0.0
        self._next_due: dict[int, float] = {}
        self._transport: asyncio.DatagramTransport | None = None
        self._geo_pivot: tuple | None = None
        self._task: asyncio.Task | None = None
        self._t0 = 0.0
        self._gcs_seen: set[int] = set()
        self._mav = mavlink.MAVLink(self, srcSystem=self.sysid, srcComponent=self.compid)
        self._mav.robust_parsing = True
        self._rx = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=self.compid)
        self._rx.robust_parsing = True
        self.messages_received = 0

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        """Bind the UDP socket and start the 100 Hz physics + telemetry task."""
        if self._task is not None:
            raise RuntimeError("already started")
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(
            lambda: _Protocol(self), local_addr=("127.0.0.1" if self.config.target_host in
                                                 ("127.0.0.1", "localhost") else "0.0.0.0",
                                                 self.config.local_port))
        self._t0 = loop.time()
        now = self._t0
        for mid in self._intervals:
            self._next_due[mid] = now
        self._task = asyncio.create_task(self._run(), name=f"mock-{self.sysid}")
        log.info("[%s] up: sysid %d -> udp %s:%d, home %.7f, %.7f, %.1f m", self.label, self.sysid,
                 self.config.target_host, self.config.port, *self.home)

    async def stop(self) -> None:
        """Cancel and await the task, close the socket."""
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            try:
                await task
            except asyncio.CancelledError:
                pass
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    async def __aenter__(self) -> "MockVehicle":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    @property
    def local_port(self) -> int:
        assert self._transport is not None
        return self._transport.get_extra_info("sockname")[1]

    # ------------------------------------------------------------------ observable state
    @property
    def now(self) -> float:
        return asyncio.get_running_loop().time() - self._t0

    @property
    def position_ned(self) -> np.ndarray:
        """True position in the local NED frame (origin at home on the ground), m."""
        return enu_to_ned(self.model.position)

    @property
    def velocity_ned(self) -> np.ndarray:
        return enu_to_ned(self.model.velocity)

    @property
    def on_ground(self) -> bool:
        """What the land detector says (EXTENDED_SYS_STATE landed state ON_GROUND)."""
        return self.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND

    @property
    def armable(self) -> bool:
        return self._task is not None and self.now >= self.config.armable_after_s

    def geodetic(self, position_ned: np.ndarray) -> tuple[float, float, float]:
        """Local NED (m, origin at home) to lat, lon (deg), alt (m).

        pymap3d's exact conversion at a pivot within GEODETIC_PIVOT_M of the point, linear from
        there (error < 0.1 mm, well below MAVLink's 1e-7 deg = 1 cm): the exact one is iterative
        and was the mock's largest CPU cost at 50 Hz x 2 messages per vehicle."""
        n, e, d = (float(v) for v in position_ned)
        pv = self._geo_pivot
        if pv is None or abs(n - pv[0]) + abs(e - pv[1]) + abs(d - pv[2]) > GEODETIC_PIVOT_M:
            pv = self._geo_pivot = _geodetic_pivot((n, e, d), self.home)
        dn, de, dd = n - pv[0], e - pv[1], d - pv[2]
        j = pv[4]
        return tuple(pv[3][k] + j[k][0] * dn + j[k][1] * de + j[k][2] * dd for k in range(3))

    # ------------------------------------------------------------------ I/O
    def write(self, buf: bytes) -> None:
        """File-like sink for pymavlink's encoder: one datagram per message."""
        if self._transport is not None and self.link_up:
            self._transport.sendto(bytes(buf), (self.config.target_host, self.config.port))

    def _datagram(self, data: bytes, addr) -> None:
        if not self.link_up:
            return
        try:
            msgs = self._rx.parse_buffer(data) or []
        except Exception as e:  # a malformed packet must never take the vehicle down
            log.debug("[%s] bad packet from %s: %s", self.label, addr, e)
            return
        for msg in msgs:
            self.messages_received += 1
            try:
                self._handle(msg)
            except Exception:  # pragma: no cover - a bug here should be loud but not fatal
                log.exception("[%s] error handling %s", self.label, msg.get_type())

    # ------------------------------------------------------------------ main loop
    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        sim_time = loop.time()
        while True:
            await asyncio.sleep(PHYSICS_DT)
            now = loop.time()
            if now - sim_time > MAX_CATCH_UP:  # event loop stalled: do not integrate a huge step
                sim_time = now - MAX_CATCH_UP
            while sim_time + PHYSICS_DT <= now:
                self._physics(PHYSICS_DT)
                sim_time += PHYSICS_DT
            self._streams(now)

    def _streams(self, now: float) -> None:
        for mid, interval in self._intervals.items():
            if interval <= 0:
                continue
            due = self._next_due.get(mid, now)
            if now >= due:
                self._send_message(mid)
                due += interval
                self._next_due[mid] = due if due > now else now + interval

    # ------------------------------------------------------------------ vehicle logic
    def _set_mode(self, mode: str, why: str = "") -> None:
        self._failsafe_from_offboard = False
        if mode != self.mode:
            log.info("[%s] mode %s -> %s%s", self.label, self.mode, mode, f" ({why})" if why else "")
            self.mode = mode
            self._mode_since = self.now
        if mode in ("HOLD", "POSCTL", "RTL"):
            self._hold_sp = self.model.position.copy()

    def _set_armed(self, armed: bool, why: str) -> None:
        if armed != self.armed:
            self.armed = armed
            log.info("[%s] %s (%s)", self.label, "armed" if armed else "disarmed", why)
            self._statustext(mavlink.MAV_SEVERITY_INFO, f"{'Armed' if armed else 'Disarmed'} by {why}")
            if armed:
                self._armed_at = self.now
                self._took_off = False
                self._ground_since = None

    def _set_landed(self, state: int) -> None:
        if state != self.landed_state:
            names = {0: "UNDEFINED", 1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}
            log.info("[%s] landed state %s -> %s", self.label, names[self.landed_state], names[state])
            self.landed_state = state

    def _offboard_signal_ok(self) -> bool:
        """PX4 only enters / stays in offboard while setpoints arrive within COM_OF_LOSS_T."""
        sp = self._setpoint
        return sp is not None and self.now - sp.time <= self.params["COM_OF_LOSS_T"][0]

    def _physics(self, dt: float) -> None:
        m = self.model
        pos = m.position
        if self.mode == "OFFBOARD" and self.armed and not self._offboard_signal_ok():
            # PX4 SITL (no RC): offboard loss -> AUTO.RTL, holding COM_FAIL_ACT_T s first; a
            # disarmed vehicle on the ground stays in offboard without setpoints
            log.warning("[%s] offboard setpoints lost for > %.1f s: failsafe", self.label,
                        self.params["COM_OF_LOSS_T"][0])
            self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe: no offboard, return")
            self._set_mode("RTL", "offboard loss failsafe")
            self._failsafe_from_offboard = True
        if not self.armed:
            if self.landed_state != mavlink.MAV_LANDED_STATE_ON_GROUND:  # forced disarm in the air
                m.step(dt, velocity_sp=np.array([0.0, 0.0, -self.model.params.MPC_Z_VEL_MAX_DN]))
            self._update_landed()
            return
        par = m.params
        mode = self.mode
        if mode == "OFFBOARD":
            sp = self._setpoint
            assert sp is not None
            vel = None if sp.velocity is None else ned_to_enu(sp.velocity)
            p = None if sp.position is None else ned_to_enu(sp.position)
            acc = None if sp.acceleration is None else ned_to_enu(sp.acceleration)
            if sp.yaw is not None and math.isfinite(sp.yaw):
                self._yaw = sp.yaw
            m.step(dt, velocity_sp=vel, position_sp=p, acceleration_sp=acc, offboard=True)
        elif mode == "TAKEOFF":
            hx, hy = (self._hold_sp if self._hold_sp is not None else pos)[:2]
            climb = min(par.MPC_TKO_SPEED, max(0.3, par.MPC_Z_P * (self._takeoff_alt - pos[2])))
            m.step(dt, velocity_sp=np.array([par.MPC_XY_P * (hx - pos[0]),
                                             par.MPC_XY_P * (hy - pos[1]), climb]))
            if m.position[2] >= self._takeoff_alt - 0.1:
                self._set_mode("HOLD", "takeoff done")
                self._hold_sp = np.array([hx, hy, self._takeoff_alt])
        elif mode == "RTL":
            self._rtl(dt)
        elif mode == "LAND" and self.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND:
            pass  # touched down: motors idle until the auto-disarm
        elif mode == "LAND":
            hx, hy = (self._hold_sp if self._hold_sp is not None else pos)[:2]
            alt1, alt2 = self.params["MPC_LAND_ALT1"][0], self.params["MPC_LAND_ALT2"][0]
            frac = float(np.clip((pos[2] - alt2) / max(alt1 - alt2, 1e-6), 0.0, 1.0))
            down = par.MPC_LAND_SPEED + frac * (par.MPC_Z_VEL_MAX_DN - par.MPC_LAND_SPEED)
            if pos[2] < self.params["MPC_LAND_ALT3"][0]:  # the last metre: crawl
                down = min(down, self.params["MPC_LAND_CRWL"][0])
            m.step(dt, velocity_sp=np.array([par.MPC_XY_P * (hx - pos[0]),
                                             par.MPC_XY_P * (hy - pos[1]), -down]))
        else:  # HOLD / POSCTL: hold where the mode began
            if self._hold_sp is None:
                self._hold_sp = pos.copy()
            if self.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND and self._hold_sp[2] <= 0.3:
                pass  # armed on the ground holding: motors idle, stay put
            else:
                m.step(dt, position_sp=self._hold_sp)
        v = m.velocity
        self._acc_enu = 0.8 * self._acc_enu + 0.2 * (v - self._prev_vel) / dt
        self._prev_vel = v.copy()
        self._update_landed()

    def _rtl(self, dt: float) -> None:
        """PX4's return: hold COM_FAIL_ACT_T s (a failsafe's delay; an offboard-loss failsafe whose
        setpoints come back within it returns to offboard, as PX4 SITL does), climb to
        RTL_RETURN_ALT (or stay higher if it already was: PX4 does not descend to it), fly home at
        MPC_XY_CRUISE, land there."""
        m, par = self.model, self.model.params
        pos = m.position
        if self.now - self._mode_since < self.params["COM_FAIL_ACT_T"][0]:
            if self._failsafe_from_offboard and self._offboard_signal_ok():
                self._set_mode("OFFBOARD", "offboard setpoints back within the failsafe delay")
                return
            m.step(dt, position_sp=self._hold_sp)
            return
        ret = max(self.params["RTL_RETURN_ALT"][0], float(self._hold_sp[2]))  # _hold_sp: where RTL began
        home_xy = np.zeros(2)
        to_home = home_xy - pos[:2]
        d = float(np.linalg.norm(to_home))
        if pos[2] < ret - 0.5 and d > self.params["NAV_ACC_RAD"][0]:
            m.step(dt, velocity_sp=np.array([0.0, 0.0, min(par.MPC_Z_VEL_MAX_UP, par.MPC_Z_P * (ret - pos[2]))]))
        elif d > self.params["NAV_ACC_RAD"][0]:
            v = to_home / d * min(self.params["MPC_XY_CRUISE"][0], par.MPC_XY_P * d)
            m.step(dt, velocity_sp=np.array([v[0], v[1], par.MPC_Z_P * (ret - pos[2])]))
        else:
            self._hold_sp = np.array([0.0, 0.0, pos[2]])
            self._set_mode("LAND", "return: home reached")

    def _update_landed(self) -> None:
        """PX4-like land detector: on the ground after 0.5 s below 0.1 m with no climb; in the
        air above 0.3 m. Auto-disarm COM_DISARM_LAND s after landing, COM_DISARM_PRFLT s after
        arming without a takeoff."""
        m = self.model
        now = self.now
        z, vz = float(m.position[2]), float(m.velocity[2])
        if self.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND:
            grounded = z <= 0.3
        else:
            grounded = z < 0.1 and vz < 0.2
            if grounded:
                self._low_since = now if self._low_since is None else self._low_since
                grounded = now - self._low_since >= 0.5
            else:
                self._low_since = None
        if grounded:
            if self._ground_since is None:
                self._ground_since = now
            self._set_landed(mavlink.MAV_LANDED_STATE_ON_GROUND)
            if self.armed:
                if self._took_off and now - self._ground_since >= max(
                        0.0, self.params["COM_DISARM_LAND"][0] - LAND_DETECT_LAG):
                    self._statustext(mavlink.MAV_SEVERITY_INFO, "Landing detected")
                    self._set_armed(False, "auto disarm on land")
                elif (not self._took_off and self.mode != "TAKEOFF"
                      and now - self._armed_at >= self.params["COM_DISARM_PRFLT"][0]):
                    self._set_armed(False, "auto disarm, no takeoff")
            return
        self._ground_since = None
        if self.armed and not self._took_off and z > 0.3:
            self._took_off = True
            self._statustext(mavlink.MAV_SEVERITY_INFO, "Takeoff detected")
        if self.mode == "TAKEOFF":
            self._set_landed(mavlink.MAV_LANDED_STATE_TAKEOFF)
        elif self.mode == "LAND":
            self._set_landed(mavlink.MAV_LANDED_STATE_LANDING)
        else:
            self._set_landed(mavlink.MAV_LANDED_STATE_IN_AIR)

    # ------------------------------------------------------------------ incoming messages
    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            src = msg.get_srcSystem()
            if src not in self._gcs_seen and src != self.sysid:
                self._gcs_seen.add(src)
                log.info("[%s] ground station sysid %d connected", self.label, src)
            return
        target = getattr(msg, "target_system", None)
        if target not in (None, 0, self.sysid):
            return
        if kind == "COMMAND_LONG":
            self._command(msg, msg.command, [msg.param1, msg.param2, msg.param3, msg.param4,
                                             msg.param5, msg.param6, msg.param7])
        elif kind == "COMMAND_INT":
            self._command(msg, msg.command, [msg.param1, msg.param2, msg.param3, msg.param4,
                                             msg.x, msg.y, msg.z])
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._position_target(msg)
        elif kind == "PARAM_SET":
            self._param_set(msg)
        elif kind == "PARAM_REQUEST_READ":
            name = _param_name(msg.param_id)
            if msg.param_index >= 0 and msg.param_index < len(self._param_names):
                name = self._param_names[msg.param_index]
            if name in self.params:
                self._send_param(name)
        elif kind == "PARAM_REQUEST_LIST":
            for name in self._param_names:
                self._send_param(name)

    def _ack(self, msg, command: int, result: int) -> None:
        self._mav.command_ack_send(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _command(self, msg, command: int, p: list[float]) -> None:
        M = mavlink
        A, U = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_UNSUPPORTED
        if command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            self._ack(msg, command, self._arm_disarm(p[0] > 0.5, p[1] == _FORCE_DISARM_MAGIC))
        elif command == M.MAV_CMD_NAV_TAKEOFF:
            self._ack(msg, command, self._takeoff(p[6]))
        elif command == M.MAV_CMD_NAV_LAND:
            if not self.armed and self.on_ground:  # PX4 SITL accepts it (nothing to do)
                log.info("[%s] land while disarmed on the ground: accepted, nothing happens", self.label)
                self._ack(msg, command, A)
            else:
                self._hold_sp = self.model.position.copy()
                self._set_mode("LAND", "command")
                self._ack(msg, command, A)
        elif command == M.MAV_CMD_NAV_LOITER_UNLIM:
            self._set_mode("HOLD", "command")
            self._ack(msg, command, A)
        elif command == M.MAV_CMD_DO_SET_MODE:
            self._ack(msg, command, self._do_set_mode(p))
        elif command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, interval_us = int(p[0]), p[1]
            if mid not in self._intervals:
                self._ack(msg, command, U)
                return
            if interval_us < 0:
                self._intervals[mid] = 0.0
            elif interval_us == 0:
                hz = DEFAULT_RATES[mid][1]
                self._intervals[mid] = 1.0 / hz if hz > 0 else 0.0
            else:
                self._intervals[mid] = max(interval_us * 1e-6, 0.001)
            self._next_due[mid] = asyncio.get_running_loop().time()
            self._ack(msg, command, A)
        elif command == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = int(p[0])
            if mid not in self._intervals:
                self._ack(msg, command, U)
                return
            self._ack(msg, command, A)
            iv = self._intervals[mid]
            self._mav.message_interval_send(mid, int(iv * 1e6) if iv > 0 else -1)
        elif command == M.MAV_CMD_REQUEST_MESSAGE:
            mid = int(p[0])
            if mid in self._intervals:
                self._ack(msg, command, A)
                self._send_message(mid)
            else:
                self._ack(msg, command, U)
        elif command == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(msg, command, A)
            self._send_message(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        else:
            log.debug("[%s] unsupported command %d", self.label, command)
            self._ack(msg, command, U)

    def _arm_disarm(self, arm: bool, force: bool) -> int:
        M = mavlink
        if arm:
            if self.armed:
                return M.MAV_RESULT_ACCEPTED
            if not self.armable and not force:  # PX4 SITL: TEMPORARILY_REJECTED, no STATUSTEXT
                log.info("[%s] arming denied: pre-arm checks not passed yet", self.label)
                return M.MAV_RESULT_TEMPORARILY_REJECTED
            if self.mode == "OFFBOARD" and not self._offboard_signal_ok():
                log.info("[%s] arming denied: offboard mode without a setpoint stream", self.label)
                self._statustext(M.MAV_SEVERITY_CRITICAL, "Arming denied: no offboard signal")
                return M.MAV_RESULT_DENIED
            if self.mode in ("LAND", "TAKEOFF"):
                self._set_mode("HOLD", "arming")
            self._hold_sp = self.model.position.copy()
            self._set_armed(True, "external command")
            return M.MAV_RESULT_ACCEPTED
        if not self.armed:
            return M.MAV_RESULT_ACCEPTED
        if not self.on_ground and not force:
            log.info("[%s] disarm denied: not landed", self.label)
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        self._set_armed(False, "external command")
        return M.MAV_RESULT_ACCEPTED

    def _takeoff(self, alt_amsl: float) -> int:
        M = mavlink
        if not self.armed:  # PX4 SITL accepts it (and stays on the ground)
            log.info("[%s] takeoff while disarmed: accepted, nothing happens", self.label)
            return M.MAV_RESULT_ACCEPTED
        if math.isfinite(alt_amsl):
            rel = alt_amsl - self.home[2]
        else:
            rel = self.params["MIS_TAKEOFF_ALT"][0]
        if rel <= 0.5:
            log.info("[%s] takeoff denied: altitude %.1f m above home too low", self.label, rel)
            return M.MAV_RESULT_DENIED
        self._takeoff_alt = max(rel, float(self.model.position[2]))
        self._hold_sp = self.model.position.copy()
        self._set_mode("TAKEOFF", f"to {self._takeoff_alt:.1f} m")
        return M.MAV_RESULT_ACCEPTED

    def _do_set_mode(self, p: list[float]) -> int:
        M = mavlink
        if not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return M.MAV_RESULT_UNSUPPORTED
        main, sub = int(p[1]), int(p[2])
        if main == PX4_MAIN_OFFBOARD:
            if not self._offboard_signal_ok() and (self.armed or not self.on_ground):
                log.info("[%s] offboard denied: no setpoint stream", self.label)
                self._statustext(M.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
                return M.MAV_RESULT_DENIED
            self._set_mode("OFFBOARD", "command")
            return M.MAV_RESULT_ACCEPTED
        if main == PX4_MAIN_AUTO and sub == PX4_SUB_LOITER:
            self._set_mode("HOLD", "command")
            return M.MAV_RESULT_ACCEPTED
        if main == PX4_MAIN_AUTO and sub == PX4_SUB_LAND:
            if not self.armed and self.on_ground:
                return M.MAV_RESULT_ACCEPTED
            self._hold_sp = self.model.position.copy()
            self._set_mode("LAND", "command")
            return M.MAV_RESULT_ACCEPTED
        if main == PX4_MAIN_AUTO and sub == PX4_SUB_TAKEOFF:
            return self._takeoff(float("nan"))
        if main == PX4_MAIN_AUTO and sub == PX4_SUB_MISSION:  # PX4 SITL accepts it without a mission
            log.info("[%s] mission mode without a mission: accepted, holding", self.label)
            return M.MAV_RESULT_ACCEPTED
        if main == PX4_MAIN_AUTO and sub == PX4_SUB_RTL:
            self._set_mode("RTL", "command")
            return M.MAV_RESULT_ACCEPTED
        if main in (PX4_MAIN_POSCTL, PX4_MAIN_ALTCTL):
            self._set_mode("POSCTL", "command")
            return M.MAV_RESULT_ACCEPTED
        log.info("[%s] mode %d/%d denied: not available in the mock", self.label, main, sub)
        return M.MAV_RESULT_DENIED

    def _position_target(self, msg) -> None:
        mask = msg.type_mask
        frame = msg.coordinate_frame
        pos = vel = acc = None
        if frame in (mavlink.MAV_FRAME_LOCAL_NED,):
            if not mask & _IGNORE_POS:
                pos = np.array([msg.x, msg.y, msg.z], dtype=float)
            if not mask & _IGNORE_VEL:
                vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
            if not mask & _IGNORE_ACC:
                acc = np.array([msg.afx, msg.afy, msg.afz], dtype=float)
        elif frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_FRD,
                       mavlink.MAV_FRAME_BODY_OFFSET_NED):
            if not mask & _IGNORE_VEL:  # body velocity: rotate by the current heading
                c, s = math.cos(self._yaw), math.sin(self._yaw)
                vel = np.array([c * msg.vx - s * msg.vy, s * msg.vx + c * msg.vy, msg.vz])
        else:
            log.debug("[%s] setpoint frame %d ignored", self.label, frame)
            return
        if pos is not None and not np.all(np.isfinite(pos)):
            pos = None
        if vel is not None and not np.all(np.isfinite(vel)):
            vel = None
        if acc is not None and not np.all(np.isfinite(acc)):
            acc = None
        yaw = None if mask & _IGNORE_YAW else float(msg.yaw)
        self._setpoint = _Setpoint(self.now, pos, vel, yaw, acc)
        self._sp_count += 1

    def _param_set(self, msg) -> None:
        name = _param_name(msg.param_id)
        if name not in self.params:
            log.info("[%s] PARAM_SET %s: unknown parameter", self.label, name)
            return
        value, ptype = float(msg.param_value), int(msg.param_type)
        self.params[name] = (value, ptype)
        if ptype == mavlink.MAV_PARAM_TYPE_REAL32 and hasattr(self.model.params, name):
            self.model.params = replace(self.model.params, **{name: value})
        log.info("[%s] param %s = %g", self.label, name, value)
        self._send_param(name)

    def _send_param(self, name: str) -> None:
        value, ptype = self.params[name]
        self._mav.param_value_send(name.encode(), value, ptype, len(self._param_names),
                                   self._param_names.index(name))

    def _statustext(self, severity: int, text: str) -> None:
        self._mav.statustext_send(severity, text.encode()[:50])

    # ------------------------------------------------------------------ outgoing messages
    def _send_message(self, mid: int) -> None:
        M = mavlink
        mav = self._mav
        boot_ms = int(self.now * 1000) & 0xFFFFFFFF
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            main, sub = MODES[self.mode]
            base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            if self.armed:
                base |= M.MAV_MODE_FLAG_SAFETY_ARMED
            if self.mode != "POSCTL":
                base |= M.MAV_MODE_FLAG_AUTO_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED
            base |= M.MAV_MODE_FLAG_STABILIZE_ENABLED
            status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
            mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base,
                               (main << 16) | (sub << 24), status)
        elif mid == M.MAVLINK_MSG_ID_SYS_STATUS:
            sensors = _SENSORS | M.MAV_SYS_STATUS_PREARM_CHECK
            health = _SENSORS | (M.MAV_SYS_STATUS_PREARM_CHECK if self.armable else 0)
            mav.sys_status_send(sensors, sensors, health, 250, 16200, -1, 100, 0, 0, 0, 0, 0, 0)
        elif mid == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            mav.extended_sys_state_send(M.MAV_VTOL_STATE_UNDEFINED, self.landed_state)
        elif mid == M.MAVLINK_MSG_ID_ATTITUDE:
            a = enu_to_ned(self._acc_enu)  # tilt from the horizontal acceleration
            c, s = math.cos(self._yaw), math.sin(self._yaw)
            fwd, right = c * a[0] + s * a[1], -s * a[0] + c * a[1]
            g = 9.80665
            mav.attitude_send(boot_ms, math.atan2(right, g), -math.atan2(fwd, g), _wrap(self._yaw),
                              0.0, 0.0, 0.0)
        elif mid == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p = enu_to_ned(self.model.measured_position())
            v = enu_to_ned(self.model.measured_velocity())
            mav.local_position_ned_send(boot_ms, *p.tolist(), *v.tolist())
        elif mid == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            p = enu_to_ned(self.model.measured_position())
            v = enu_to_ned(self.model.measured_velocity())
            lat, lon, alt = self.geodetic(p)
            hdg = int(math.degrees(self._yaw) % 360.0 * 100) % 36000
            mav.global_position_int_send(boot_ms, round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
                                         round(-p[2] * 1000), *(int(round(x * 100)) for x in v), hdg)
        elif mid == M.MAVLINK_MSG_ID_GPS_RAW_INT:
            p = enu_to_ned(self.model.measured_position())
            v = enu_to_ned(self.model.measured_velocity())
            lat, lon, alt = self.geodetic(p)
            speed = math.hypot(v[0], v[1])
            cog = int(math.degrees(math.atan2(v[1], v[0])) % 360.0 * 100) % 36000
            mav.gps_raw_int_send(int(self.now * 1e6), M.GPS_FIX_TYPE_3D_FIX, round(lat * 1e7),
                                 round(lon * 1e7), round(alt * 1000), 70, 100, int(speed * 100), cog, 12,
                                 round(alt * 1000), 500, 800, 200, 0, 0)
        elif mid == M.MAVLINK_MSG_ID_HOME_POSITION:
            lat, lon, alt = self.home
            mav.home_position_send(round(lat * 1e7), round(lon * 1e7), round(alt * 1000), 0.0, 0.0, 0.0,
                                   [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self.now * 1e6))
        elif mid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            mav.autopilot_version_send(_CAPABILITIES, PX4_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                       0, 0, 0x4D4F434B0000 + self.sysid)


def _geodetic_pivot(ned: tuple[float, float, float], home: tuple[float, float, float]) -> tuple:
    """(n, e, d, (lat, lon, alt) there, Jacobian d(lat, lon, alt)/d(n, e, d) by central differences
    over +-1 m), for :meth:`MockVehicle.geodetic`."""
    def exact(n: float, e: float, d: float) -> tuple[float, float, float]:
        lat, lon, alt = pymap3d.ned2geodetic(n, e, d, *home)
        return float(lat), float(lon), float(alt)

    n, e, d = ned
    at = exact(n, e, d)
    cols = []
    for k in range(3):
        step = [0.0, 0.0, 0.0]
        step[k] = 1.0
        hi = exact(n + step[0], e + step[1], d + step[2])
        lo = exact(n - step[0], e - step[1], d - step[2])
        cols.append([(hi[i] - lo[i]) / 2.0 for i in range(3)])
    jac = tuple(tuple(cols[k][i] for k in range(3)) for i in range(3))  # rows: lat, lon, alt
    return n, e, d, at, jac


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0].strip()


# ---------------------------------------------------------------------- fleets from plans


def plan_home(plan: Any, fallback: tuple[float, float, float], index: int = 0,
              spacing_m: float = 5.0) -> tuple[float, float, float]:
    """Where a plan's vehicle stands: on the ground under its first waypoint (via the plan's
    origin, ENU z = 0 is the origin's altitude). A plan without an origin is flown in its
    vehicle's own local frame, so its vehicle stands at ``fallback`` shifted ``index * spacing_m``
    east (vehicles must not share one spot)."""
    origin = getattr(plan, "origin", None)
    if origin is None:
        return home_offset(fallback, index * spacing_m)
    x, y = float(plan.waypoints[0, 0]), float(plan.waypoints[0, 1])
    lat, lon, alt = pymap3d.enu2geodetic(x, y, 0.0, origin.lat, origin.lon, origin.alt)
    return float(lat), float(lon), float(alt)


def home_offset(home: tuple[float, float, float], east_m: float) -> tuple[float, float, float]:
    lat, lon, alt = pymap3d.enu2geodetic(east_m, 0.0, 0.0, *home)
    return float(lat), float(lon), float(alt)


def fleet_configs(plans: Sequence[Any] = (), *, count: int | None = None, base_port: int = DEFAULT_BASE_PORT,
                  home: tuple[float, float, float] = DEFAULT_HOME, wind_mps: float = 0.0,
                  noise_m: float = 0.0, seed: int | None = None, armable_after_s: float = 1.0,
                  params: PX4Params | None = None,
                  extra_params: dict[str, float] | None = None) -> list[MockConfig]:
    """One :class:`MockConfig` per plan (or ``count`` vehicles without plans): instance i on port
    ``base_port + i`` with sysid i + 1. ``params`` / ``extra_params``: the PX4 parameters of every
    vehicle (default :class:`PX4Params` and :data:`EXTRA_PARAMS`)."""
    n = len(plans) if plans else (count if count is not None else 1)
    if plans and count is not None and count != len(plans):
        raise ValueError(f"--count {count} does not match the {len(plans)} plans given")
    out = []
    for i in range(n):
        plan = plans[i] if plans else None
        h = plan_home(plan, home, i) if plan is not None else home_offset(home, 5.0 * i)
        out.append(MockConfig(instance=i, home=h, target_port=base_port + i, params=params or PX4Params(),
                              wind_mps=wind_mps, noise_m=noise_m,
                              seed=None if seed is None else seed + i, armable_after_s=armable_after_s,
                              name=f"vehicle {i + 1}" + (f" ({plan.id})" if plan is not None else ""),
                              extra_params=dict(extra_params or {})))
    return out


async def run_fleet(configs: Sequence[MockConfig], stop: asyncio.Event) -> None:
    """Start every vehicle, wait for ``stop``, stop them all (each one awaited)."""
    vehicles = [MockVehicle(c) for c in configs]
    started: list[MockVehicle] = []
    try:
        for v in vehicles:
            await v.start()
            started.append(v)
        await stop.wait()
    finally:
        for v in reversed(started):
            await v.stop()
        log.info("sim stopped")




def parse_home(text: str) -> tuple[float, float, float]:
    """``LAT,LON,ALT`` (deg, deg, m)."""
    try:
        lat, lon, alt = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--home: expected LAT,LON,ALT, got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(alt)):
        raise ValueError(f"--home: out of range: {text!r}")
    return lat, lon, alt


def cli_sim(args: Any, plans: Sequence[Any]) -> int:
    """``utm4d sim``: options already parsed; raises ValueError for bad option values."""
    import signal
    import sys

    home = parse_home(args.home) if args.home else DEFAULT_HOME
    if args.count is not None and args.count < 1:
        raise ValueError(f"--count: must be >= 1, got {args.count}")
    if not 1 <= args.base_port <= 65535 - (args.count or len(plans) or 1):
        raise ValueError(f"--base-port: out of range: {args.base_port}")
    if not args.wind >= 0 or not args.noise >= 0:
        raise ValueError("--wind and --noise must be >= 0")
    if not args.armable_after >= 0:
        raise ValueError("--armable-after must be >= 0")
    params, extra_params = parse_params(getattr(args, "param", None))
    configs = fleet_configs(plans, count=args.count, base_port=args.base_port, home=home,
                            wind_mps=args.wind, noise_m=args.noise, seed=args.seed,
                            armable_after_s=args.armable_after, params=params, extra_params=extra_params)
    if args.print_homes:
        for c in configs:
            print(f"{c.instance} {c.port} {c.system_id} {c.home[0]:.8f} {c.home[1]:.8f} {c.home[2]:.3f}")
        return 0
    logging.basicConfig(level=getattr(logging, args.log_level.upper()), stream=sys.stderr,
                        format="%(asctime)s %(message)s", datefmt="%H:%M:%S")

    async def main() -> None:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        try:
            await run_fleet(configs, stop)
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)

    asyncio.run(main())
    return 0
