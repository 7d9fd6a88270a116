#!/usr/bin/env python3
"""What a real PX4 SITL (or the mock) answers to the raw MAVLink sequences the mock's tests use:
COMMAND_ACK results, modes, failsafe, auto-disarm and landing timings. The "mock vs PX4" table of
docs/sitl.md comes from this.

    python sitl/px4_commands.py px4     # a fresh PX4 SIH instance (env UTM4D_PX4_SITL, default ../shared/px4-sitl)
    python sitl/px4_commands.py mock    # the same against utm4d's mocked PX4

Modes are printed as (PX4 main mode, sub mode, armed): (4, 3) AUTO.LOITER (hold), (4, 5) AUTO.RTL,
(6, 0) OFFBOARD; COMMAND_ACK results: 0 accepted, 1 temporarily rejected, 2 denied, 3 unsupported.
"""

from __future__ import annotations

import asyncio
import os
import sys
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from utm4d import px4sitl  # noqa: E402
from utm4d.mock_vehicle import MockConfig, MockVehicle  # noqa: E402
from test_mock_vehicle import RawGcs  # noqa: E402  (the raw ground station of the mock's tests)

M = mavlink


SYS = 1  # the vehicle's system id (PX4 instance N: N + 1)


async def command(gcs, command, *params, timeout=2.0):
    """COMMAND_LONG to the vehicle; returns the COMMAND_ACK result."""
    p = list(params) + [0.0] * (7 - len(params))
    since = time.monotonic()
    gcs.mav.command_long_send(SYS, 1, command, 0, *p)
    ack = await gcs.wait("COMMAND_ACK", lambda m: m.command == command, timeout, since)
    return ack.result

def vsp(gcs, vn, ve, vd):
    """A velocity-only SET_POSITION_TARGET_LOCAL_NED (NED m/s)."""
    gcs.mav.set_position_target_local_ned_send(0, SYS, 1, M.MAV_FRAME_LOCAL_NED, 0b1101_1100_0111, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0)

