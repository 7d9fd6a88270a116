"""The UTM hub over real sockets: uvicorn in-process on a free port, real WebSocket clients.

Simulated drones are plain async loops that fly their current plan with perfect tracking and talk
to the hub through :class:`utm4d.hub_client.HubClient` (no MAVSDK, no mock of the hub).
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from websockets.asyncio.client import connect
from websockets.asyncio.server import serve as ws_serve
from websockets.exceptions import ConnectionClosed

from utm4d import messages as m
from utm4d.hub import (
    Hub,
    HubConfig,
    HubServer,
    TokenStore,
    add_drone,
    ensure_tokens_file,
    estimate_trajectory,
    read_tokens,
    splice_revision,
)
from utm4d.hub_client import HubClient, drone_link_url
from utm4d.hub import Journal
from utm4d.plans import Plan, plan_from_dict, position_at
from hypothesis import given, settings
from hypothesis import strategies as st

from hubsim import TOKENS, SimDrone, authority, crossing_pair, flown_min_distance

DELTA, TAU, MARGIN = 4.0, 0.5, 0.5


def straight(drone_id: str, priority: int, a, b, duration: float = 8.0, n: int = 9) -> Plan:
    a, b = np.asarray(a, float), np.asarray(b, float)
    wp = [[*(a + (b - a) * k / (n - 1)), duration * k / (n - 1)] for k in range(n)]
    return plan_from_dict({"id": drone_id, "priority": priority, "max_speed": 6.0, "waypoints": wp})


def dipping(drone_id: str, priority: int, duration: float = 8.0) -> Plan:
    """Along x at y = 8 m, dipping to y = 1 m at mid-plan: 1 m from `straight` along y = 0."""
    t = np.linspace(0.0, duration, 17)
    wp = np.column_stack([-12 + 24 * t / duration, 1 + 7 * np.abs(t - duration / 2) / (duration / 2),
                          np.full_like(t, 10.0), t])
    return plan_from_dict({"id": drone_id, "priority": priority, "max_speed": 6.0, "waypoints": wp.tolist()})


@pytest.fixture
async def hub(tmp_path):
    cfg = HubConfig(safety_distance=DELTA, tau=TAU, horizon=10.0, margin=MARGIN)
    h = Hub(cfg, authority(), Journal(tmp_path / "journal.sqlite"))
    async with HubServer(h) as srv:
        yield h, srv


def free_udp_port() -> int:
    """A UDP port free right now on 127.0.0.1 (bound and released)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


async def raw_register(url: str, drone_id: str, token: str, plan: Plan | None = None, revision: int = 0):
    """Open a raw WebSocket, send `register`, return (socket, parsed reply)."""
    plan = plan or straight(drone_id, 0, (0, 0, 10), (10, 0, 10))
    ws = await connect(drone_link_url(url))
    reg = m.Register(id=drone_id, token=token, epoch=time.time(), plan=m.PlanBody.from_plan(plan), revision=revision)
    await ws.send(m.dump(reg))
    return ws, m.parse_hub_message(await asyncio.wait_for(ws.recv(), 5))


async def closed(ws) -> bool:
    try:
        await asyncio.wait_for(ws.recv(), 5)
    except ConnectionClosed:
        return True
    return False


async def until(pred, timeout: float = 5.0) -> None:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("condition not reached in time")
        await asyncio.sleep(0.02)


# ---------------------------------------------------------------------------------------------
# registration and security


async def test_register_accepted_and_rejected(hub):
    h, srv = hub
    ws, reply = await raw_register(srv.url, "hi", TOKENS["hi"])
    assert isinstance(reply, m.Accepted) and reply.id == "hi" and reply.tau == TAU
    assert reply.telemetry_period <= 0.5  # >= 2 Hz
    for drone_id, token in [("hi", "wrong-token-000000"), ("nobody", TOKENS["hi"]), ("lo", TOKENS["hi"])]:
        bad, reply = await raw_register(srv.url, drone_id, token)
        assert isinstance(reply, m.Rejected), (drone_id, reply)
        assert "token" in reply.reason and TOKENS["hi"] not in reply.reason
        assert await closed(bad)
    assert "lo" not in h.drones and "nobody" not in h.drones and h.rejections == 3
    # a plan that is not flyable is rejected with the field and index named
    wp = straight("lo", 0, (0, 0, 10), (10, 0, 10)).waypoints.copy()
    wp[3, 3] = wp[2, 3]
    bad, reply = await raw_register(srv.url, "lo", TOKENS["lo"], Plan("lo", 0, 6.0, wp))
    assert isinstance(reply, m.Rejected) and "waypoints[3].t" in reply.reason
    assert await closed(bad)
    # the first message must be `register`
    other = await connect(drone_link_url(srv.url))
    await other.send(m.dump(m.Ack(revision=1)))
    err = m.parse_hub_message(await other.recv())
    assert isinstance(err, m.Error) and err.code == "state"
    assert await closed(other)
    # the accepted link is still served
    await ws.send(m.dump(m.Telemetry(time=time.time(), position=[1, 2, 3], velocity=[0, 0, 0])))
    await until(lambda: h.drones["hi"].sample is not None)
    await ws.close()


async def test_telemetry_only_for_self(hub):
    h, srv = hub
    ws_hi, _ = await raw_register(srv.url, "hi", TOKENS["hi"])
    ws_lo, _ = await raw_register(srv.url, "lo", TOKENS["lo"])
    await ws_hi.send(m.dump(m.Telemetry(time=time.time(), position=[5, 5, 5], velocity=[0, 0, 0], id="lo")))
    err = m.parse_hub_message(await asyncio.wait_for(ws_hi.recv(), 5))
    assert isinstance(err, m.Error) and err.code == "forbidden"
    assert h.drones["lo"].sample is None and h.drones["hi"].sample is None
    await ws_hi.send(m.dump(m.Telemetry(time=time.time(), position=[1, 1, 1], velocity=[0, 0, 0], id="hi")))
    await until(lambda: h.drones["hi"].sample is not None)
    np.testing.assert_allclose(h.drones["hi"].sample.position, [1, 1, 1])
    assert h.drones["lo"].sample is None
    # acking a revision that was never sent is refused
    await ws_lo.send(m.dump(m.Ack(revision=7)))
    err = m.parse_hub_message(await asyncio.wait_for(ws_lo.recv(), 5))
    assert isinstance(err, m.Error) and err.code == "state"
    await ws_hi.close()
    await ws_lo.close()


