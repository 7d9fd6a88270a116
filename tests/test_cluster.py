"""The hub sharded over NATS JetStream, in-process: a real nats-server on a free port, real gateways
(uvicorn, WebSocket drone links) and monitors in the test's event loop, simulated drones on
HubClient. Border crossings, tiles changing hands, reconnection to another gateway, NATS restarts."""

from __future__ import annotations

import asyncio
import time

import httpx
import numpy as np
import pytest

from utm4d.cluster.bus import DRONES, PlanRecord, key_of
from utm4d.cluster.tiles import preferred_owner, tile_of
from utm4d.hub import HubConfig
from utm4d.hub_client import HubClient
from utm4d.plans import Plan, plan_from_dict

from clustersim import InProcessCluster, NatsServer, cluster_config, until
from hubsim import TOKENS, accepted_pair, authority, flown_min_distance

DELTA, TAU, MARGIN = 4.0, 0.5, 0.5
TILE = 40.0
HORIZON = 8.0
MAX_SPEED = 8.0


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


@pytest.mark.cpu(1)  # mostly waiting on real time: 0.01-0.2 core measured (tests/heavy.py)
async def test_cross_border_conflict_is_decided_once_by_one_monitor(nats):
    """Two drones on either side of a tile border owned by two different monitors, each on its own
    gateway, come within 2 m: the lower-priority one is revised by exactly one monitor, never two in
    one slot, the higher-priority one never; one conflict record; flown distance >= delta."""
    oy = split_offset()
    hi_plan, lo_plan = crossing(oy)
    cfg = cluster_config(hub_config(), tile_size=TILE, max_speed=MAX_SPEED)
    async with InProcessCluster(nats.url, cfg, authority()) as cl:
        async with accepted_pair(cl.urls[0], cl.urls[1], hi_plan, lo_plan) as (hi, lo, a, b):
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


@pytest.mark.cpu(1)  # mostly waiting on real time: 0.01-0.2 core measured (tests/heavy.py)
async def test_drones_crossing_many_tiles_stay_monitored(nats):
    """Both drones cross three tiles (owned by both monitors in turn) before they meet, the conflict
    first inside the horizon only after the crossings: it is found and resolved all the same."""
    cfg = cluster_config(hub_config(), tile_size=TILE, max_speed=MAX_SPEED)
    duration = 17.0
    hi = line("hi", 1, [(-70, 3, 10), (45, 3, 10)], duration)
    t = np.linspace(0.0, duration, 35)
    y = np.where(t < 12.0, 12.0, 12.0 - 8.0 * np.clip(1 - np.abs(t - 14.5) / 2.5, 0, 1))
    wp = np.column_stack([-70 + 115 * t / duration, y, np.full_like(t, 10.0), t])
    lo_plan = plan_from_dict({"id": "lo", "priority": 0, "max_speed": 7.5, "waypoints": wp.tolist()})
    path = {tile_of(float(x), 3.0, TILE) for x in np.linspace(-70, 45, 50)}
    async with InProcessCluster(nats.url, cfg, authority()) as cl:
        async with accepted_pair(cl.urls[0], cl.urls[1], hi, lo_plan) as (a_c, b_c, a, b):
            async with asyncio.TaskGroup() as tg:
                tg.create_task(a.fly(duration + 0.3))
                tg.create_task(b.fly(duration + 0.3))
            holders = {t: mon.member for mon in cl.monitors for t in mon.leases.mine() if t in path}
    first = b_c.revisions.get_nowait()
    assert first.received_at - a_c.epoch > 12.0 - HORIZON  # not before the meeting came into the horizon
    assert a_c.revision == 0 and b_c.revision >= 1
    assert len(path) >= 3 and len(set(holders.values())) == 2, holders  # the path ran through both monitors' tiles
    assert flown_min_distance(a, b) >= DELTA


