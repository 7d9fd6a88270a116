"""The mocked PX4 over real UDP MAVLink: raw pymavlink and real MAVSDK 4.x against it."""

from __future__ import annotations

import asyncio
import socket
import time

import numpy as np
import pymap3d
import pytest
from pymavlink.dialects.v20 import common as mavlink

from utm4d.mock_vehicle import (MODES, PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_SUB_LOITER, PX4_SUB_RTL, MockConfig,
                                MockVehicle, fleet_configs, plan_home)
from utm4d.plans import Origin, Plan
from utm4d.vehicle_link import FrameTransform, VehicleError, VehicleLink

M = mavlink

# ------------------------------------------------------------------ a raw ground station


def free_udp_port() -> int:
    """A UDP port free right now on 127.0.0.1 (bound and released; unique enough per test)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RawGcs(asyncio.DatagramProtocol):
    """Listens where the mock sends (like MAVSDK's udpin) and answers to the vehicle's address."""

    def __init__(self) -> None:
        self.mav = mavlink.MAVLink(self, srcSystem=255, srcComponent=190)
        self.rx = mavlink.MAVLink(None)
        self.rx.robust_parsing = True
        self.messages: list[tuple[float, object]] = []
        self.peer = None
        self.transport: asyncio.DatagramTransport | None = None
        self._changed = asyncio.Event()

    @classmethod
    async def open(cls, port: int) -> "RawGcs":
        loop = asyncio.get_running_loop()
        _, proto = await loop.create_datagram_endpoint(cls, local_addr=("127.0.0.1", port))
        return proto

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        self.peer = addr
        for msg in self.rx.parse_buffer(data) or []:
            self.messages.append((time.monotonic(), msg))
        self._changed.set()

    def write(self, buf: bytes) -> None:  # pymavlink's "file"
        assert self.transport is not None and self.peer is not None, "no vehicle heard yet"
        self.transport.sendto(bytes(buf), self.peer)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()

    async def wait(self, kind: str, pred=lambda m: True, timeout: float = 3.0, since: float = 0.0):
        """First message of type ``kind`` received after ``since`` (monotonic s) matching ``pred``."""
        deadline = time.monotonic() + timeout
        seen = 0
        while True:
            for t, m in self.messages[seen:]:
                if t >= since and m.get_type() == kind and pred(m):
                    return m
            seen = len(self.messages)
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no {kind} within {timeout} s")
            self._changed.clear()
            try:
                await asyncio.wait_for(self._changed.wait(), left)
            except asyncio.TimeoutError:
                pass

    async def command(self, command: int, *params: float, timeout: float = 2.0) -> int:
        """COMMAND_LONG to sysid 1 / compid 1; returns the COMMAND_ACK result."""
        p = list(params) + [0.0] * (7 - len(params))
        since = time.monotonic()
        self.mav.command_long_send(1, 1, command, 0, *p)
        ack = await self.wait("COMMAND_ACK", lambda m: m.command == command, timeout, since)
        return ack.result

    def velocity_setpoint(self, vn: float, ve: float, vd: float) -> None:
        mask = 0b1101_1100_0111  # use velocity only: ignore position, acceleration, yaw, yaw rate
        self.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mask,
                                                    0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0)

    def custom_mode(self) -> tuple[int, int] | None:
        """(main, sub) PX4 mode of the last HEARTBEAT."""
        for _, m in reversed(self.messages):
            if m.get_type() == "HEARTBEAT":
                return (m.custom_mode >> 16) & 0xFF, (m.custom_mode >> 24) & 0xFF
        return None



@pytest.fixture
async def raw():
    """A mock (armable at once) and a raw ground station listening where it sends."""
    port = free_udp_port()
    gcs = await RawGcs.open(port)
    vehicle = MockVehicle(MockConfig(target_port=port, armable_after_s=0.0, seed=1))
    await vehicle.start()
    try:
        await gcs.wait("HEARTBEAT")
        yield vehicle, gcs
    finally:
        await vehicle.stop()
        gcs.close()


async def test_heartbeat_is_px4_quadrotor_with_custom_mode(raw):
    vehicle, gcs = raw
    hb = await gcs.wait("HEARTBEAT")
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.type == M.MAV_TYPE_QUADROTOR and hb.autopilot == M.MAV_AUTOPILOT_PX4
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert gcs.custom_mode() == (PX4_MAIN_AUTO, PX4_SUB_LOITER)
    st = await gcs.wait("SYS_STATUS")
    assert st.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
    assert (await gcs.wait("EXTENDED_SYS_STATE")).landed_state == M.MAV_LANDED_STATE_ON_GROUND
    assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 framing


async def test_message_interval_request_message_and_param_echo(raw):
    vehicle, gcs = raw
    # faster LOCAL_POSITION_NED: count over 1 s at 10 Hz
    assert await gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e5) == 0
    await asyncio.sleep(0.2)
    t0 = time.monotonic()
    await asyncio.sleep(1.0)
    t_end = time.monotonic()  # a loaded machine may oversleep: count a rate, not a number
    n = sum(1 for t, m in gcs.messages if t0 <= t <= t_end and m.get_type() == "LOCAL_POSITION_NED")
    assert 8.0 <= n / (t_end - t0) <= 12.0
    # off
    assert await gcs.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, -1) == 0
    await asyncio.sleep(0.1)
    t1 = time.monotonic()
    await asyncio.sleep(0.5)
    assert not any(t >= t1 and m.get_type() == "LOCAL_POSITION_NED" for t, m in gcs.messages)
    # one-shot
    since = time.monotonic()
    assert await gcs.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    ver = await gcs.wait("AUTOPILOT_VERSION", since=since)
    assert ver.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert await gcs.command(M.MAV_CMD_REQUEST_MESSAGE, 12345) == M.MAV_RESULT_UNSUPPORTED
    # PARAM_SET is echoed with PARAM_VALUE (MAVSDK's set_takeoff_altitude waits for it)
    since = time.monotonic()
    gcs.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 7.5, M.MAV_PARAM_TYPE_REAL32)
    pv = await gcs.wait("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT", since=since)
    assert pv.param_value == pytest.approx(7.5)
    assert vehicle.model.params.MIS_TAKEOFF_ALT == pytest.approx(7.5)


async def test_commands_answered_as_px4_sitl_does(raw):
    """The COMMAND_ACK results real PX4 SITL gives (measured on the SIH build, docs/sitl.md):
    on the ground, disarmed, it accepts take-off, land, mission and offboard (even without a
    setpoint stream, and stays in offboard then); unknown commands are unsupported."""
    vehicle, gcs = raw
    A, U = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_UNSUPPORTED
    assert await gcs.command(M.MAV_CMD_NAV_TAKEOFF, *[float("nan")] * 7) == A  # disarmed: nothing happens
    assert await gcs.command(M.MAV_CMD_NAV_LAND) == A
    assert await gcs.command(M.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN_AUTO, 4) == A  # mission: none loaded
    assert await gcs.command(50000) == U
    assert not vehicle.armed and vehicle.model.position[2] == 0.0
    assert await gcs.command(M.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN_OFFBOARD, 0) == A  # no stream yet
    assert vehicle.mode == "OFFBOARD"
    await asyncio.sleep(1.3)
    assert vehicle.mode == "OFFBOARD"  # disarmed on the ground: no offboard-loss failsafe
    # arming in offboard without a setpoint stream is denied; in hold it is fine
    assert await gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_DENIED
    assert await gcs.command(M.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN_AUTO, PX4_SUB_LOITER) == A
    assert await gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == A


async def test_arm_denied_before_prearm_checks_pass():
    port = free_udp_port()
    gcs = await RawGcs.open(port)
    vehicle = MockVehicle(MockConfig(target_port=port, armable_after_s=30.0))
    await vehicle.start()
    try:
        st = await gcs.wait("SYS_STATUS")
        assert st.onboard_control_sensors_present & M.MAV_SYS_STATUS_PREARM_CHECK
        assert not st.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
        # PX4 SITL: TEMPORARILY_REJECTED while its checks fail ("heading estimate not stable")
        assert await gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_TEMPORARILY_REJECTED
        assert not vehicle.armed
    finally:
        await vehicle.stop()
        gcs.close()


@pytest.mark.cpu(1)  # mostly waiting on real time: 0.01-0.2 core measured (tests/heavy.py)
async def test_offboard_loss_failsafe_to_return_holding_first_in_the_air(raw):
    """PX4 SITL (no RC): COM_OF_LOSS_T after the last setpoint, AUTO.RTL; the failsafe holds
    COM_FAIL_ACT_T s before the return's climb; disarming in the air is TEMPORARILY_REJECTED."""
    vehicle, gcs = raw
    loss_t = vehicle.params["COM_OF_LOSS_T"][0]
    for _ in range(4):
        gcs.velocity_setpoint(0.0, 0.0, -1.5)  # climb 1.5 m/s
        await asyncio.sleep(0.05)
    assert await gcs.command(M.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN_OFFBOARD, 0) == 0
    assert await gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    t_end = time.monotonic() + 2.5
    while time.monotonic() < t_end:
        gcs.velocity_setpoint(0.0, 0.0, -1.5)
        await asyncio.sleep(0.05)
    assert vehicle.mode == "OFFBOARD" and vehicle.model.position[2] > 1.0
    stopped = time.monotonic()
    await asyncio.sleep(loss_t - 0.3)
    assert vehicle.mode == "OFFBOARD"  # not before COM_OF_LOSS_T
    hb = await gcs.wait("HEARTBEAT", lambda m: (m.custom_mode >> 16) & 0xFF == PX4_MAIN_AUTO,
                        timeout=2.5, since=stopped)
    assert (hb.custom_mode >> 24) & 0xFF == PX4_SUB_RTL
    assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    z = vehicle.model.position[2]
    await asyncio.sleep(1.0)
    assert vehicle.model.position[2] == pytest.approx(z, abs=0.6)  # holding, not landing or falling
    assert vehicle.armed and vehicle.landed_state == M.MAV_LANDED_STATE_IN_AIR
    assert await gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_TEMPORARILY_REJECTED


async def test_return_climbs_to_rtl_return_alt_but_never_descends_to_it():
    """PX4's return: after the failsafe's hold, climb to RTL_RETURN_ALT (30 m, PX4's multicopter
    default) and fly home there; a drone already higher flies home at its own altitude."""
    from utm4d.vehicle_model import VehicleModel, quiet

    for z0, cruise in ((10.0, 30.0), (45.0, 45.0)):
        v = MockVehicle(MockConfig())
        assert v.params["RTL_RETURN_ALT"][0] == 30.0
        v.model = VehicleModel(quiet(v.config.params), position=(40.0, 0.0, z0))
        v._set_mode("RTL", "test")
        v._mode_since = v.now - 10.0  # past COM_FAIL_ACT_T
        lowest, zs = float("inf"), []
        while v.mode == "RTL" and len(zs) < 4000:  # 0.05 s steps, 200 s at most
            v._rtl(0.05)
            zs.append(v.model.position[2])
            if np.hypot(*v.model.position[:2]) < 30.0:  # on the way home
                lowest = min(lowest, v.model.position[2])
        assert v.mode == "LAND", (z0, zs[-1], v.model.position)
        assert lowest == pytest.approx(cruise, abs=1.0) and max(zs) < cruise + 1.5, (z0, lowest, max(zs))


async def test_position_setpoint_type_mask_honoured(raw):
    vehicle, gcs = raw
    mask_pos = 0b1101_1111_1000  # use x, y, z only
    for _ in range(4):
        gcs.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_NED, mask_pos,
                                                   1.0, 2.0, -3.0, 9, 9, 9, 0, 0, 0, 0, 0)
        await asyncio.sleep(0.05)
    sp = vehicle._setpoint
    assert sp.velocity is None and np.allclose(sp.position, [1.0, 2.0, -3.0])
    gcs.velocity_setpoint(1.0, -1.0, 0.5)
    await asyncio.sleep(0.05)
    sp = vehicle._setpoint
    assert sp.position is None and np.allclose(sp.velocity, [1.0, -1.0, 0.5])