async def test_malformed_input_does_not_take_the_hub_down(hub):
    h, srv = hub
    good, _ = await raw_register(srv.url, "hi", TOKENS["hi"])
    evil, _ = await raw_register(srv.url, "x", TOKENS["x"])
    cycles = h.cycles
    garbage = ["{oops", "[]", "null", '{"v": 9, "type": "ack", "revision": 1}', '{"v": 1, "type": "nope"}',
               '{"v": 1, "type": "telemetry", "time": 1, "position": [NaN, 0, 0], "velocity": [0, 0, 0]}',
               json.dumps({"v": 1, "type": "register", "id": "hi", "token": TOKENS["hi"], "epoch": 0,
                           "plan": {"max_speed": 1, "waypoints": [[0, 0, 0, 0], [1, 0, 0, 1]]}})]
    for text in garbage:
        await evil.send(text)
        err = m.parse_hub_message(await asyncio.wait_for(evil.recv(), 5))
        assert isinstance(err, m.Error), text
    await evil.send(b"\xff\xfe binary")
    assert isinstance(m.parse_hub_message(await asyncio.wait_for(evil.recv(), 5)), m.Error)
    assert h.drones["hi"].conn is not None  # the register on x's link did not take over hi
    # an oversized frame closes that link only
    await evil.send("x" * (m.MAX_MESSAGE_BYTES + 10))
    assert await closed(evil)
    # garbage before registering: error and closed socket
    anon = await connect(drone_link_url(srv.url))
    await anon.send("definitely not json")
    assert isinstance(m.parse_hub_message(await anon.recv()), m.Error)
    assert await closed(anon)
    # the well-formed peer is still served, the read API answers, monitoring goes on
    await good.send(m.dump(m.Telemetry(time=time.time(), position=[3, 2, 1], velocity=[0, 0, 0])))
    await until(lambda: h.drones["hi"].sample is not None)
    async with httpx.AsyncClient(base_url=srv.url) as http:
        r = await http.get("/traffic")
        assert r.status_code == 200
        ids = {d["id"] for d in r.json()["drones"]}
        assert ids == {"hi", "x"}
    await until(lambda: h.cycles > cycles + 1)
    assert h.bad_messages >= len(garbage) + 2
    await good.close()


async def test_tokens_file(tmp_path):
    p = tmp_path / "sub" / "tokens.yaml"
    assert ensure_tokens_file(p) and not ensure_tokens_file(p)
    assert stat.S_IMODE(p.stat().st_mode) == 0o600
    assert read_tokens(p) == {}
    store = TokenStore(p)
    assert not store.verify("a", "anything-at-all")
    tok = add_drone(p, "a")
    assert stat.S_IMODE(p.stat().st_mode) == 0o600 and len(tok) >= 24
    os.utime(p, (time.time() + 5, time.time() + 5))  # mtime granularity: make the change visible
    assert store.verify("a", tok)  # re-read on change
    assert not store.verify("a", tok[:-1]) and not store.verify("b", tok)
    with pytest.raises(ValueError, match="already has a token"):
        add_drone(p, "a")
    with pytest.raises(ValueError, match="must match"):
        add_drone(p, "a b")
    p.write_text("- just\n- a list\n")
    with pytest.raises(ValueError, match="expected a mapping"):
        TokenStore(p)
    os.utime(p, (time.time() + 10, time.time() + 10))
    assert store.verify("a", tok)  # a broken edit keeps the previous tokens


# ---------------------------------------------------------------------------------------------
# numeric helpers


def test_estimate_trajectory_shift_anchor_horizon():
    wp = np.array([[0, 0, 0, 0.0], [10, 0, 0, 10.0], [20, 0, 0, 20.0]])
    est = estimate_trajectory(wp, now=3.2, horizon=5.0, tau=1.0)
    np.testing.assert_allclose(est[:, 3], [4, 5, 6, 7, 8])  # grid k*tau inside [now, now + horizon]
    np.testing.assert_allclose(est[:, 0], est[:, 3])
    late = estimate_trajectory(wp, now=3.2, horizon=5.0, tau=1.0, schedule_offset=2.0)
    np.testing.assert_allclose(late[:, 0], late[:, 3] - 2.0)  # 2 s late: 2 m behind at 1 m/s
    anch = estimate_trajectory(wp, now=3.2, horizon=10.0, tau=1.0, anchor=np.array([3.2, 4.0, 0.0]))
    np.testing.assert_allclose(anch[0], [3.2, 4.0, 0.0, 3.2])  # starts at the reported position
    np.testing.assert_allclose(anch[1:, 3], np.arange(4.0, 14.0))
    assert anch[1, 1] == pytest.approx(4.0 * (10 - 4) / (10 - 3.2))  # rejoins the plan at t = 10
    np.testing.assert_allclose(anch[-4:, 1], 0.0, atol=1e-12)  # t = 10..13: on the plan
    ph = estimate_trajectory(wp, now=3.2, horizon=5.0, tau=1.0, phase=0.25)
    np.testing.assert_allclose(ph[:, 3], [3.25, 4.25, 5.25, 6.25, 7.25])  # the plan's own grid
    end = estimate_trajectory(wp, now=17.5, horizon=10.0, tau=1.0)
    np.testing.assert_allclose(end[:, 3], [18, 19, 20])  # the final waypoint closes it
    assert estimate_trajectory(wp, now=20.5, horizon=10.0, tau=1.0).shape == (0, 4)
    assert estimate_trajectory(wp, now=-30.0, horizon=10.0, tau=1.0).shape == (0, 4)


def test_splice_revision_moves_only_the_span_and_keeps_the_plan_elsewhere():
    plan = np.array([[x, 0, 0, float(x)] for x in range(0, 21, 2)])  # a knot every 2 s
    plan[5, 1] = 1.0  # a corner at t = 10 s
    times = np.arange(5.0, 16.0, 1.0)  # the estimate's samples (plan s)
    disp = np.zeros((times.size, 3))
    moved = np.zeros(times.size, bool)
    moved[4:6] = True  # t = 9, 10
    disp[4:6, 1] = 3.0
    out = splice_revision(plan, times, disp, moved, rejoin=1.0)
    # every plan knot is kept; the samples' times inside the span (8..11 s) are added
    np.testing.assert_allclose(out[:, 3], [0, 2, 4, 6, 8, 9, 10, 11, 12, 14, 16, 18, 20])
    assert (np.diff(out[:, 3]) > 0).all()
    # outside the span (t <= 8, t >= 11) the plan, exactly (its corner at t = 10 is moved with the span)
    t = np.linspace(0, 20, 2001)
    outside = (t <= 8.0) | (t >= 11.0)
    np.testing.assert_array_equal(position_at(out, t[outside]), position_at(plan, t[outside]))
    np.testing.assert_allclose(out[out[:, 3] == 9, :3], [[9, 3.5, 0]])  # plan (9, 0.5) + 3 m north
    np.testing.assert_allclose(out[out[:, 3] == 10, :3], [[10, 4.0, 0]])  # the corner, displaced
    # the last moved sample closes the estimate: the displacement returns to 0 `rejoin` s later
    moved[:] = False
    moved[-1] = True
    disp[-1] = [0, 0, 2.0]
    out = splice_revision(plan, times, disp, moved, rejoin=1.5)
    np.testing.assert_allclose(position_at(out, [14.0, 15.0, 16.5, 18.0]) - position_at(plan, [14.0, 15.0, 16.5, 18.0]),
                               [[0, 0, 0], [0, 0, 2.0], [0, 0, 0], [0, 0, 0]], atol=1e-12)
    assert splice_revision(plan, times, disp, np.zeros(times.size, bool), 1.0).tolist() == plan.tolist()