def mode(hb):
    """(PX4 main mode, sub mode, armed) of a HEARTBEAT."""
    return ((hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF, bool(hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED))

async def main(kind):
    global SYS
    if kind == "px4":
        inst = px4sitl.start(os.environ.get("UTM4D_PX4_SITL", str(ROOT.parent / "shared" / "px4-sitl")),
                             home=(37.41, -6.0, 0.0))
        port = inst.api_port; SYS = inst.sysid
        gcs = await RawGcs.open(port)
        t_start = time.monotonic()
    else:
        import socket
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1", 0)); port = s.getsockname()[1]; s.close()
        gcs = await RawGcs.open(port)
        inst = MockVehicle(MockConfig(target_port=port, armable_after_s=4.0)); await inst.start()
        t_start = time.monotonic()
    try:
        hb = await gcs.wait("HEARTBEAT", lambda m: m.get_srcSystem() == SYS, timeout=10)
        print("heartbeat type", hb.type, "autopilot", hb.autopilot, "mode", mode(hb), "system_status", hb.system_status)
        # arm immediately
        print("arm at t=%.1f:" % (time.monotonic()-t_start), await command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1))
        try:
            st = await gcs.wait("STATUSTEXT", timeout=1.5, since=time.monotonic()-1.5); print("  statustext:", st.text)
        except AssertionError: print("  no statustext")
        # wait until armable
        while True:
            st = await gcs.wait("SYS_STATUS", since=time.monotonic())
            if st.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK: break
        print("prearm ok at t=%.1f" % (time.monotonic()-t_start))
        for _ in range(5):
            vsp(gcs, 0.0, 0.0, 0.0); await asyncio.sleep(0.05)
        print("cmd 50000:", await command(gcs, 50000))
        print("offboard with sp (disarmed):", await command(gcs, M.MAV_CMD_DO_SET_MODE, 1, 6, 0))
        hb = await gcs.wait("HEARTBEAT", lambda m: m.get_srcSystem() == SYS, since=time.monotonic(), timeout=3); print("  mode", mode(hb))
        await asyncio.sleep(1.5)
        hb = await gcs.wait("HEARTBEAT", lambda m: m.get_srcSystem() == SYS, since=time.monotonic(), timeout=3); print("  mode after 1.5 s without sp", mode(hb))
        print("hold:", await command(gcs, M.MAV_CMD_DO_SET_MODE, 1, 4, 3))
        print("arm (hold):", await command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1))
        t_arm = time.monotonic()
        # wait for auto disarm (COM_DISARM_PRFLT)
        while True:
            hb = await gcs.wait("HEARTBEAT", lambda m: m.get_srcSystem() == SYS, since=time.monotonic(), timeout=20)
            if not mode(hb)[2]: break
        print("  auto-disarmed after %.1f s, mode %s" % (time.monotonic()-t_arm, mode(hb)))
        # offboard in the air: arm in offboard climbing
        for _ in range(4):
            vsp(gcs, 0.0, 0.0, -1.5); await asyncio.sleep(0.05)
        print("offboard (climb sp):", await command(gcs, M.MAV_CMD_DO_SET_MODE, 1, 6, 0))
        print("arm in offboard:", await command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1))
        t_end = time.monotonic() + 3
        while time.monotonic() < t_end:
            vsp(gcs, 0.0, 0.0, -1.5); await asyncio.sleep(0.05)
        lp = await gcs.wait("LOCAL_POSITION_NED", since=time.monotonic()); print("  z after 3 s", round(lp.z, 2))
        stopped = time.monotonic()
        modes = []
        while time.monotonic() < stopped + 3:
            hb = await gcs.wait("HEARTBEAT", lambda m: m.get_srcSystem() == SYS, since=time.monotonic(), timeout=3)
            modes.append((round(time.monotonic() - stopped, 2), mode(hb)))
        print("  after the stream stopped:", modes)
        lp = await gcs.wait("LOCAL_POSITION_NED", since=time.monotonic()); print("  z", round(lp.z, 2))
        print("disarm in air:", await command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 0))
        print("land:", await command(gcs, M.MAV_CMD_NAV_LAND))
        t_land = time.monotonic(); landed = None
        while time.monotonic() < t_land + 40:
            es = await gcs.wait("EXTENDED_SYS_STATE", since=time.monotonic(), timeout=3)
            hb = await gcs.wait("HEARTBEAT", lambda m: m.get_srcSystem() == SYS, since=time.monotonic(), timeout=3)
            if es.landed_state == 1 and landed is None: landed = time.monotonic(); print("  on ground after %.1f s" % (landed - t_land))
            if not mode(hb)[2]: print("  disarmed %.1f s after touchdown" % (time.monotonic() - landed)); break
        print("takeoff disarmed:", await command(gcs, M.MAV_CMD_NAV_TAKEOFF, *[float("nan")] * 7))
        print("land disarmed:", await command(gcs, M.MAV_CMD_NAV_LAND))
        print("offboard no sp:", await command(gcs, M.MAV_CMD_DO_SET_MODE, 1, 6, 0))
        print("mission no mission:", await command(gcs, M.MAV_CMD_DO_SET_MODE, 1, 4, 4))
        print("cmd 50000:", await command(gcs, 50000))
        hp = await gcs.wait("HOME_POSITION", timeout=10)
        print("home local xyz", hp.x, hp.y, hp.z)
    finally:
        gcs.close()
        if kind == "px4": inst.stop()
        else: await inst.stop()

if __name__ == "__main__":
    kind = sys.argv[1] if len(sys.argv) > 1 else "px4"
    if kind not in ("px4", "mock"):
        sys.exit("usage: python sitl/px4_commands.py px4|mock   (px4: env UTM4D_PX4_SITL or ../shared/px4-sitl)")
    asyncio.run(main(kind))