# ----------------------------------------------------------------------------- MAVSDK 4.x


@pytest.mark.cpu(1)  # mostly waiting on real time: 0.01-0.2 core measured (tests/heavy.py)
async def test_mavsdk_arm_denied_then_takeoff_and_land():
    """Real MAVSDK: arm refused until pre-arm checks pass; takeoff to MIS_TAKEOFF_ALT; land and
    auto-disarm."""
    port = free_udp_port()
    vehicle = MockVehicle(MockConfig(target_port=port, armable_after_s=5.0, seed=2))
    await vehicle.start()
    link = VehicleLink(f"udpin://127.0.0.1:{port}", name="t")
    try:
        # connect() waits for armable; first try arming before that through the raw plugin, as soon
        # as discovery has made it (polled: discovery takes longer on a loaded machine)
        link_task = asyncio.create_task(link.connect(15.0))
        deadline = time.monotonic() + 4.0
        while link.action is None and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        assert link.action is not None and not vehicle.armable
        with pytest.raises(VehicleError, match="COMMAND_DENIED"):
            await link.arm()
        await link_task
        assert link.telemetry.health.is_armable
        await link.arm()
        assert vehicle.armed
        t0 = time.monotonic()
        await link.takeoff(1.5, timeout_s=10.0)
        assert vehicle.model.position[2] == pytest.approx(1.5, abs=0.35)
        assert link.telemetry.landed_state == "IN_AIR"
        await link.land(timeout_s=15.0)
        assert not vehicle.armed and vehicle.model.position[2] == pytest.approx(0.0, abs=0.05)
        assert time.monotonic() - t0 < 15.0
    finally:
        await link.close()
        await vehicle.stop()