def test_splice_moves_a_last_sample_one_ulp_before_the_plan_end():
    """The property test below found it in a full run: the estimate's last sample 1 ulp before the
    plan's last knot is that knot, and its displacement is the revised end (it was dropped: 0)."""
    plan = np.array([[0.0, 0, 0, 0.0], [0.0, 0, 0, 1.4757716444482731]])
    times = np.array([0.0, 1.0, 1.475771644448273])
    disp = np.array([[0.0, 0, 0], [0, 0, 0], [0, 0, 1.0]])
    out = splice_revision(plan, times, disp, np.array([False, False, True]), rejoin=1.0)
    np.testing.assert_allclose(position_at(out, times[2:]), [[0, 0, 1.0]], atol=1e-9)
    assert out[-1, 3] == plan[-1, 3]


@settings(max_examples=300, deadline=None, derandomize=True)
@given(data=st.data())
def test_splice_keeps_the_freeze_window_and_the_unmoved_corners_exactly(data):
    """Random plans (corners anywhere in time), estimates on random phases, random revisions of
    unfrozen samples: the revised plan equals the old one on [now, now + freeze) (and up to the
    first frozen sample after it), every plan corner outside the moved span is kept, and the
    revised plan goes through every moved sample's new position."""
    from utm4d.hub.cycle import frozen_samples
    from utm4d.plans import Traffic

    tau = data.draw(st.sampled_from([0.5, 1.0, 5.0]))
    n = data.draw(st.integers(2, 12))
    gaps = data.draw(st.lists(st.floats(0.05, 3.0), min_size=n - 1, max_size=n - 1))
    t_plan = np.concatenate([[0.0], np.cumsum(np.asarray(gaps) * tau)])
    xyz = np.asarray(data.draw(st.lists(st.tuples(*[st.floats(-50, 50)] * 3), min_size=n, max_size=n)))
    plan = np.column_stack([xyz, t_plan])
    offset = data.draw(st.floats(-tau, tau))
    now = data.draw(st.floats(-tau, float(t_plan[-1])))
    freeze = data.draw(st.floats(0.0, 3.0 * tau))
    est = estimate_trajectory(plan, now, horizon=8 * tau, tau=tau, schedule_offset=offset,
                              phase=float(plan[0, 3]) + offset)
    if est.shape[0] < 2:
        return
    traffic = Traffic.from_arrays(["a"], [0], [10.0], [est])
    frozen = frozen_samples(traffic, now, freeze, np.array([True]))
    free = np.flatnonzero(~frozen)
    if free.size == 0:
        return
    chosen = data.draw(st.lists(st.sampled_from(free.tolist()), min_size=1, unique=True))
    moved = np.zeros(est.shape[0], bool)
    moved[chosen] = True
    disp = np.zeros((est.shape[0], 3))
    disp[moved] = np.asarray(data.draw(st.lists(st.tuples(*[st.floats(-20, 20)] * 3),
                                                min_size=len(chosen), max_size=len(chosen))))[np.argsort(chosen)]
    times = est[:, 3] - offset
    out = splice_revision(plan, times, disp, moved, rejoin=tau)
    assert (np.diff(out[:, 3]) > 0).all()
    # the freeze window (plan time), and everything up to the last frozen sample before the first move
    first = int(np.flatnonzero(moved)[0])
    untouched = times[first - 1]
    assert untouched >= now - offset + freeze - 1e-9
    t = np.linspace(now - offset, untouched, 200)
    np.testing.assert_allclose(position_at(out, t), position_at(plan, t), rtol=0, atol=1e-9)  # rounding only
    # unmoved corners: every plan waypoint outside the moved span is in the revision, unchanged
    last = int(np.flatnonzero(moved)[-1])
    span_end = times[last + 1] if last + 1 < times.size else times[last] + tau
    for w in plan:
        if w[3] <= untouched or w[3] >= span_end:
            k = np.flatnonzero(np.abs(out[:, 3] - w[3]) <= 1e-9)
            assert k.size == 1 and np.array_equal(out[k[0]], w)
    # the moved samples are where the resolution put them
    np.testing.assert_allclose(position_at(out, times[moved]), position_at(plan, times[moved]) + disp[moved],
                               atol=1e-9)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1))
def test_the_fleet_estimate_is_each_drones_estimate(seed):
    """cycle.estimate_all (vectorised over the fleet, what the cycle uses) gives every drone the
    samples and positions of estimate_trajectory: random plans, phases, offsets, anchors, horizons
    and freeze boundaries."""
    from utm4d.hub import DroneSnapshot
    from utm4d.hub.cycle import estimate_all

    rng = np.random.default_rng(seed)
    tau = float(rng.choice([0.5, 1.0, 5.0]))
    drones = []
    for k in range(int(rng.integers(1, 8))):
        n = int(rng.integers(2, 10))
        t = np.cumsum(np.r_[rng.uniform(-40, 40), rng.uniform(0.05, 3.0, n - 1) * tau])
        wp = np.column_stack([rng.uniform(-50, 50, (n, 3)), t])
        anchor = rng.uniform(-50, 50, 3) if rng.random() < 0.5 else None
        drones.append(DroneSnapshot(f"d{k}", 0, 5.0, wp, float(rng.uniform(-tau, tau)), anchor, True))
    now, horizon = float(rng.uniform(-20, 20)), float(rng.uniform(tau, 10 * tau))
    boundary = now + float(rng.uniform(0, 3 * tau)) if rng.random() < 0.8 else None
    for d, got in zip(drones, estimate_all(drones, now, horizon, tau, boundary)):
        want = estimate_trajectory(d.waypoints, now, horizon, tau, d.schedule_offset, d.anchor,
                                   phase=float(d.waypoints[0, 3]) + d.schedule_offset, boundary=boundary)
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def test_estimate_applies_the_minimum_last_step():
    """A plan ending 1 ms after a grid sample: the final waypoint replaces that sample (as in
    plans.resample), so the last step is >= MIN_LAST_STEP tau, never a sliver."""
    from utm4d.plans import MIN_LAST_STEP

    wp = np.array([[0, 0, 0, 0.0], [30.001, 0, 0, 30.001]])
    est = estimate_trajectory(wp, now=0.0, horizon=60.0, tau=5.0)
    np.testing.assert_allclose(est[:, 3], [0, 5, 10, 15, 20, 25, 30.001])
    assert np.diff(est[:, 3]).min() >= MIN_LAST_STEP * 5.0
    wp[-1, 3] = wp[-1, 0] = 31.5  # 1.5 s = 0.3 tau after the grid: kept as its own step
    est = estimate_trajectory(wp, now=0.0, horizon=60.0, tau=5.0)
    np.testing.assert_allclose(est[:, 3], [0, 5, 10, 15, 20, 25, 30, 31.5])


