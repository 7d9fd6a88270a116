"""The same tests on both deployments: the single hub (``utm4d serve``: :class:`Hub` under
:class:`HubServer`) and the cluster (2 gateways + 2 monitors over a real nats-server). What a drone
and a reader see must not depend on the deployment: registration and its refusals, the authority
over ranks, bad input, telemetry rules, revisions of the lower-priority drone only, the read API."""

from __future__ import annotations

import asyncio
import json
import time

import httpx
import numpy as np
import pytest
from websockets.asyncio.client import connect

from utm4d import messages as m
from utm4d.hub import Hub, HubServer, Journal
from utm4d.hub_client import drone_link_url
from utm4d.plans import Plan

from clustersim import InProcessCluster, NatsServer, cluster_config
from hubsim import TOKENS, accepted_pair, authority, flown_min_distance
from test_cluster import DELTA, MAX_SPEED, TILE, crossing, hub_config, line, split_offset
from test_hub import closed, raw_register


class Deployment:
    def __init__(self, kind: str, urls: list[str]):
        self.kind, self.urls = kind, urls

    def url(self, k: int) -> str:
        """The k-th drone's hub: the single hub, or the gateways in turn."""
        return self.urls[k % len(self.urls)]


@pytest.fixture(params=["serve", "cluster"])
async def deployment(request, tmp_path):
    if request.param == "serve":
        h = Hub(hub_config(), authority(), Journal(tmp_path / "journal.sqlite"))
        async with HubServer(h) as srv:
            yield Deployment("serve", [srv.url])
        return
    nats = NatsServer(tmp_path / "nats").start()
    try:
        cfg = cluster_config(hub_config(), tile_size=TILE, max_speed=MAX_SPEED)
        async with InProcessCluster(nats.url, cfg, authority()) as cl:
            yield Deployment("cluster", cl.urls)
    finally:
        nats.stop()


def plan_at(drone_id: str, y: float = 0.0) -> Plan:
    return line(drone_id, 0, [(0, y, 10), (10, y, 10)], 8.0, n=9)


async def test_registration_accepted_and_refused(deployment):
    ws, reply = await raw_register(deployment.url(0), "hi", TOKENS["hi"], plan_at("hi"))
    assert isinstance(reply, m.Accepted) and reply.id == "hi" and reply.priority == 1  # the authority's rank
    assert [o.field for o in reply.overridden] == ["priority"]
    for k, (drone_id, token) in enumerate([("hi", "wrong-token-000000"), ("nobody", TOKENS["hi"]), ("lo", TOKENS["hi"])]):
        bad, reply = await raw_register(deployment.url(k + 1), drone_id, token, plan_at(drone_id))
        assert isinstance(reply, m.Rejected) and "token" in reply.reason and TOKENS["hi"] not in reply.reason
        assert await closed(bad)
    wp = plan_at("lo").waypoints.copy()
    wp[3, 3] = wp[2, 3]
    bad, reply = await raw_register(deployment.url(1), "lo", TOKENS["lo"], Plan("lo", 0, 6.0, wp))
    assert isinstance(reply, m.Rejected) and "waypoints[3].t" in reply.reason
    other = await connect(drone_link_url(deployment.url(1)))
    await other.send(m.dump(m.Ack(revision=1)))
    err = m.parse_hub_message(await other.recv())
    assert isinstance(err, m.Error) and err.code == "state"
    assert await closed(other)
    async with httpx.AsyncClient(base_url=deployment.url(1)) as http:
        t0 = time.monotonic()
        while True:  # the other gateway sees the registration through the shared state
            ids = {d["id"] for d in (await http.get("/traffic")).json()["drones"]}
            if ids == {"hi"} or time.monotonic() - t0 > 5:
                break
            await asyncio.sleep(0.05)
        assert ids == {"hi"}
        plan = (await http.get("/plans/hi")).json()
        assert plan["priority"] == 1 and plan["declared"]["priority"] == 0
    await ws.close()