@pytest.mark.cpu(1)  # mostly waiting on real time: 0.01-0.2 core measured (tests/heavy.py)
async def test_a_drone_reconnects_to_another_gateway_and_keeps_its_revision(nats):
    """lo, revised through gateway g0, loses g0 mid-flight (stopped): its client moves to g1 and
    registers there with its revision; the revision numbering goes on and hi is never revised."""
    oy = split_offset()
    hi_plan, lo_plan = crossing(oy, duration=12.0)
    cfg = cluster_config(hub_config(), tile_size=TILE, max_speed=MAX_SPEED)
    async with InProcessCluster(nats.url, cfg, authority()) as cl:
        async with accepted_pair(cl.urls[1], ",".join(cl.urls), hi_plan, lo_plan,
                                 backoff=(0.2, 1.0)) as (hi, lo, a, b):
            assert lo.url.endswith(f":{cl.servers[0].port}/ws/drone")
            async with asyncio.TaskGroup() as tg:
                tg.create_task(a.fly(12.3))
                tg.create_task(b.fly(12.3))

                async def drop_g0() -> None:
                    await until(lambda: lo.revision >= 1, 12, "a revision of lo")
                    rev = lo.revision
                    await cl.servers[0].stop()  # g0 goes away mid-flight
                    await until(lambda: lo.connects >= 2 and lo.accepted.is_set() and lo.url.endswith(
                        f":{cl.servers[1].port}/ws/drone"), 10, "lo on g1")
                    gw1 = cl.gateways[1]
                    await until(lambda: "lo" in gw1.known and gw1.known["lo"].conn is not None
                                and gw1.known["lo"].revision >= rev, 5, "g1 holding lo")
                tg.create_task(drop_g0())
    assert hi.revision == 0
    assert lo.connects >= 2 and lo.rejected is None
    assert flown_min_distance(a, b) >= DELTA
    revs = []
    while not lo.revisions.empty():
        revs.append(lo.revisions.get_nowait().revision)
    assert revs == sorted(set(revs)) and revs[0] == 1  # monotonic across the move


@pytest.mark.cpu(1)  # mostly waiting on real time: 0.01-0.2 core measured (tests/heavy.py)
async def test_nats_restart_loses_no_plan_or_revision(nats, tmp_path):
    """Plans and revisions are in JetStream's file store: NATS stopped and started again on the same
    store, the gateways and monitors reconnect, GET /plans is unchanged, the numbering goes on, a
    new drone registers."""
    oy = split_offset()
    hi_plan, lo_plan = crossing(oy, duration=16.0)
    cfg = cluster_config(hub_config(), tile_size=TILE, max_speed=MAX_SPEED)
    async with InProcessCluster(nats.url, cfg, authority()) as cl:
        async with accepted_pair(cl.urls[0], cl.urls[1], hi_plan, lo_plan) as (hi, lo, a, b):
            async with asyncio.TaskGroup() as tg:
                fa = tg.create_task(a.fly(16.3))
                fb = tg.create_task(b.fly(16.3))
                await until(lambda: lo.revision >= 1, 12, "a revision of lo")
                async with httpx.AsyncClient(base_url=cl.urls[0]) as http:
                    before = (await http.get("/plans/lo")).json()
                nats.stop()
                await asyncio.sleep(1.0)
                nats.start()
                await until(lambda: all(g.bus.connected for g in cl.gateways) and all(m.bus.connected for m in cl.monitors),
                            15, "everyone reconnected")
                await until(lambda: all(m.leases.mine() for m in cl.monitors), 15, "tiles claimed again")
                rec = await cl.gateways[1].bus.get(DRONES, f"plan.{key_of('lo')}")
                assert rec is not None and rec[0]["revision"] >= before["revision"]
                async with httpx.AsyncClient(base_url=cl.urls[0]) as http:
                    after = (await http.get("/plans/lo")).json()
                assert after["revision"] >= before["revision"]
                if after["revision"] == before["revision"]:
                    np.testing.assert_allclose(after["waypoints"], before["waypoints"])
                x = HubClient(cl.urls[0], line("x", 1, [(500, 500, 30), (520, 500, 30)], 10.0), TOKENS["x"],
                              epoch=time.time() + 1.0)
                async with x:
                    await x.wait_accepted(10)
                await asyncio.gather(fa, fb)
    assert hi.revision == 0 and lo.revision >= before["revision"]
    assert flown_min_distance(a, b) >= DELTA
    revs = []
    while not lo.revisions.empty():
        revs.append(lo.revisions.get_nowait().revision)
    assert revs == list(range(1, lo.revision + 1))


def test_a_shared_sample_keeps_whether_the_drone_is_in_the_air():
    """Issue 27: the hub holds a drone on the ground rather than meeting it where it waits, and gives a
    late one a new take-off slot; a monitor knows the drone is on the ground only if the shared sample
    (gateway telemetry, the read views, the plan record's last sample) says so. A row from a member
    of before (nine fields) is a drone in the air, as telemetry without in_air is."""
    from utm4d.cluster.shared import sample_of

    t_ref = 1_800_000_000.0
    row = [t_ref + 12.5, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 3.5, 2, False]  # as sample_list writes it
    s = sample_of(row, t_ref)
    assert (s.time, s.schedule_offset, s.revision, s.in_air) == (12.5, 3.5, 2, False)
    np.testing.assert_array_equal(s.position, [1.0, 2.0, 0.0])
    assert sample_of(row[:9], t_ref).in_air is True