def test_cycle_moves_only_connected_lower_priority_drones():
    from utm4d.hub import DroneSnapshot, monitoring_cycle

    cfg = HubConfig(safety_distance=DELTA, tau=TAU, horizon=10.0, margin=MARGIN)
    hi, lo = straight("hi", 1, (-12, 0, 10), (12, 0, 10)), dipping("lo", 0)
    snaps = [DroneSnapshot("hi", 1, 6.0, hi.waypoints, 0.0, None, True),
             DroneSnapshot("lo", 0, 6.0, lo.waypoints, 0.0, None, True)]
    res = monitoring_cycle(snaps, -0.5, cfg)
    assert [(e.a, e.b) for e in res.events] == [(0, 1)] and res.events[0].distance == pytest.approx(1.0, abs=0.3)
    assert list(res.revised) == [1] and res.unresolved == []
    new = res.revised[1]
    assert (np.diff(new[:, 3]) > 0).all()
    t = np.linspace(0, 8, 801)
    d = np.linalg.norm(position_at(hi.waypoints, t) - position_at(new, t), axis=1)
    assert d.min() >= DELTA + MARGIN - 0.05  # separated to delta + margin
    # waypoints due within the freeze window never move
    due = new[:, 3] < -0.5 + cfg.freeze_s
    np.testing.assert_allclose(position_at(new, new[due, 3]), position_at(lo.waypoints, new[due, 3]))
    assert res.continuous == []  # nothing below delta between the waypoints either
    # a disconnected drone cannot hear a revision: it is never moved, so the connected one moves
    # even though its own priority is higher
    snaps[1].movable = False
    res = monitoring_cycle(snaps, -0.5, cfg)
    assert res.events and list(res.revised) == [0] and res.unresolved == []
    d = np.linalg.norm(position_at(res.revised[0], t) - position_at(lo.waypoints, t), axis=1)
    assert d.min() >= DELTA + MARGIN - 0.05
    # neither can hear a revision: reported, nothing sent
    snaps[0].movable = False
    res = monitoring_cycle(snaps, -0.5, cfg)
    assert res.events and res.revised == {} and res.unresolved == [(0, 1)]


@pytest.mark.parametrize("mode", ["continuous", "waypoint"])
def test_cycle_never_sends_a_drone_below_the_minimum_altitude(mode):
    """lo crosses 1 m under hi, 2 m above the origin: pushed vertically it would go underground
    (3 - 4.5 m); the hub's default floor (ENU z 0) sends it over hi instead."""
    from utm4d.hub import DroneSnapshot, monitoring_cycle

    hi, lo = straight("hi", 1, (0, -12, 3), (0, 12, 3)), straight("lo", 0, (-12, 0, 2), (12, 0, 2))
    snaps = [DroneSnapshot("hi", 1, 6.0, hi.waypoints, 0.0, None, True),
             DroneSnapshot("lo", 0, 6.0, lo.waypoints, 0.0, None, True)]
    t = np.linspace(0, 8, 801)
    for floor in (None, 0.0):
        cfg = HubConfig(safety_distance=DELTA, tau=TAU, horizon=10.0, margin=MARGIN, direction="vertical",
                        mode=mode, min_altitude=floor)
        res = monitoring_cycle(snaps, -0.5, cfg)
        assert list(res.revised) == [1] and res.unresolved == []
        new = res.revised[1]
        if mode == "continuous":  # (the waypoint rule may leave the flown distance closer)
            d = np.linalg.norm(position_at(hi.waypoints, t) - position_at(new, t), axis=1)
            assert d.min() >= DELTA + MARGIN - 0.05
        if floor is None:
            # the paper's rule alone dives toward the ground (under 0 m before the revisions were
            # made dynamically feasible; the resolver's vertical limits now round the dive off)
            assert new[:, 2].min() < 2.0 - 0.25
        else:
            assert new[:, 2].min() >= 0.0  # kept above the floor (and apart: checked above)
    assert HubConfig().min_altitude == 0.0


@pytest.mark.parametrize("mode", ["continuous", "waypoint"])
def test_cycle_reports_losses_between_waypoints(mode):
    """The paper's crossing (flightplans/uav0, uav1; delta 10 m, tau 5 s), seen 21 s ahead. The
    default continuous mode keeps the flown (interpolated) distance >= delta + margin and reports no
    loss; the paper's waypoint rule leaves samples 12 m apart whose segments come within 5.8 m,
    and the cycle reports exactly that loss (pair, time, distance)."""
    from utm4d.hub import DroneSnapshot, monitoring_cycle
    from utm4d.plans import load_plans

    root = Path(__file__).resolve().parents[1]
    plans = load_plans([root / "flightplans" / f"uav{i}.yaml" for i in range(2)]).plans
    cfg = HubConfig(safety_distance=10.0, tau=5.0, horizon=60.0, margin=2.0, mode=mode)
    snaps = [DroneSnapshot(p.id, p.priority, p.max_speed, p.waypoints, 0.0, None, True) for p in plans]
    res = monitoring_cycle(snaps, -6.0, cfg)
    assert list(res.revised) == [0] and res.unresolved == []  # uav0 has the lower priority
    t = np.arange(0.0, 37.5, 0.01)
    dense = np.linalg.norm(position_at(res.revised[0], t) - position_at(plans[1].waypoints, t), axis=1)
    if mode == "continuous":
        assert dense.min() >= cfg.safety_distance + cfg.margin - 0.01 and res.continuous == []
    else:
        assert dense.min() < 6.0  # the waypoint rule alone leaves a real loss between samples ...
        assert len(res.continuous) == 1  # ... and the cycle says so
        a, b, tm, dist = res.continuous[0]
        assert (a, b) == (0, 1) and dist == pytest.approx(dense.min(), abs=0.02)
        assert tm == pytest.approx(t[dense.argmin()], abs=0.05)


