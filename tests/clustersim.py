"""Shared helpers of the cluster tests: a real nats-server on a free port, a cluster in-process."""

from __future__ import annotations

import asyncio
import contextlib
from pathlib import Path

from utm4d.cluster.bus import Bus, ClusterConfig
from utm4d.cluster.gateway import Gateway
from utm4d.cluster.launcher import free_port, start_nats, stop
from utm4d.cluster.monitor import Monitor
from utm4d.hub import HubConfig, HubServer, TokenStore


class NatsServer:
    """``nats-server -js`` with its store under ``root``, on a free loopback port (restartable)."""

    def __init__(self, root: Path, port: int | None = None):
        self.root = Path(root)
        self.port = port or free_port()
        self.proc = None

    @property
    def url(self) -> str:
        return f"nats://127.0.0.1:{self.port}"

    def start(self) -> "NatsServer":
        self.proc = start_nats(self.root, self.port, self.root / "nats.log")
        return self

    def stop(self) -> None:
        if self.proc is not None:
            stop(self.proc)
            self.proc = None

    def kill(self) -> None:
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait(5)
            self.proc = None


@contextlib.contextmanager
def nats_server(root: Path):
    srv = NatsServer(root).start()
    try:
        yield srv
    finally:
        srv.stop()


def cluster_config(hub: HubConfig, tile_size: float = 100.0, max_speed: float = 8.0, lease: float | None = None,
                   block: int = 1) -> ClusterConfig:
    return ClusterConfig(hub=hub, tile_size=tile_size, max_speed=max_speed, lease=lease, block=block)


class InProcessCluster:
    """G gateways (real uvicorn servers on free ports) and M monitors, in this event loop."""

    def __init__(self, url: str, cfg: ClusterConfig, tokens: TokenStore, gateways: int = 2, monitors: int = 2):
        self.url, self.cfg, self.tokens = url, cfg, tokens
        self.n_gateways, self.n_monitors = gateways, monitors
        self.gateways: list[Gateway] = []
        self.servers: list[HubServer] = []
        self.monitors: list[Monitor] = []
        self._stack = contextlib.AsyncExitStack()
        self._buses: list[Bus] = []

    async def __aenter__(self) -> "InProcessCluster":
        try:
            for k in range(self.n_monitors):
                await self.add_monitor(f"m{k}")
            for k in range(self.n_gateways):
                await self.add_gateway(f"g{k}")
        except BaseException:
            await self.__aexit__(None, None, None)
            raise
        return self

    async def add_monitor(self, member: str) -> Monitor:
        bus = await Bus.connect(self.url, member)
        self._buses.append(bus)
        mon = Monitor(self.cfg, bus, member)
        await self._stack.enter_async_context(mon.running())
        self.monitors.append(mon)
        return mon

    async def add_gateway(self, member: str) -> Gateway:
        bus = await Bus.connect(self.url, member)
        self._buses.append(bus)
        gw = Gateway(self.cfg, self.tokens, bus, member)
        srv = HubServer(gw)
        await self._stack.enter_async_context(srv)
        self.gateways.append(gw)
        self.servers.append(srv)
        return gw

    @property
    def urls(self) -> list[str]:
        return [s.url for s in self.servers]

    async def __aexit__(self, *exc) -> None:
        await self._stack.aclose()
        for b in self._buses:
            await b.close()


async def until(pred, timeout: float = 10.0, what: str = "condition") -> None:
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    while not pred():
        if loop.time() - t0 > timeout:
            raise AssertionError(f"{what} not reached within {timeout} s")
        await asyncio.sleep(0.05)
