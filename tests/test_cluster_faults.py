"""The real ``utm4d cluster`` (NATS + 2 gateways + 2 monitors as processes) under faults: a monitor
SIGKILLed 8 s before three drones cross one point on a tile border (the issue's acceptance test), a
gateway SIGKILLed mid-flight. Simulated drones on HubClient, split over the two gateways."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from utm4d.cluster.launcher import free_port
from utm4d.cluster.tiles import preferred_owner, tile_of
from utm4d.hub_client import HubClient

from hubsim import SimDrone, converging, flown_min_distance, stop_processes

DELTA, TAU, HORIZON, TILE = 10.0, 1.0, 12.0, 200.0
TOKENS = {"top": "token-of-top-0123456789", "mid": "token-of-mid-0123456789", "low": "token-of-low-0123456789"}
PRIORITY = {"top": 2, "mid": 1, "low": 0}


def tokens_file(path: Path) -> Path:
    path.write_text("".join(f"{k}: {{token: {v}, priority: {PRIORITY[k]}}}\n" for k, v in TOKENS.items()))
    path.chmod(0o600)
    return path


def border_point(members=("m0", "m1")) -> tuple[float, float]:
    """A point on the vertical border x = 0 between tiles (-1, j) and (0, j) of different monitors."""
    for j in range(0, 60):
        if preferred_owner((-1, j), list(members)) != preferred_owner((0, j), list(members)):
            return 0.0, (j + 0.5) * TILE
    raise AssertionError("no split border")


def start_cluster(tmp_path: Path, port: int) -> tuple[subprocess.Popen, dict]:
    data = tmp_path / "cluster"
    cmd = [sys.executable, "-m", "utm4d.cli", "cluster", "--data-dir", str(data), "--port", str(port),
           "--gateways", "2", "--monitors", "2", "--tile-size", str(TILE), "--delta", str(DELTA), "--tau", str(TAU),
           "--horizon", str(HORIZON), "--cluster-max-speed", "13", "--tokens", str(tokens_file(tmp_path / "tokens.yaml")),
           "--log-level", "info"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(tmp_path / "cluster.err", "wb"))
    deadline = time.monotonic() + 90
    while not (data / "cluster.json").exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            stop_processes([proc])
            raise AssertionError(f"utm4d cluster did not start: {(tmp_path / 'cluster.err').read_text()[-3000:]}")
        time.sleep(0.1)
    return proc, json.loads((data / "cluster.json").read_text())


def pid_of(info: dict, member: str) -> int:
    return next(c["pid"] for c in info["components"] if c.get("id") == member)


@pytest.mark.cpu(2)
@pytest.mark.slow
async def test_monitor_sigkilled_8_s_before_a_three_drone_border_crossing(tmp_path):
    """Three drones cross one point on the border of two tiles held by two monitors, split over two
    gateways; the monitor holding the lower-priority drones' tile (it has started resolving: the
    crossing came into the 12 s horizon 13 s before it) is SIGKILLed 8 s before the crossing. The
    other monitor takes its tiles over within tau, goes on from the revisions in JetStream (the
    numbering continues, nothing is undone) and finishes the resolution: every pair stays >= delta
    apart and the top-priority drone is never revised."""
    port = free_port()
    proc, info = start_cluster(tmp_path, port)
    urls = [f"http://127.0.0.1:{port}", f"http://127.0.0.1:{port + 1}"]
    try:
        point = border_point()
        cross_t = 22.0
        plans = {"top": converging("top", 2, point, 180.0, cross_t),   # from the west (tile -1)
                 "mid": converging("mid", 1, point, 60.0, cross_t),    # from the north-east (tile 0)
                 "low": converging("low", 0, point, -60.0, cross_t)}   # from the south-east (tile 0)
        epoch = time.time() + 8.0
        gw = {"top": urls[0], "mid": urls[0], "low": urls[1]}
        clients = {k: HubClient(gw[k], p, TOKENS[k], epoch=epoch) for k, p in plans.items()}
        for c in clients.values():
            await c.start()
        try:
            for c in clients.values():
                await c.wait_accepted(30)
            drones = {k: SimDrone(c) for k, c in clients.items()}
            east = tile_of(5.0, point[1], TILE)
            kill_at = epoch + cross_t - 8.0
            killed: dict = {}

            async def kill() -> None:
                async with httpx.AsyncClient(base_url=urls[0], timeout=5) as http:
                    while time.time() < kill_at:
                        await asyncio.sleep(0.05)
                    members = (await http.get("/health")).json()["cluster"]["members"]
                    owner = next(mb["id"] for mb in members if mb["role"] == "monitor" and mb["tiles"]
                                 and list(east) in mb["tiles"])
                    os.kill(pid_of(info, owner), signal.SIGKILL)
                    killed.update(member=owner, at=time.time())

            async with asyncio.TaskGroup() as tg:
                for d in drones.values():
                    tg.create_task(d.fly(cross_t + 6.0))
                tg.create_task(kill())
            async with httpx.AsyncClient(base_url=urls[1], timeout=5) as http:
                stats = (await http.get("/stats")).json()
                health = (await http.get("/health")).json()
        finally:
            for c in clients.values():
                await c.stop()
        survivor = next(m for m in ("m0", "m1") if m != killed["member"])
        took = [t for t in stats["cluster"]["monitors"][survivor]["takeovers"] if killed["member"] in t["from"]]
        assert took and took[0]["time"] - killed["at"] <= TAU + 0.5, took  # lease 0.5 s + one scan, with slack
        assert list(east) in [list(t) for t in took[0]["tiles"]]
        alive = {mb["id"]: mb["alive"] for mb in health["cluster"]["members"]}
        assert alive[killed["member"]] is False and alive[survivor] is True
        for a, b in (("top", "mid"), ("top", "low"), ("mid", "low")):
            assert flown_min_distance(drones[a], drones[b]) >= DELTA, (a, b)
        top = clients["top"]
        assert top.revision == 0 and top.revisions.empty()
        revised = []
        for k in ("mid", "low"):
            while not clients[k].revisions.empty():
                revised.append((k, clients[k].revisions.get_nowait()))
        assert revised, "the crossing was never resolved"
        for k in ("mid", "low"):  # one numbering across the takeover: 1, 2, ... none lost or repeated
            numbers = [u.revision for who, u in revised if who == k]
            assert numbers == list(range(1, clients[k].revision + 1)), (k, numbers)
        held = [c for c in stats["cluster"]["monitors"][survivor].get("tiles", []) if c == list(east)]
        assert held, "the survivor does not hold the tile it took over"
    finally:
        stop_processes([proc])
    assert proc.returncode == 0


@pytest.mark.cpu(2)
@pytest.mark.slow
async def test_gateway_sigkilled_mid_flight_its_drones_fly_on_through_the_other(tmp_path):
    """The gateway holding two drones is SIGKILLed mid-flight: their clients register with the other
    gateway (same revision numbering), the conflict between them is still resolved, flown >= delta."""
    port = free_port()
    proc, info = start_cluster(tmp_path, port)
    urls = [f"http://127.0.0.1:{port}", f"http://127.0.0.1:{port + 1}"]
    try:
        point = (1000.0, 1000.0)
        cross_t = 22.0
        plans = {"mid": converging("mid", 1, point, 180.0, cross_t), "low": converging("low", 0, point, 90.0, cross_t)}
        epoch = time.time() + 8.0
        both = ",".join(urls)
        clients = {k: HubClient(both, p, TOKENS[k], epoch=epoch, backoff=(0.2, 1.0)) for k, p in plans.items()}
        for c in clients.values():
            await c.start()
        try:
            for c in clients.values():
                await c.wait_accepted(30)
            assert all(c.url.endswith(f":{port}/ws/drone") for c in clients.values())
            drones = {k: SimDrone(c) for k, c in clients.items()}

            async def kill() -> None:
                await asyncio.sleep(epoch + 6.0 - time.time())
                os.kill(pid_of(info, "g0"), signal.SIGKILL)

            async with asyncio.TaskGroup() as tg:
                for d in drones.values():
                    tg.create_task(d.fly(cross_t + 6.0))
                tg.create_task(kill())
            async with httpx.AsyncClient(base_url=urls[1], timeout=5) as http:
                plan_low = (await http.get("/plans/low")).json()
                traffic = (await http.get("/traffic")).json()
        finally:
            for c in clients.values():
                await c.stop()
        assert all(c.connects >= 2 and c.url.endswith(f":{port + 1}/ws/drone") for c in clients.values())
        assert flown_min_distance(drones["mid"], drones["low"]) >= DELTA
        low = clients["low"]
        assert clients["mid"].revision == 0 and low.revision >= 1
        assert plan_low["revision"] == low.revision
        by_id = {d["id"]: d for d in traffic["drones"]}
        assert by_id["low"]["revision"] == low.revision
    finally:
        stop_processes([proc])