def _fly_cycles(plans: dict[str, Plan], cfg: HubConfig, cycles) -> tuple[dict[str, np.ndarray], list[str]]:
    """The hub's cycle at each of ``cycles`` (hub s) over perfectly flown plans, adopting a revision
    only as the hub does: when it passes max_speed with the hub's slack. The plans flown and the
    revisions the hub would not have sent."""
    from utm4d.hub import DroneSnapshot, monitoring_cycle
    from utm4d.hub.config import SPEED_SLACK
    from utm4d.plans import PlanError, validate_waypoints

    wps = {k: p.waypoints.copy() for k, p in plans.items()}
    refused = []
    for now in cycles:
        snaps = [DroneSnapshot(k, plans[k].priority, plans[k].max_speed, wps[k], 0.0, None, True) for k in wps]
        for i, w in monitoring_cycle(snaps, float(now), cfg).revised.items():
            k = snaps[i].id
            try:
                validate_waypoints(w, plans[k].max_speed * SPEED_SLACK, "<revision>", k)
                wps[k] = w
            except PlanError as e:
                refused.append(f"t {now}: {e}")
    return wps, refused


def _flown_min(wps: dict[str, np.ndarray]) -> dict[tuple[str, str], float]:
    t = np.arange(0.0, max(float(w[-1, 3]) for w in wps.values()), 0.01)
    ids = sorted(wps)
    return {(a, b): float(np.linalg.norm(position_at(wps[a], t) - position_at(wps[b], t), axis=1).min())
            for i, a in enumerate(ids) for b in ids[i + 1:]}


def _three_at_one_point() -> dict[str, Plan]:
    """test_cluster_faults' crossing: three drones at 5 m/s (max_speed 12) meet at one point at
    t = 22 s from the west (top), north-east (mid) and south-east (low); delta 10 m, horizon 12 s."""
    from hubsim import converging

    point = (0.0, 100.0)
    return {"top": converging("top", 2, point, 180.0, 22.0), "mid": converging("mid", 1, point, 60.0, 22.0),
            "low": converging("low", 0, point, -60.0, 22.0)}


@pytest.mark.parametrize("start", [9.0, 9.5, 10.0])
def test_a_revision_at_the_horizons_edge_returns_to_its_plan_within_max_speed(start):
    """The crossing comes into the 12 s horizon at its edge, so the resolver moves the estimate's
    last samples by metres. The revision returns to the plan after the horizon as slowly as
    max_speed needs: it used to return within tau, and the hub refused it as too fast (16 m/s >
    12.6) two cycles in a row while the drones came closer (found in test_cluster_faults)."""
    cfg = HubConfig(safety_distance=10.0, tau=1.0, horizon=12.0)
    wps, refused = _fly_cycles(_three_at_one_point(), cfg, np.arange(start, 22.0, 1.0))
    assert refused == []
    assert min(_flown_min(wps).values()) >= cfg.safety_distance + cfg.margin - cfg.clearance_m - 0.05


@pytest.mark.parametrize("delay", [0.0, 2.0])
def test_the_return_to_the_plan_is_stretched_only_for_its_own_segments(delay):
    """Found in review: with a delay the estimate's own last segments came after its end time and
    were taken for the return; one of them a little over max_speed (12.08 m/s, within the hub's
    slack) stretched the return over the whole 600 s plan. The return is the only part stretched:
    back on the (delayed) plan within a few seconds."""
    plan = np.array([[0, 0, 20, 0], [3000, 0, 20, 600.0]])  # 5 m/s for 600 s
    times = np.arange(0.0, 12.5, 1.0)
    moved = times >= 11.0
    disp = np.zeros((times.size, 3))
    disp[11:, 1] = [4.0, 15.0]  # 11 -> 12 s: 12.08 m/s; a return within 1 s would need 15.8
    out = splice_revision(plan, times, disp, moved, 1.0, delay=np.where(moved, delay, 0.0), max_speed=12.0)
    speed = np.linalg.norm(np.diff(out[:, :3], axis=0), axis=1) / np.diff(out[:, 3])
    after = out[1:, 3] > 12.0 + delay + 1e-9  # the return's segments
    assert speed[after].max() <= 12.0 * (1 + 1e-6)
    back = out[np.abs(out[:, 1]) < 1e-9]
    assert back[back[:, 3] > 12.0 + delay][0, 3] <= 12.0 + delay + 4.0  # back within 4 s, not at 600 s


@pytest.mark.parametrize("cycles", [[9, 10, 11, 15, 16, 17, 18, 19, 20, 21], list(range(12, 22)),
                                    list(range(16, 22)), [9.5, 13.5, 17.5, 21]])
def test_the_three_drone_crossing_stays_apart_when_cycles_are_missed(cycles):
    """The same crossing with cycles missed, as when a monitor dies and another takes its tiles over
    (the first list: 3 s without a cycle 11 s before the crossing), or when the conflict is first
    seen late. With the old splice the hub refused revisions as too fast here (all but the third
    list fail on it), and the first list left top and low 6.8 m apart, flown (delta 10). The time
    stage's earlier slow-downs are checked on their own in test_resolution."""
    cfg = HubConfig(safety_distance=10.0, tau=1.0, horizon=12.0)
    wps, refused = _fly_cycles(_three_at_one_point(), cfg, cycles)
    assert refused == []
    flown = _flown_min(wps)
    assert min(flown.values()) >= cfg.safety_distance, flown
    assert wps["top"].tolist() == _three_at_one_point()["top"].waypoints.tolist()  # the top priority never moves


def test_plans_in_another_frame_are_converted_both_ways():
    from utm4d.hub import enu_to_frame
    from utm4d.plans import Origin

    a, b = Origin(lat=37.41, lon=-6.0, alt=0.0), Origin(lat=37.4109, lon=-5.9989, alt=5.0)
    p = np.array([[0.0, 0.0, 10.0], [120.0, -40.0, 30.0]])
    q = enu_to_frame(p, b, a)
    assert q[0] == pytest.approx([97.3, 99.9, 15.0], abs=0.5)  # b is ~97 m east, ~100 m north, 5 m up
    np.testing.assert_allclose(enu_to_frame(q, a, b), p, atol=1e-6)
    assert enu_to_frame(p, None, a) is p and enu_to_frame(p, a, a) is p


async def test_silent_connection_is_closed(tmp_path):
    cfg = HubConfig(safety_distance=DELTA, tau=TAU, register_timeout=0.3)
    async with HubServer(Hub(cfg, authority())) as srv:
        ws = await connect(drone_link_url(srv.url))
        t0 = time.monotonic()
        assert await closed(ws)
        assert 0.2 < time.monotonic() - t0 < 3.0


