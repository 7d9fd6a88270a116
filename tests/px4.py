"""Real PX4 SITL in the loop: the ``px4`` fixture starts real PX4 SIH instances.

Set ``UTM4D_PX4_SITL`` to a PX4 SITL build folder (``bin/px4`` + ``etc/``, e.g. ``../shared/px4-sitl``;
``.ci/run`` does when that folder exists) and the tests marked ``px4`` fly the real autopilot;
without it they are skipped with the reason, so a fresh machine still passes. A folder that is set
but cannot run fails those tests (a broken PX4 must not pass as skipped).

Each test takes its own instance numbers (``utm4d.px4sitl.claim_instance``: one lock file per N, so
parallel pytest-xdist workers never collide; a worker waits for a free N while all ten are taken)
and every instance it started is stopped by its PID at teardown.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable, Mapping

import pytest

from utm4d import px4sitl

ENV = "UTM4D_PX4_SITL"
WAIT_FOR_INSTANCE_S = 300.0  # s a test waits for a free instance number (others' flights end)


def px4_build() -> Path:
    """The usable build folder named by ``UTM4D_PX4_SITL``; skips (unset) or fails (unusable)."""
    folder = os.environ.get(ENV)
    if not folder:
        pytest.skip(f"real PX4 SITL: set {ENV} to a PX4 SITL build folder (bin/px4, etc/), "
                    "e.g. ../shared/px4-sitl")
    try:
        return px4sitl.usable_build(folder)
    except px4sitl.Px4Error as e:
        pytest.fail(f"{ENV}={folder}: {e}")


def start_waiting(build: Path, **kw) -> px4sitl.Px4Instance:
    """:func:`utm4d.px4sitl.start`, waiting up to WAIT_FOR_INSTANCE_S for a free instance number."""
    deadline = time.monotonic() + WAIT_FOR_INSTANCE_S
    while True:
        try:
            return px4sitl.start(build, **kw)
        except px4sitl.Px4Error as e:
            if "all in use" not in str(e) or time.monotonic() > deadline:
                raise
            time.sleep(1.0)


@pytest.fixture
def px4(tmp_path) -> Callable[..., px4sitl.Px4Instance]:
    """``px4(home=(lat, lon, alt), params={...}, logger=False)`` starts one real PX4 SIH instance
    (each start its own instance number and working folder under tmp_path); all are stopped at
    teardown, by PID."""
    build = px4_build()
    started: list[px4sitl.Px4Instance] = []

    def start(home: tuple[float, float, float] = (37.41, -6.0, 0.0), params: Mapping[str, float] | None = None,
              logger: bool = False) -> px4sitl.Px4Instance:
        inst = start_waiting(build, home=home, params=params, logger=logger, run_root=tmp_path / "px4")
        started.append(inst)
        return inst

    try:
        yield start
    finally:
        for inst in reversed(started):
            inst.stop()


class UdpRelay:
    """A MAVLink UDP relay between a PX4 instance and MAVSDK that can cut the link both ways
    (``up = False``) while still decoding what PX4 sends: its HEARTBEAT modes over time.

    PX4 sends to 127.0.0.1:``api_port`` (bound here); MAVSDK listens on ``url``."""

    def __init__(self, api_port: int):
        from pymavlink.dialects.v20 import common as mavlink

        self.api_port = api_port
        self.up = True
        self.modes: list[tuple[float, int, int, bool]] = []  # (monotonic s, PX4 main, sub mode, armed)
        self._mav = mavlink
        self._rx = mavlink.MAVLink(None)
        self._rx.robust_parsing = True
        self._px4_addr = None
        self._to_px4 = None
        self._to_gcs = None
        self.client_port = 0

    @property
    def url(self) -> str:
        return f"udpin://127.0.0.1:{self.client_port}"

    async def open(self) -> "UdpRelay":
        import asyncio
        import socket

        relay = self
        loop = asyncio.get_running_loop()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            self.client_port = s.getsockname()[1]

        class FromPx4(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                relay._px4_addr = addr
                for msg in relay._rx.parse_buffer(data) or []:
                    if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() != 255:
                        cm = msg.custom_mode
                        relay.modes.append((time.monotonic(), (cm >> 16) & 0xFF, (cm >> 24) & 0xFF,
                                            bool(msg.base_mode & relay._mav.MAV_MODE_FLAG_SAFETY_ARMED)))
                if relay.up and relay._to_gcs is not None:
                    relay._to_gcs.sendto(data, ("127.0.0.1", relay.client_port))

        class FromGcs(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                if relay.up and relay._px4_addr is not None and relay._to_px4 is not None:
                    relay._to_px4.sendto(data, relay._px4_addr)

            def error_received(self, exc):  # nobody listens yet
                pass

        self._to_px4, _ = await loop.create_datagram_endpoint(FromPx4, local_addr=("127.0.0.1", self.api_port))
        self._to_gcs, _ = await loop.create_datagram_endpoint(FromGcs, local_addr=("127.0.0.1", 0))
        return self

    def close(self) -> None:
        for tr in (self._to_px4, self._to_gcs):
            if tr is not None:
                tr.close()


class TruthListener:
    """SIH ground truth: PX4 instance N sends HIL_STATE_QUATERNION to UDP 19410+N; the latest
    geodetic position (lat deg, lon deg, alt m AMSL) and when it came, plus all samples."""

    def __init__(self, instance: int):
        self.port = 19410 + instance
        self.samples: list[tuple[float, float, float, float]] = []  # (monotonic s, lat, lon, alt)
        self._tr = None

    async def open(self) -> "TruthListener":
        import asyncio

        from pymavlink.dialects.v20 import common as mavlink

        rx = mavlink.MAVLink(None)
        rx.robust_parsing = True
        me = self

        class Proto(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                for msg in rx.parse_buffer(data) or []:
                    if msg.get_type() == "HIL_STATE_QUATERNION":
                        me.samples.append((time.monotonic(), msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3))

        loop = asyncio.get_running_loop()
        self._tr, _ = await loop.create_datagram_endpoint(Proto, local_addr=("127.0.0.1", self.port))
        return self

    def close(self) -> None:
        if self._tr is not None:
            self._tr.close()