async def test_enu_ned_with_vehicles_whose_homes_differ():
    """Two vehicles with their own homes (from their plans' first waypoints) and local NED
    origins: MAVSDK telemetry mapped into one plan frame puts each under its first waypoint."""
    origin = Origin(lat=37.41, lon=-6.0, alt=10.0)
    wp_a = np.array([[0.0, 0.0, 10.0, 0.0], [100.0, 0.0, 10.0, 40.0]])
    wp_b = np.array([[-30.0, 70.0, 12.0, 0.0], [70.0, 70.0, 12.0, 40.0]])
    plans = [Plan("a", 0, 4.0, wp_a, origin), Plan("b", 1, 4.0, wp_b, origin)]
    base = free_udp_port()
    while True:  # two consecutive free ports
        if free_udp_port() != base + 1:
            break
        base = free_udp_port()
    configs = fleet_configs(plans, base_port=base, armable_after_s=0.0)
    assert [c.system_id for c in configs] == [1, 2] and configs[1].port == base + 1
    vehicles = [MockVehicle(c) for c in configs]
    links = [VehicleLink(f"udpin://127.0.0.1:{c.port}", name=c.name) for c in configs]
    try:
        for v in vehicles:
            await v.start()
        await asyncio.gather(*(lk.connect(10.0, drones_in_process=2) for lk in links))
        for plan, lk in zip(plans, links):
            frame = lk.frame(plan.origin)
            p = frame.ned_to_enu(lk.telemetry.position_ned)
            assert p == pytest.approx([plan.waypoints[0, 0], plan.waypoints[0, 1], 0.0], abs=0.05)
            assert lk.telemetry.position_ned == pytest.approx([0, 0, 0], abs=0.05)  # own NED origin
    finally:
        for lk in links:
            await lk.close()
        for v in vehicles:
            await v.stop()