async def test_second_registration_replaces_the_first_link(hub):
    h, srv = hub
    first, _ = await raw_register(srv.url, "hi", TOKENS["hi"])
    second, reply = await raw_register(srv.url, "hi", TOKENS["hi"], revision=2)
    assert isinstance(reply, m.Accepted)
    assert await closed(first)
    assert h.drones["hi"].revision == 2
    await second.send(m.dump(m.Telemetry(time=time.time(), position=[0, 0, 0], velocity=[0, 0, 0], revision=2)))
    await until(lambda: h.drones["hi"].sample is not None and h.drones["hi"].conn is not None)
    await second.close()


# ---------------------------------------------------------------------------------------------
# two drones on a conflicting course


@pytest.mark.cpu(1)  # mostly waiting on real time: 0.01-0.2 core measured (tests/heavy.py)
async def test_conflict_revises_only_the_lower_priority_drone(hub, tmp_path):
    h, srv = hub
    epoch = time.time() + 1.0
    hi = HubClient(srv.url, straight("hi", 1, (-12, 0, 10), (12, 0, 10)), TOKENS["hi"], epoch=epoch)
    lo_updates: asyncio.Queue[np.ndarray] = asyncio.Queue()
    lo = HubClient(srv.url, dipping("lo", 0), TOKENS["lo"], epoch=epoch, plan_updates=lo_updates)
    original_lo = lo.plan.waypoints.copy()
    async with hi, lo:
        await hi.wait_accepted(5)
        await lo.wait_accepted(5)
        a, b = SimDrone(hi), SimDrone(lo)
        async with asyncio.TaskGroup() as tg:
            tg.create_task(a.fly(8.3))
            tg.create_task(b.fly(8.3))
        async with httpx.AsyncClient(base_url=srv.url) as http:
            traffic = (await http.get("/traffic")).json()
            conflicts = (await http.get("/conflicts")).json()
            plan_lo = (await http.get("/plans/lo")).json()
            plan_hi = (await http.get("/plans/hi")).json()
            assert (await http.get("/plans/nobody")).status_code == 404
            assert (await http.get("/openapi.json")).status_code == 200
    # only the lower-priority drone was revised, with the reason
    assert hi.revision == 0 and hi.revisions.empty()
    assert lo.revision >= 1
    updates = []
    while not lo.revisions.empty():
        updates.append(lo.revisions.get_nowait())
    assert [u.revision for u in updates] == list(range(1, lo.revision + 1))  # monotonic, none skipped
    first = updates[0].reason
    assert first.conflicts and first.conflicts[0].other == "hi" and first.conflicts[0].other_priority == 1
    assert first.conflicts[0].distance < DELTA
    assert 0.0 < first.conflicts[0].t < 8.0
    assert lo_updates.qsize() == len(updates)  # each one handed to the flight loop
    assert not np.array_equal(lo.plan.waypoints, original_lo)
    # flown separation (perfect tracking): never below delta, although the plans came within 1 m
    flown = flown_min_distance(a, b)
    assert flown >= DELTA, flown
    la = np.array(a.log)
    planned = np.linalg.norm(position_at(original_lo, la[:, 0] - epoch) - la[:, 1:], axis=1)
    assert planned.min() < 1.5
    # read API
    by_id = {d["id"]: d for d in traffic["drones"]}
    assert by_id["lo"]["revision"] == lo.revision and by_id["hi"]["revision"] == 0
    assert by_id["lo"]["acked_revision"] == lo.revision and by_id["lo"]["revision_in_use"] == lo.revision
    assert plan_lo["revision"] == lo.revision
    np.testing.assert_allclose(plan_lo["waypoints"], lo.plan.waypoints)
    assert plan_lo["reason"]["conflicts"][0]["other"] == "hi"
    assert plan_hi["revision"] == 0 and plan_hi["history"] == []
    every = conflicts["current"] + conflicts["past"]
    assert every and all(c["drones"] == ["hi", "lo"] for c in every)
    revs = [r for c in every for r in c["resolution"]["revisions"]]
    assert {r["drone"] for r in revs} == {"lo"} and len(revs) == lo.revision
    # journal: both registrations, every revision with its ack, the conflicts, downsampled telemetry
    await h.journal.flush()
    j = h.journal
    rows = await asyncio.to_thread(j.plans)
    assert {(r["drone_id"], r["source"]) for r in rows} >= {("hi", "register"), ("lo", "register"), ("lo", "revision")}
    lo_revs = [r for r in rows if r["source"] == "revision"]
    assert [r["revision"] for r in lo_revs] == list(range(1, lo.revision + 1))
    assert all(r["drone_id"] == "lo" and r["acked"] is not None for r in lo_revs)
    np.testing.assert_allclose(lo_revs[-1]["waypoints"], lo.plan.waypoints)
    jc = await asyncio.to_thread(j.conflicts)
    assert {c["id"] for c in jc} == {c["id"] for c in every}
    tel = await asyncio.to_thread(j.telemetry, "lo")
    assert 5 <= len(tel) <= 12  # ~9 s of 2 Hz telemetry kept at 1 Hz
    assert j.errors == 0


@pytest.mark.parametrize("gap, level", [(4.25, "INFO"), (3.0, "WARNING")])
async def test_unresolvable_conflict_warns_only_below_delta(hub, caplog, gap, level):
    """Parallel plans ``gap`` m apart from now on: the part due within the freeze window cannot be
    moved, so the conflict stays unresolved. Predicted at or beyond delta (4 m) it only eats into
    the margin (delta + 0.5 m) and is logged at INFO; below delta it is a WARNING."""
    import logging

    h, srv = hub
    caplog.set_level(logging.INFO, logger="utm4d.hub")
    hi = straight("hi", 1, (0, 0, 10), (24, 0, 10))
    lo = straight("lo", 0, (0, gap, 10), (24, gap, 10))
    ws_hi, r1 = await raw_register(srv.url, "hi", TOKENS["hi"], hi)
    ws_lo, r2 = await raw_register(srv.url, "lo", TOKENS["lo"], lo)
    try:
        assert isinstance(r1, m.Accepted) and isinstance(r2, m.Accepted)
        await until(lambda: any("not fully resolved" in r.getMessage() for r in caplog.records), 5.0)
    finally:
        await ws_hi.close()
        await ws_lo.close()
    rec = next(r for r in caplog.records if "not fully resolved" in r.getMessage())
    assert rec.levelname == level, rec.getMessage()
    assert ("within the margin only" in rec.getMessage()) == (level == "INFO")


# ---------------------------------------------------------------------------------------------
# the client on its own: stale revisions, reconnection with back-off