async def test_telemetry_only_for_self_and_bad_input_survived(deployment):
    ws_hi, _ = await raw_register(deployment.url(0), "hi", TOKENS["hi"], plan_at("hi"))
    evil, _ = await raw_register(deployment.url(1), "x", TOKENS["x"], plan_at("x", 30.0))
    await ws_hi.send(m.dump(m.Telemetry(time=time.time(), position=[5, 5, 5], velocity=[0, 0, 0], id="x")))
    err = m.parse_hub_message(await asyncio.wait_for(ws_hi.recv(), 5))
    assert isinstance(err, m.Error) and err.code == "forbidden"
    await evil.send(m.dump(m.Ack(revision=7)))
    err = m.parse_hub_message(await asyncio.wait_for(evil.recv(), 5))
    assert isinstance(err, m.Error) and err.code == "state"
    for text in ["{oops", "[]", '{"v": 9, "type": "ack", "revision": 1}',
                 '{"v": 1, "type": "telemetry", "time": 1, "position": [NaN, 0, 0], "velocity": [0, 0, 0]}',
                 json.dumps({"v": 1, "type": "telemetry", "time": time.time(), "position": [0, 0, 0],
                             "velocity": [0, 0, 0], "revision": 5})]:
        await evil.send(text)
        assert isinstance(m.parse_hub_message(await asyncio.wait_for(evil.recv(), 5)), m.Error), text
    await evil.send("x" * (m.MAX_MESSAGE_BYTES + 10))
    assert await closed(evil)
    await ws_hi.send(m.dump(m.Telemetry(time=time.time(), position=[1, 2, 3], velocity=[0, 0, 0])))
    async with httpx.AsyncClient(base_url=deployment.url(0)) as http:
        t0 = time.monotonic()
        while True:
            drones = {d["id"]: d for d in (await http.get("/traffic")).json()["drones"]}
            if drones.get("hi", {}).get("position") is not None or time.monotonic() - t0 > 5:
                break
            await asyncio.sleep(0.05)
        np.testing.assert_allclose(drones["hi"]["position"], [1, 2, 3])
        assert set(drones) == {"hi", "x"}
        assert (await http.get("/health")).status_code == 200
    await ws_hi.close()


@pytest.mark.cpu(1)  # mostly waiting on real time: 0.01-0.2 core measured (tests/heavy.py)
async def test_conflict_revises_only_the_lower_priority_drone(deployment):
    hi_plan, lo_plan = crossing(split_offset())
    original = lo_plan.waypoints.copy()
    async with accepted_pair(deployment.url(0), deployment.url(1), hi_plan, lo_plan) as (hi, lo, a, b):
        async with asyncio.TaskGroup() as tg:
            tg.create_task(a.fly(9.3))
            tg.create_task(b.fly(9.3))
        await asyncio.sleep(0.3)  # the last ack reaches the shared state
        async with httpx.AsyncClient(base_url=deployment.url(0)) as http:
            traffic = (await http.get("/traffic")).json()
            conflicts = (await http.get("/conflicts")).json()
            plan_lo = (await http.get("/plans/lo")).json()
            plan_hi = (await http.get("/plans/hi")).json()
            assert (await http.get("/plans/nobody")).status_code == 404
    assert hi.revision == 0 and hi.revisions.empty()
    updates = []
    while not lo.revisions.empty():
        updates.append(lo.revisions.get_nowait())
    assert [u.revision for u in updates] == list(range(1, lo.revision + 1)) and lo.revision >= 1
    first = updates[0].reason.conflicts[0]
    assert first.other == "hi" and first.other_priority == 1 and first.distance < DELTA
    assert not np.array_equal(lo.plan.waypoints, original)
    assert flown_min_distance(a, b) >= DELTA
    by_id = {d["id"]: d for d in traffic["drones"]}
    assert by_id["lo"]["revision"] == lo.revision and by_id["hi"]["revision"] == 0
    assert by_id["lo"]["acked_revision"] == lo.revision
    assert plan_lo["revision"] == lo.revision and plan_lo["reason"]["conflicts"][0]["other"] == "hi"
    np.testing.assert_allclose(plan_lo["waypoints"], lo.plan.waypoints)
    assert plan_hi["revision"] == 0 and plan_hi["history"] == []
    every = conflicts["current"] + conflicts["past"]
    # one pair, one conflict; a second episode may follow (lo's tracking after a revision that keeps
    # PX4's acceleration limits brings it under the trigger again): only ever lo revised
    assert 1 <= len(every) <= 2 and all(c["drones"] == ["hi", "lo"] for c in every)
    assert {r["drone"] for c in every for r in c["resolution"]["revisions"]} == {"lo"}
