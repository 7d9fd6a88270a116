"""The hub in the loop, in fast time (issue 27, items 1 and 3): the hub's own service on a virtual
clock, drones linked by the protocol's messages over an in-memory link (utm4d.simulation.hub_loop)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from utm4d.clock import VirtualClock
from utm4d.hub.config import HubConfig
from utm4d.simulation.hub_loop import EPOCH, HubInTheLoop, LinkFaults
from utm4d.simulation.run import Perturbations, fly

DELTA, TAU = 10.0, 2.0


def crossing(n_pairs: int = 1, half: float = 250.0) -> tuple[list[np.ndarray], list[str], list[int], np.ndarray]:
    """Pairs of drones crossing at right angles at the same point and instant (10 m/s, 30 m up,
    legs of 2 ``half`` m), each pair 400 m from the next: a loss of separation for every pair if
    flown as filed."""
    plans, ids, prio = [], [], []
    for k in range(n_pairs):
        x0 = 400.0 * k
        plans.append(np.array([[x0 - half, 0, 30, 0], [x0 + half, 0, 30, half / 5]], dtype=float))
        plans.append(np.array([[x0, -half, 30, 0], [x0, half, 30, half / 5]], dtype=float))
        ids += [f"a{k}", f"b{k}"]
        prio += [1, 0]  # b gives way
    return plans, ids, prio, np.full(len(plans), 15.0)


def fly_hub(plans, ids, prio, vmax, faults=LinkFaults(), pert=Perturbations(), entry="hover", **cfg):
    holder: list[HubInTheLoop] = []

    def make(fb) -> HubInTheLoop:
        holder.append(HubInTheLoop(plans, ids, prio, vmax, HubConfig(safety_distance=DELTA, tau=TAU, **cfg), faults,
                                   start=fb.t))
        return holder[0]

    f = fly(plans, vmax, ids, DELTA, policy="hub", perturbations=pert, hub=make, entry=entry)
    return f, holder[0]


def test_virtual_clock_moves_only_when_told_and_wakes_sleepers_in_order():
    clock = VirtualClock(100.0)
    woke: list[tuple[str, float]] = []

    async def sleeper(name: str, s: float) -> None:
        await clock.sleep(s)
        woke.append((name, clock.time()))

    async def main() -> None:
        tasks = [asyncio.create_task(sleeper("late", 5.0)), asyncio.create_task(sleeper("early", 2.0))]
        await asyncio.sleep(0)
        assert clock.next_wakeup() == 102.0
        clock.advance(1.0)
        await asyncio.sleep(0)
        assert woke == []  # 1 s of virtual time wakes nobody, however long the machine takes
        clock.set(110.0)
        await asyncio.gather(*tasks)

    asyncio.run(main())
    assert woke == [("early", 110.0), ("late", 110.0)]
    with pytest.raises(ValueError):
        clock.set(50.0)


def test_hub_in_the_loop_revises_the_lower_priority_drone_and_keeps_the_flown_distance():
    plans, ids, prio, vmax = crossing()
    filed = fly(plans, vmax, ids, DELTA, policy="filed")
    assert filed.losses.pairs == 1 and float(filed.losses.distance.min()) < 2.0  # they collide as filed
    f, loop = fly_hub(plans, ids, prio, vmax)
    rep = f.report()
    hub = loop.hub
    assert f.losses.pairs == 0, rep["losses"]
    assert hub.drones["b0"].revision >= 1 and hub.drones["a0"].revision == 0  # priority from the authority
    assert all(r.acked_at is not None and r.accepted for r in hub.drones["b0"].history)  # applied, then acked
    assert loop.revision[1] == hub.drones["b0"].revision  # the drone flies the hub's latest revision
    assert rep["hub"]["revisions_issued"] == hub.drones["b0"].revision
    assert rep["hub"]["cycles"] >= 25 and rep["link"]["telemetry_lost"] == 0
    # the hub's times are the virtual clock's: its samples are stamped in simulated seconds
    assert hub.t_ref == pytest.approx(EPOCH + f.tracks.t[0])
    assert hub.drones["a0"].sample.time + hub.t_ref == pytest.approx(EPOCH + f.tracks.t[-1], abs=5.0)
    assert rep["drones_finished"] == 2 and rep["complete"]


def test_hub_in_the_loop_is_deterministic():
    plans, ids, prio, vmax = crossing(2)
    pert = Perturbations(takeoff_delay=5.0, wind_mps=3.0, spread=0.2, seed=4)
    runs = [fly_hub(plans, ids, prio, vmax, pert=pert, faults=LinkFaults(loss=0.2, latency=0.3, seed=1))[0]
            for _ in range(2)]
    np.testing.assert_array_equal(runs[0].tracks.pos, runs[1].tracks.pos)
    assert runs[0].report()["hub"]["revisions_issued"] == runs[1].report()["hub"]["revisions_issued"]


def test_a_drone_that_ignores_revisions_is_not_separated_and_is_counted():
    plans, ids, prio, vmax = crossing()
    f, loop = fly_hub(plans, ids, prio, vmax, faults=LinkFaults(ignore=1.0))
    rep = f.report()
    assert f.losses.pairs == 1  # both ignore: the hub's revisions change nothing
    assert rep["link"]["drones_ignoring_revisions"] == 2 and rep["link"]["revisions_ignored"] >= 1
    assert rep["link"]["acks_sent"] == 0
    assert all(r.acked_at is None for r in loop.hub.drones["b0"].history)


def test_without_telemetry_the_hub_does_not_revise_a_drone_it_cannot_see_move():
    """All telemetry lost: the drones are lost to the hub once their plans start (silent past
    lost_after), and a lost drone is never revised: a crossing 30 s into the plans (beyond the
    20 s horizon while the hub still trusts them) is flown. With telemetry the hub resolves it."""
    plans, ids, prio, vmax = crossing(half=300.0)
    f, loop = fly_hub(plans, ids, prio, vmax, faults=LinkFaults(loss=1.0), horizon=20.0)
    rep = f.report()
    assert rep["link"]["telemetry_received"] == 0 and rep["link"]["telemetry_lost"] == rep["link"]["telemetry_sent"] > 0
    assert {e["drone"] for e in loop.hub.events if e["kind"] == "lost"} == {"a0", "b0"}
    assert rep["hub"]["revisions_issued"] == 0 and f.losses.pairs == 1
    seen, _ = fly_hub(plans, ids, prio, vmax, horizon=20.0)
    assert seen.losses.pairs == 0 and seen.report()["hub"]["revisions_issued"] >= 1


def test_a_crossing_known_at_registration_is_resolved_before_take_off():
    """Registered 46 s before their plans start (hold and flying start), two drones whose crossing
    is 25 s in: the hub revises the lower-priority plan before it flies, telemetry or not."""
    plans, ids, prio, vmax = crossing()
    f, loop = fly_hub(plans, ids, prio, vmax, faults=LinkFaults(loss=1.0))
    first = loop.hub.drones["b0"].history[0]
    assert first.issued_at < EPOCH + plans[1][0, 3]  # before its plan started
    assert f.losses.pairs == 0


def test_latency_delays_the_acks_by_the_round_trip():
    plans, ids, prio, vmax = crossing()
    f, loop = fly_hub(plans, ids, prio, vmax, faults=LinkFaults(latency=0.5))
    rec = loop.hub.drones["b0"].history[0]
    assert rec.acked_at - rec.issued_at == pytest.approx(1.0, abs=0.06)  # 0.5 s out, 0.5 s back (one tick)
    assert f.losses.pairs == 0


def test_a_plan_the_authority_refuses_is_not_flown():
    plans, ids, prio, vmax = crossing()
    plans[1] = plans[1].copy()
    plans[1][1, 3] = 20.0  # 25 m/s: over its max_speed of 15 m/s
    f, loop = fly_hub(plans, ids, prio, vmax)
    rep = f.report()
    assert "b0" in rep["hub"]["refused"] and "max_speed" in rep["hub"]["refused"]["b0"]
    assert not f.tracks.air[:, 1].any() and rep["drones_finished"] == 1


def test_bad_link_faults_are_refused():
    for bad in (LinkFaults(loss=1.5), LinkFaults(latency=-1), LinkFaults(ignore=float("nan"))):
        with pytest.raises(ValueError):
            bad.check()


# ------------------------------------------------------------------ the paper's in-flight tests, fast time
def _paper(scenario: int):
    """The paper's scenario 1 (uav0, uav1) or 2 (uav0-2): the packaged plans, the demo's hub
    settings, flown in fast time against the hub's own service (what ``utm4d demo`` flies in
    real time over MAVLink and WebSockets, tests/test_inflight.py)."""
    from utm4d import demo

    plans = [p for p in demo.default_plans() if p.id in demo.SCENARIOS[scenario].drones]
    wps = [p.waypoints for p in plans]
    ids = [p.id for p in plans]
    holder: list[HubInTheLoop] = []
    cfg = HubConfig(safety_distance=demo.SAFETY_DISTANCE, tau=demo.TAU, horizon=demo.HORIZON)

    def make(fb) -> HubInTheLoop:
        holder.append(HubInTheLoop(wps, ids, [p.priority for p in plans], [p.max_speed for p in plans], cfg,
                                   start=fb.t))
        return holder[0]

    vmax = np.array([p.max_speed for p in plans])
    f = fly(wps, vmax, ids, demo.SAFETY_DISTANCE, policy="hub", perturbations=Perturbations(seed=0), hub=make)
    return f, holder[0], plans, demo


@pytest.mark.parametrize("scenario", [1, 2])
def test_paper_scenarios_in_fast_time_revise_only_uav0_and_fly_on_schedule_separated(scenario):
    f, loop, plans, demo = _paper(scenario)
    hub = loop.hub
    records = [hub.conflicts[c] for c in sorted(hub.conflicts)]
    first = records[0]
    assert {first.a, first.b} == {"uav0", "uav1"} and abs(first.time - EPOCH - 15.0) < 2.5 and first.distance < 10.0
    assert {r["drone"] for c in records for r in c.revisions} == {"uav0"}  # the lower priority one only
    assert not [c for c in records if "uav2" in (c.a, c.b)]  # scenario 2: no new conflict with uav2
    assert hub.drones["uav0"].revision >= 1 and all(hub.drones[p.id].revision == 0 for p in plans[1:])
    revised = hub.drones["uav0"].waypoints  # its revision is a detour: longer than its 100 m plan
    assert np.linalg.norm(np.diff(revised[:, :3], axis=0), axis=1).sum() > 100.5
    # flown: on schedule (the last waypoint reached within the demo's tolerance of its time) ...
    for k, p in enumerate(plans):
        i_end = np.flatnonzero(f.tracks.air[:, k])[-1]
        assert np.linalg.norm(f.tracks.pos[i_end, k] - p.waypoints[-1, :3]) < 1.0
    assert (f.delay <= demo.FINISH_TOLERANCE).all(), f.delay
    # ... and separated: no flown loss of separation, in plan or outside it
    assert f.losses.pairs == 0, f.report()["losses"]


def _space_error(track_t: np.ndarray, track_p: np.ndarray, air: np.ndarray, wp: np.ndarray) -> float:
    """m: the largest distance of a drone's airborne samples (inside its plan's span) from its
    plan's path, the closest point within 5 s of the sample's time (the follower's space error)."""
    from utm4d.plans import position_at

    on = air & (track_t >= wp[0, 3]) & (track_t <= wp[-1, 3])
    t, p = track_t[on], track_p[on].astype(float)
    dense_t = np.arange(wp[0, 3], wp[-1, 3] + 1e-9, 0.05)
    dense = position_at(wp, dense_t)
    worst = 0.0
    for ti, pi in zip(t, p):  # post-processing of a test: a few hundred samples
        near = np.abs(dense_t - ti) <= 5.0
        worst = max(worst, float(np.linalg.norm(dense[near] - pi, axis=1).min()))
    return worst


@pytest.fixture(scope="module")
def ring():
    """The ring (issue 25, item 4) flown once on the virtual clock through the hub's own service."""
    from utm4d import demo
    from utm4d.scenarios import ring_plans

    plans = ring_plans()
    wps = [p.waypoints for p in plans]
    ids = [p.id for p in plans]
    cfg = HubConfig(safety_distance=10.0, tau=5.0, horizon=demo.HORIZON)
    holder: list[HubInTheLoop] = []

    def make(fb) -> HubInTheLoop:
        holder.append(HubInTheLoop(wps, ids, [p.priority for p in plans], [p.max_speed for p in plans], cfg,
                                   start=fb.t))
        return holder[0]

    vmax = np.array([p.max_speed for p in plans])
    f = fly(wps, vmax, ids, 10.0, policy="hub", perturbations=Perturbations(seed=0), hub=make)
    return f, holder[0].hub, wps, ids, cfg


def test_the_ring_in_fast_time_through_the_hub(ring):
    """Eight drones through one point at one instant: the flown distance of every pair >= delta,
    every plan the hub sent within max speed and PX4's limits, no drone further from its plan's
    path than the margin."""
    from utm4d.kinematics import DynamicLimits, violations

    f, hub, wps, ids, cfg = ring
    assert f.losses.pairs == 0, f.report()["losses"]
    revisions = {i: hub.drones[i].revision for i in ids}
    assert sum(revisions.values()) >= 7 and revisions["ring7"] == 0, revisions  # all but the top priority give way
    for k, i in enumerate(ids):
        final = hub.drones[i].waypoints
        assert violations(final, DynamicLimits(5.0), reference=wps[k]) == [], i
        assert _space_error(f.tracks.t, f.tracks.pos[:, k], f.tracks.air[:, k], final) <= cfg.margin, i


@pytest.mark.xfail(strict=True, reason="issue 25: what the hub's splices add keeps REVISION_SPEED_HEADROOM under "
                   "max speed (7 of 8 drones now within 0.23 s of their revised time; ring0 was 2.5 s late at 99.6 %), "
                   "but ring1's last revision needs all of it to stay separated (slowed, it reopened a loss): 1.06 s")
def test_the_ring_in_fast_time_keeps_the_revised_schedule(ring):
    f, hub, wps, ids, _ = ring
    for k, i in enumerate(ids):
        final = hub.drones[i].waypoints
        arrived = f.delay[k] + wps[k][-1, 3]  # at its last waypoint (within 1 m), plan clock s
        assert abs(arrived - final[-1, 3]) <= 1.0, (i, arrived, final[-1, 3])  # the 1 s


def test_a_drone_whose_link_drops_is_never_revised_and_the_other_gives_way():
    """b0 (priority 0) would give way; its link goes down 5 s into the flight, before the crossing
    (30 s in) enters the hub's horizon (20 s here). A lost drone cannot hear a revision: it outranks every
    other, stays monitored on its plan, and a0 (priority 1) is revised around it instead; the
    flown distance stays >= delta. (In real time over WebSockets: tests/test_hub_faults.py.)"""
    plans, ids, prio, vmax = crossing(half=300.0)  # the crossing 30 s in, beyond a 20 s horizon at the drop
    f, loop = fly_hub(plans, ids, prio, vmax, faults=LinkFaults(drop_at=(("b0", 5.0),)), horizon=20.0)
    hub = loop.hub
    assert [e["kind"] for e in hub.events if e["drone"] == "b0"][:1] == ["lost"]
    lost_at = next(e["time"] for e in hub.events if e["drone"] == "b0" and e["kind"] == "lost")
    assert hub.drones["b0"].revision == 0 and hub.drones["b0"].history == []
    assert hub.drones["a0"].revision >= 1 and hub.drones["a0"].history[0].issued_at > lost_at
    assert f.losses.pairs == 0 and f.report()["link"]["links_dropped"] == 1
    with pytest.raises(ValueError, match="drop_at"):
        HubInTheLoop(plans, ids, prio, vmax, HubConfig(), LinkFaults(drop_at=(("zz", 1.0),)), start=0.0)


def _fly_away():
    """r was to turn north at the centre at t = 50 s; it leaves its plan there and flies straight
    on, east, head-on into v's path (v flies west along the same line, 1 km, to the centre at
    100 s). As planned they stay 350 m apart; as r flies they would meet at 75 s."""
    plans = [np.array([[-500, 0, 30, 0], [0, 0, 30, 50], [0, 500, 30, 100]], dtype=float),
             np.array([[1000, 0, 30, 0], [0, 0, 30, 100]], dtype=float)]
    return plans, ["r", "v"], [1, 0], np.full(2, 15.0)


def test_a_drone_that_leaves_its_plan_is_seen_off_it_and_counted():
    plans, ids, prio, vmax = _fly_away()
    calm, _ = fly_hub(plans, ids, prio, vmax)
    assert calm.losses.pairs == 0 and calm.report()["hub"]["revisions_issued"] == 0  # no conflict as planned
    f, loop = fly_hub(plans, ids, prio, vmax, faults=LinkFaults(leave_at=(("r", 50.0),)))
    hub, rep = loop.hub, f.report()
    seen = [e for e in hub.events if e["drone"] == "r" and e["kind"] == "non_conforming"]
    assert seen and seen[0]["time"] - EPOCH < 53.0  # off its plan by the conformance distance within 3 s
    assert hub.drones["r"].revision == 0  # a non-conforming drone is never revised
    assert rep["link"]["drones_off_plan"] == 1 and loop.left_plan_at[0] == pytest.approx(50.0, abs=0.05)
    assert rep["link"]["losses_with_off_plan_drones"]["events"] == f.losses.a.size  # every loss here is r's


@pytest.mark.xfail(strict=True, reason="the hub estimates a non-conforming drone on its plan carried along by "
                   "its deviation, so a fly-away heading away from its plan is predicted back on it: v is never "
                   "revised and they meet (a first try at dead reckoning moved v no sooner; issue 27 goes on)")
def test_the_hub_moves_the_neighbour_of_a_fly_away_in_time():
    plans, ids, prio, vmax = _fly_away()
    f, loop = fly_hub(plans, ids, prio, vmax, faults=LinkFaults(leave_at=(("r", 50.0),)))
    rt = f.report()["link"]["reaction_s"]
    assert loop.hub.drones["v"].revision >= 1 and rt["n"] == 1 and rt["p50"] < 10.0
    assert f.losses.pairs == 0


def _side_by_side() -> tuple[list[np.ndarray], list[str], list[int], np.ndarray]:
    """Two plans that start 3 m apart at the same instant and part at 2 m/s (traffic entering
    in the air already in loss: no push can separate where both begin)."""
    plans = [np.array([[0, 0, 30, 10], [0, 300, 30, 40]], dtype=float),
             np.array([[3, 0, 30, 10], [63, 300, 30, 40]], dtype=float)]
    return plans, ["a", "b"], [1, 0], np.full(2, 15.0)


def test_traffic_entering_in_flight_is_on_its_plan_from_the_first_tick():
    plans, ids, prio, vmax = crossing()
    f = fly(plans, vmax, ids, DELTA, policy="filed", entry="inflight", perturbations=Perturbations(seed=2))
    first = np.argmax(f.tracks.air[:, 0])
    assert f.tracks.t[first] == pytest.approx(plans[0][0, 3], abs=0.5)  # no hold, no flying start before it
    assert f.deviation.max() < 0.6  # cruising its first segment from the start (no run-up from rest)
    assert np.nanmax(np.abs(f.delay)) < 0.5
    hover = fly(plans, vmax, ids, DELTA, policy="filed", perturbations=Perturbations(seed=2))
    assert hover.tracks.t[np.argmax(hover.tracks.air[:, 0])] < plans[0][0, 3] - 30  # holds and runs up first


def test_drones_starting_in_loss_get_a_ground_hold_from_the_hub():
    """Two drones whose plans begin 3 m apart: as filed they fly the loss; with the hub, the lower
    priority one (on the ground, reporting in_air false, its plan not started) is held there: its
    revision starts later from the same point, and nothing is lost in flight."""
    plans, ids, prio, vmax = _side_by_side()
    filed = fly(plans, vmax, ids, DELTA, policy="filed", entry="inflight")
    assert filed.losses.pairs == 1 and float(filed.losses.distance.min()) < 4.0
    f, loop = fly_hub(plans, ids, prio, vmax, entry="inflight")
    assert f.losses.pairs == 0, f.report()["losses"]
    b = loop.hub.drones["b"]
    first = b.history[0]
    assert first.issued_at < EPOCH + plans[1][0, 3]  # decided before it took off
    assert b.waypoints[0, 3] > plans[1][0, 3] + 1.0  # it starts later ...
    np.testing.assert_allclose(b.waypoints[0, :3], plans[1][0, :3], atol=1e-6)  # ... from where it takes off
    assert loop.hub.drones["a"].revision == 0
    air = f.tracks.air[:, 1]
    assert f.tracks.t[np.argmax(air)] > plans[1][0, 3] + 1.0  # and it did take off later


def test_a_drone_late_on_the_ground_waits_for_a_new_take_off_slot():
    """Ready up to 10 s late (its plans resolved for on-time take-offs), a drone does not take off
    into the traffic on its own: it waits on the ground for the new take-off slot the hub sends
    (its plan from a couple of seconds after the hub's decision, resolved with the rest), then
    flies it on time: no catch-up, nothing lost."""
    from utm4d.hub.config import SLOT_TOLERANCE

    plans, ids, prio, vmax = crossing(2)
    pert = Perturbations(takeoff_delay=10.0, seed=3)
    f, loop = fly_hub(plans, ids, prio, vmax, pert=pert, entry="inflight")
    _, delay, _, _ = pert.vehicles(vmax)
    late = np.flatnonzero(delay > SLOT_TOLERANCE + 0.5)
    assert late.size >= 2
    for i in late.tolist():
        d = loop.hub.drones[ids[i]]
        slot = float(d.waypoints[0, 3])
        ready = plans[i][0, 3] + delay[i]
        assert slot >= ready - SLOT_TOLERANCE  # a slot it is ready for (within the tolerance) ...
        assert d.history[0].issued_at < EPOCH + slot  # ... sent before it
        took_off = f.tracks.t[np.argmax(f.tracks.air[:, i])]
        assert took_off == pytest.approx(max(slot, ready), abs=0.6)  # flown from then (tracks at 2 Hz)
        assert f.delay[i] <= slot - plans[i][0, 3] + SLOT_TOLERANCE + 0.5  # on its new schedule: no long catch-up
        assert f.delay[i] >= delay[i] - SLOT_TOLERANCE - 0.5  # (not back on the filed one by sprinting)
    assert f.losses.pairs == 0