async def test_client_never_applies_a_stale_revision():
    """A scripted peer (real WebSocket server) sends revisions 2, 1, 2, 3: 2 and 3 are applied."""
    acks: list[m.Ack] = []
    plan = straight("lo", 0, (0, 0, 10), (10, 0, 10))
    wp = plan.waypoints.copy()
    reason = m.RevisionReason(conflicts=[], safety_distance=4.0, margin=0.5, detected_at=time.time())

    def revision(n: int, dy: float, drone_id: str = "lo") -> str:
        w = wp.copy()
        w[:, 1] += dy
        return m.dump(m.PlanRevision(id=drone_id, revision=n, waypoints=w.tolist(), reason=reason, issued_at=0))

    async def handler(ws):
        reg = m.parse_drone_message(await ws.recv())
        assert isinstance(reg, m.Register) and reg.revision == 0
        await ws.send(m.dump(m.Accepted(id=reg.id, revision=0, safety_distance=4, tau=0.5, telemetry_period=0.5,
                                        hub_time=time.time())))
        for text in (revision(2, 1.0), revision(1, 2.0), revision(2, 3.0), revision(4, 4.0, "hi"), revision(3, 5.0)):
            await ws.send(text)
        async for text in ws:
            msg = m.parse_drone_message(text)
            if isinstance(msg, m.Ack):
                acks.append(msg)

    async with ws_serve(handler, "127.0.0.1", 0) as server:
        port = server.sockets[0].getsockname()[1]
        updates: asyncio.Queue[np.ndarray] = asyncio.Queue()
        async with HubClient(f"http://127.0.0.1:{port}", plan, "tok", epoch=time.time(), plan_updates=updates) as c:
            await until(lambda: len(acks) == 5)
    assert [(a.revision, a.accepted) for a in acks] == [(2, True), (1, False), (2, False), (4, False), (3, True)]
    assert "stale" in acks[1].detail and c.stale_revisions == 2
    assert c.revision == 3
    np.testing.assert_allclose(c.plan.waypoints[:, 1], wp[:, 1] + 5.0)
    got = [updates.get_nowait()[0, 1] for _ in range(updates.qsize())]
    assert got == [1.0, 5.0]


async def test_client_reconnects_and_keeps_its_revision(tmp_path):
    cfg = HubConfig(safety_distance=DELTA, tau=TAU, horizon=10.0, margin=MARGIN)
    h1 = Hub(cfg, authority(), Journal(tmp_path / "j.sqlite"))
    srv1 = HubServer(h1).bind()  # bound, not listening yet: connections are refused
    port = srv1.port
    client = HubClient(srv1.url, straight("lo", 0, (0, 0, 10), (10, 0, 10)), TOKENS["lo"], epoch=time.time(),
                       revision=4, backoff=(0.1, 0.4))
    async with client:
        await asyncio.sleep(0.3)  # nothing listening yet: the client backs off and retries
        assert not client.accepted.is_set()
        await srv1.start()
        await client.wait_accepted(5)
        assert h1.drones["lo"].revision == 4  # monotonic from what the drone flies
        connects = client.connects
        await srv1.stop()
        h2 = Hub(cfg, authority(), Journal(tmp_path / "j.sqlite"))
        async with HubServer(h2, port=port):
            await until(lambda: "lo" in h2.drones and h2.drones["lo"].conn is not None, timeout=5)
            assert client.connects > connects and h2.drones["lo"].revision == 4
            client.update(1.0, [1, 0, 10], [1, 0, 0])
            await until(lambda: h2.drones["lo"].sample is not None)


async def test_client_rejected_is_final(hub):
    h, srv = hub
    c = HubClient(srv.url, straight("lo", 0, (0, 0, 10), (10, 0, 10)), "not-the-token", epoch=time.time())
    async with c:
        from utm4d.hub_client import HubRejected

        with pytest.raises(HubRejected, match="bad token"):
            await c.wait_accepted(5)
    assert c.connects == 1 and "lo" not in h.drones


# ---------------------------------------------------------------------------------------------
# the real command line