def test_frame_transform_matches_pymap3d_chain():
    """NED at one home -> plan ENU at another origin equals the geodetic round trip."""
    home = (37.4105, -5.9990, 12.0)
    origin = Origin(lat=37.41, lon=-6.0, alt=0.0)
    tf = FrameTransform.from_geodetic(home, origin)
    rng = np.random.default_rng(0)
    ned = rng.uniform(-500, 500, size=(20, 3))
    lat, lon, alt = pymap3d.ned2geodetic(ned[:, 0], ned[:, 1], ned[:, 2], *home)
    enu = np.column_stack(pymap3d.geodetic2enu(lat, lon, alt, origin.lat, origin.lon, origin.alt))
    assert np.allclose(tf.ned_to_enu(ned), enu, atol=1e-6)
    assert np.allclose(tf.enu_to_ned(tf.ned_to_enu(ned)), ned, atol=1e-9)
    v = rng.normal(size=(5, 3))
    assert np.allclose(np.linalg.norm(tf.vel_ned_to_enu(v), axis=1), np.linalg.norm(v, axis=1))
    assert np.allclose(tf.vel_enu_to_ned(tf.vel_ned_to_enu(v)), v)
    # 100 m north of the home is +y in the plan frame (tiny convergence only)
    d = tf.ned_to_enu([100.0, 0.0, 0.0]) - tf.ned_to_enu([0.0, 0.0, 0.0])
    assert d == pytest.approx([0.0, 100.0, 0.0], abs=0.01)
    # no origin: the plan is in the vehicle's own frame
    ident = FrameTransform.from_geodetic(home, None)
    assert ident.ned_to_enu([1.0, 2.0, -3.0]) == pytest.approx([2.0, 1.0, 3.0])


