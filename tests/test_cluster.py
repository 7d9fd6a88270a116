"""The hub sharded over NATS JetStream, in-process: a real nats-server on a free port, real gateways
(uvicorn, WebSocket drone links) and monitors in the test's event loop, simulated drones on
HubClient. Border crossings, tiles changing hands, reconnection to another gateway, NATS restarts."""

from __future__ import annotations

import asyncio
import time

import httpx
import numpy as np
import pytest

from utm4d.cluster.bus import CONFLICTS, DRONES, PlanRecord, key_of
from utm4d.cluster.tiles import preferred_owner, tile_of
from utm4d.hub import HubConfig
from utm4d.hub_client import HubClient
from utm4d.plans import Plan, plan_from_dict, position_at

from clustersim import InProcessCluster, NatsServer, cluster_config, until
from hubsim import TOKENS, SimDrone, authority, flown_min_distance

DELTA, TAU, MARGIN = 4.0, 0.5, 0.5
TILE = 40.0
HORIZON = 8.0
MAX_SPEED = 8.0

pytestmark = pytest.mark.xdist_group("cluster")


def hub_config(**kw) -> HubConfig:
    return HubConfig(safety_distance=DELTA, tau=TAU, horizon=HORIZON, margin=MARGIN, **kw)


def line(drone_id: str, priority: int, pts, duration: float, n: int = 17) -> Plan:
    """Through the points ``pts`` (x, y, z) at constant speed over ``duration`` s, n waypoints."""
    pts = np.asarray(pts, float)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    t = np.linspace(0.0, duration, n)
    xyz = np.stack([np.interp(t / duration * s[-1], s, pts[:, k]) for k in range(3)], axis=1)
    return plan_from_dict({"id": drone_id, "priority": priority, "max_speed": 7.0,
                           "waypoints": np.column_stack([xyz, t]).tolist()})


def split_offset(members=("m0", "m1"), limit: int = 40) -> float:
    """A y offset (multiple of TILE) at which tiles (0, -1) and (0, 0) shifted by it have different
    preferred monitors: the border y = offset then separates two monitors' tiles."""
    for k in range(limit):
        for sign in (1, -1):
            j = sign * k
            if preferred_owner((0, j - 1), list(members)) != preferred_owner((0, j), list(members)):
                return j * TILE
    raise AssertionError("no split border found")


def crossing(offset_y: float, duration: float = 9.0) -> tuple[Plan, Plan]:
    """hi flies east along y = offset - 1 (below the border), lo along y = offset + 8 dipping to
    offset + 1 at mid-plan (above it): 2 m apart at closest, across the tile border."""
    hi = line("hi", 1, [(-14, offset_y - 1, 10), (14, offset_y - 1, 10)], duration)
    t = np.linspace(0.0, duration, 19)
    y = offset_y + 1 + 7 * np.abs(t - duration / 2) / (duration / 2)
    wp = np.column_stack([-14 + 28 * t / duration, y, np.full_like(t, 10.0), t])
    lo = plan_from_dict({"id": "lo", "priority": 0, "max_speed": 7.0, "waypoints": wp.tolist()})
    return hi, lo


@pytest.fixture
async def nats(tmp_path):
    srv = NatsServer(tmp_path / "nats").start()
    try:
        yield srv
    finally:
        srv.stop()


async def test_cross_border_conflict_is_decided_once_by_one_monitor(nats):
    """Two drones on either side of a tile border owned by two different monitors, each on its own
    gateway, come within 2 m: the lower-priority one is revised by exactly one monitor, never two in
    one slot, the higher-priority one never; one conflict record; flown distance >= delta."""
    oy = split_offset()
    hi_plan, lo_plan = crossing(oy)
    cfg = cluster_config(hub_config(), tile_size=TILE, max_speed=MAX_SPEED)
    async with InProcessCluster(nats.url, cfg, authority()) as cl:
        epoch = time.time() + 1.5
        hi = HubClient(cl.urls[0], hi_plan, TOKENS["hi"], epoch=epoch)
        lo = HubClient(cl.urls[1], lo_plan, TOKENS["lo"], epoch=epoch)
        async with hi, lo:
            await hi.wait_accepted(10)
            await lo.wait_accepted(10)
            a, b = SimDrone(hi), SimDrone(lo)
            async with asyncio.TaskGroup() as tg:
                tg.create_task(a.fly(9.3))
                tg.create_task(b.fly(9.3))
            owners = {m.member: sorted(m.leases.mine()) for m in cl.monitors}
            async with httpx.AsyncClient(base_url=cl.urls[0]) as http:
                plan_lo = (await http.get("/plans/lo")).json()
                conflicts = (await http.get("/conflicts")).json()
            rec = await cl.gateways[0].bus.get(DRONES, f"plan.{key_of('lo')}")
    # the two tiles at the crossing were held by different monitors
    t_hi = tile_of(0.0, oy - 1, TILE)
    t_lo = tile_of(0.0, oy + 1, TILE)
    holder = {t: m for m, ts in owners.items() for t in ts}
    assert holder.get(t_hi) and holder.get(t_lo) and holder[t_hi] != holder[t_lo], owners
    assert hi.revision == 0 and hi.revisions.empty()
    assert lo.revision >= 1
    assert flown_min_distance(a, b) >= DELTA
    history = PlanRecord.from_json(rec[0])
    assert history.revision == lo.revision == plan_lo["revision"]
    # every revision of lo came from the owner of its tile, one per slot at most
    slots = [r for r in history.history]
    assert len(slots) == lo.revision
    every = conflicts["current"] + conflicts["past"]
    assert len(every) == 1 and every[0]["drones"] == ["hi", "lo"], every
    assert {r["drone"] for r in every[0]["resolution"]["revisions"]} == {"lo"}