def test_serve_cli(tmp_path):
    tokens, db = tmp_path / "tokens.yaml", tmp_path / "hub.sqlite"
    exe = [sys.executable, "-m", "utm4d.cli"]
    bad = subprocess.run([*exe, "serve", "--tau", "-1"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--tau" in bad.stderr
    proc = subprocess.Popen([*exe, "serve", "--port", "0", "--tokens", str(tokens), "--db", str(db), "--tau", "1",
                             "--log-level", "warning"], stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        url = None
        lines = []
        t0 = time.monotonic()
        while url is None and time.monotonic() - t0 < 30:
            line = proc.stderr.readline()
            lines.append(line)
            if line.startswith("utm4d hub on "):
                url = line.split()[3]
        assert url, lines
        assert any("created tokens file" in ln for ln in lines)
        # the next line says what the margin covers (issue 25): the default 2 m, the measured errors
        said = proc.stderr.readline()
        assert said.startswith("utm4d hub: tracking margin 2 m covers twice the worst tracking error measured on "
                               "real PX4 SITL"), said
        assert stat.S_IMODE(tokens.stat().st_mode) == 0o600
        r = httpx.get(f"{url}/traffic", timeout=5)
        assert r.status_code == 200 and r.json()["tau"] == 1.0 and r.json()["drones"] == []
        assert httpx.get(f"{url}/docs", timeout=5).status_code == 200
    finally:
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=20)
    assert rc == 0
    assert db.exists()
    add = subprocess.run([*exe, "serve", "--tokens", str(tokens), "--add-drone", "uav7"], capture_output=True,
                         text=True, timeout=60)
    assert add.returncode == 0 and add.stdout.startswith("uav7: ")
    assert {k: a.token for k, a in read_tokens(Path(tokens)).items()} == {"uav7": add.stdout.split()[1]}


# ---------------------------------------------------------------------------------------------
# end to end: hub + two mocked PX4 vehicles + two `fly` flights with the hub link (real time)


@pytest.mark.cpu(1)  # 0.15 core measured (tests/heavy.py)
@pytest.mark.slow
async def test_fly_with_hub_swaps_the_plan_mid_flight(tmp_path):
    from datetime import datetime, timedelta, timezone

    from utm4d.flight import fly
    from utm4d.hub_client import flight_link
    from utm4d.mock_vehicle import MockVehicle

    from quickmock import quick_fleet  # quick take-off and landing: the hub link is tested here

    hi, lo = crossing_pair()
    delta, t_end = 5.0, 24.0
    # horizon 8 s: the conflict (within delta + margin from t = 13.2 s) is first seen in flight
    cfg = HubConfig(safety_distance=delta, tau=1.0, horizon=8.0, margin=2.0)
    hub = Hub(cfg, authority(), Journal(tmp_path / "j.sqlite"))
    configs = quick_fleet([hi, lo], base_port=free_udp_port(), armable_after_s=0.0, seed=3)
    configs[1].target_port = free_udp_port()
    vehicles = [MockVehicle(c) for c in configs]
    # clearance, then take-off: room on a loaded machine (the default take-off's 30 s less the ~4 s the
    # quick one saves)
    start = datetime.now(timezone.utc) + timedelta(seconds=26)
    async with HubServer(hub) as srv:
        try:
            for v in vehicles:
                await v.start()

            async def one(plan, config):
                async with flight_link(srv.url, plan, TOKENS[plan.id], start) as hooks:
                    r = await fly(plan, f"udpin://127.0.0.1:{config.port}", start_at=start, drones_in_process=2,
                                  connect_timeout_s=10.0, plan_updates=hooks["plan_updates"],
                                  on_sample=hooks["on_sample"])
                    return r, hooks["client"]

            (r_hi, c_hi), (r_lo, c_lo) = await asyncio.gather(one(hi, configs[0]), one(lo, configs[1]))
        finally:
            for v in vehicles:
                await v.stop()
        plan_lo = hub.plan_view("lo")
    assert r_hi.status == "completed" and r_lo.status == "completed", (r_hi.events, r_lo.events)
    assert c_hi.revision == 0 and c_lo.revision >= 1
    revised = [e for e in r_lo.events if e.startswith("plan revised")]
    assert revised and not any(e.startswith("plan revised") for e in r_hi.events)
    first_swap = c_lo.revisions.get_nowait().received_at - start.timestamp()
    assert 3.0 < first_swap < 13.0 - cfg.freeze_s  # mid-flight, before the conflict
    np.testing.assert_allclose(r_lo.waypoints, c_lo.plan.waypoints)
    assert plan_lo["revision"] == c_lo.revision
    # flown distance from the logs (plan clock = one shared start): never below delta
    t = np.arange(0.0, t_end, 0.05)
    p_hi = np.stack([np.interp(t, r_hi.log.t, r_hi.log.pos[:, k]) for k in range(3)], axis=1)
    p_lo = np.stack([np.interp(t, r_lo.log.t, r_lo.log.pos[:, k]) for k in range(3)], axis=1)
    flown = np.linalg.norm(p_hi - p_lo, axis=1)
    planned = np.linalg.norm(position_at(hi.waypoints, t) - position_at(lo.waypoints, t), axis=1)
    print(f"fly --hub: {c_lo.revision} revision(s) to lo, first at t = {first_swap:.2f} s; min distance planned "
          f"{planned.min():.2f} m, flown {flown.min():.2f} m (delta {delta:g} m); finish hi "
          f"{r_hi.metrics['finish_time']:.2f} s, lo {r_lo.metrics['finish_time']:.2f} s (schedule {t_end:g} s)")
    assert planned.min() < 2.5 and flown.min() >= delta, (planned.min(), flown.min())
    # on the schedule each flew: the plan as filed for hi, as revised for lo; the revision ends lo at
    # most 1 s later (what its splice adds keeps 10 % of max speed to catch up: 0.5 s here)
    for r in (r_hi, r_lo):
        assert r.metrics["finish_time"] == pytest.approx(r.waypoints[-1, 3], abs=0.5)
    assert hi.waypoints[-1, 3] == r_hi.waypoints[-1, 3] and r_lo.waypoints[-1, 3] <= lo.waypoints[-1, 3] + 1.0


def test_a_drone_reporting_before_its_plan_starts_is_predicted_on_its_way_to_its_start():
    """Issue 27 (found in fast time): a drone in the air before its plan starts (flying to its
    first waypoint, its follower's flying start) was invisible to the cycle until its plan began;
    it is airspace all the same: predicted from where it is now to its first waypoint at t0."""
    wp = np.array([[0, 0, 30, 10.0], [100, 0, 30, 20.0]])
    est = estimate_trajectory(wp, now=4.0, horizon=20.0, tau=1.0, anchor=np.array([-30.0, 0.0, 30.0]), phase=10.0)
    np.testing.assert_allclose(est[0], [-30.0, 0.0, 30.0, 4.0])  # where it is now
    np.testing.assert_allclose(est[:, 3], np.arange(4.0, 21.0))
    at_start = est[est[:, 3] == 10.0][0]
    np.testing.assert_allclose(at_start[:3], [0.0, 0.0, 30.0])  # at its first waypoint at t0
    np.testing.assert_allclose(est[est[:, 3] == 7.0][0, 0], -15.0)  # on its way there
    # without a report it is not in the air as far as the hub knows: the plan from t0 on
    np.testing.assert_allclose(estimate_trajectory(wp, now=4.0, horizon=20.0, tau=1.0, phase=10.0)[0, 3], 10.0)


def test_within_speed_slows_only_the_segments_over_max_speed_after_the_splice():
    from utm4d.hub.cycle import within_speed

    wp = np.array([[0, 0, 0, 0.0], [30, 0, 0, 1.0], [60, 0, 0, 2.0], [80.2, 0, 0, 3.0], [100, 0, 0, 4.0]])
    out = within_speed(wp, max_speed=20.0, t_from=1.5)  # 30 m/s before t_from stays (not the splice's)
    np.testing.assert_allclose(out[:3], wp[:3])
    assert out[3, 3] == pytest.approx(2.0 + 20.2 / 20.0)  # 20.2 m/s slowed to 20 m/s ...
    assert out[4, 3] == pytest.approx(out[3, 3] + 1.0)  # ... the rest of the plan later by what that adds
    np.testing.assert_allclose(out[:, :3], wp[:, :3])
    seg = np.diff(out, axis=0)
    assert (np.linalg.norm(seg[2:, :3], axis=1) / seg[2:, 3] <= 20.0 * (1 + 1e-6)).all()
    assert within_speed(wp, 40.0, 0.0) is wp  # nothing over: unchanged


def test_a_new_take_off_slot_left_in_conflict_is_sent_and_reported_not_a_crash():
    """A drone late on the ground gets a new take-off slot; here another (unheard, so above every
    rank) hovers over its take-off point for the whole horizon, so no hold the hub may give it
    clears it. The cycle used to raise KeyError there (the slot has no splice to fall back on);
    now the slot is sent and the pair reported unresolved."""
    from utm4d.hub import DroneSnapshot, monitoring_cycle

    cfg = HubConfig(safety_distance=DELTA, tau=TAU, horizon=20.0, margin=MARGIN)
    hover = np.array([[0.0, 0.0, 10.0, -5.0], [0.0, 0.0, 10.0, 60.0]])
    late = np.array([[0.0, 0.0, 10.0, 2.0], [60.0, 0.0, 10.0, 14.0]])  # its slot: from now + 2 s
    snaps = [DroneSnapshot("h", 1, 6.0, hover, 0.0, np.array([0.0, 0.0, 10.0]), False),
             DroneSnapshot("g", 0, 6.0, late, 0.0, None, True, grounded=True, reslot=True)]
    res = monitoring_cycle(snaps, 0.0, cfg)
    assert 1 in res.revised and (0, 1) in res.unresolved