def test_plan_home_under_first_waypoint():
    origin = Origin(lat=37.41, lon=-6.0, alt=5.0)
    plan = Plan("p", 0, 4.0, np.array([[30.0, -40.0, 10.0, 0.0], [60.0, -40.0, 10.0, 10.0]]), origin)
    lat, lon, alt = plan_home(plan, (0.0, 0.0, 0.0))
    e, n, u = pymap3d.geodetic2enu(lat, lon, alt, origin.lat, origin.lon, origin.alt)
    assert (e, n, u) == pytest.approx((30.0, -40.0, 0.0), abs=1e-6)
    assert set(MODES) >= {"HOLD", "TAKEOFF", "LAND", "OFFBOARD"}


def test_extra_params_override_the_mocks_defaults_and_unknown_names_are_refused():
    from utm4d.mock_vehicle import EXTRA_PARAMS

    plan = Plan("p", 0, 4.0, np.array([[0.0, 0.0, 10.0, 0.0], [10.0, 0.0, 10.0, 5.0]]), None)
    configs = fleet_configs([plan, plan], extra_params={"MPC_LAND_CRWL": 1.0})
    for c in configs:
        v = MockVehicle(c)
        assert v.params["MPC_LAND_CRWL"][0] == 1.0
        assert all(v.params[k][0] == EXTRA_PARAMS[k] for k in EXTRA_PARAMS if k != "MPC_LAND_CRWL")
    assert configs[0].extra_params is not configs[1].extra_params  # each vehicle its own
    assert MockVehicle(MockConfig()).params["MPC_LAND_CRWL"][0] == EXTRA_PARAMS["MPC_LAND_CRWL"]  # default
    with pytest.raises(ValueError, match="unknown parameter.*MPC_LAND_CRAWL"):
        MockVehicle(MockConfig(extra_params={"MPC_LAND_CRAWL": 1.0}))


def test_the_mock_shows_only_names_mavlink_can_carry_and_not_the_models_own_terms():
    """A PARAM_VALUE's param_id holds 16 characters; the model-only terms (dead times, lags,
    estimate delays, anti-windup, the disturbances, the hold wander, the EKF drift) are not PX4
    parameters, so the mock does not list them (tests/test_px4.py checks the rest against PX4)."""
    from utm4d.mock_vehicle import EXTRA_PARAMS, parse_params
    from utm4d.vehicle_model import PX4_PARAMETERS, PX4Params

    names = MockVehicle(MockConfig()).params
    assert all(len(n) <= 16 for n in names), [n for n in names if len(n) > 16]
    model_only = set(PX4Params.__dataclass_fields__) - PX4_PARAMETERS
    assert {"DEAD_TIME_XY", "EST_DELAY_XY", "ARW_GAIN_XY", "HOLD_DRIFT_XY", "EKF_VEL_BIAS_E"} <= model_only
    assert not model_only & set(names), sorted(model_only & set(names))
    assert PX4_PARAMETERS <= set(names) and set(EXTRA_PARAMS) <= set(names)
    assert set(names) == PX4_PARAMETERS | set(EXTRA_PARAMS)
    for name in ("EST_DELAY_XY", "HOLD_DRIFT_MAX", "ARW_GAIN_Z"):  # nor does utm4d sim --param take them
        with pytest.raises(ValueError, match="no parameter"):
            parse_params([f"{name}=0.1"])


def test_sim_param_texts_split_into_px4_params_and_extra_params():
    from utm4d.mock_vehicle import parse_params
    from utm4d.vehicle_model import PX4Params

    params, extra = parse_params(["MPC_LAND_SPEED=1.5", "MPC_LAND_CRWL=1", " COM_DISARM_LAND =0.5"])
    assert params == PX4Params(MPC_LAND_SPEED=1.5) and extra == {"MPC_LAND_CRWL": 1.0, "COM_DISARM_LAND": 0.5}
    assert parse_params(None) == (PX4Params(), {})
    for bad, why in (("MPC_LAND_SPEED", "expected NAME=VALUE"), ("=1", "expected NAME=VALUE"),
                     ("MPC_LAND_SPEED=fast", "expected a number"), ("MPC_LAND_SPEED=nan", "finite"),
                     ("NO_SUCH=1", "no parameter 'NO_SUCH'"), ("DEAD_TIME_XY=0", "no parameter")):
        with pytest.raises(ValueError, match=why):
            parse_params([bad])
