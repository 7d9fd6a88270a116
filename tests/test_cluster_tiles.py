"""Tile geometry and the pair decider (pure): the halo holds every pair that can come within delta +
margin inside the horizon; every cross-monitor pair is decided by exactly one monitor; a cycle
split over two monitors revises what the single hub's cycle revises, each drone by one monitor."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from utm4d.cluster.tiles import decider, dilate, effective_priority, halo_tiles, preferred_owner, reach, tile_of
from utm4d.hub import DroneSnapshot, HubConfig, monitoring_cycle
from utm4d.hub.cycle import decides

from hubsim import crossing_pair

UNHEARD = 2**62


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.floats(10, 500), st.floats(1, 30), st.floats(5, 120), st.floats(0.5, 10), st.integers(0, 2**32 - 1))
def test_the_halo_holds_every_pair_that_can_meet_inside_the_horizon(size, speed, horizon, tau, seed):
    """Two drones flying straight at <= max speed from anywhere: if they come within delta + margin
    inside the horizon, each one's tile is within the halo of the other's."""
    rng = np.random.default_rng(seed)
    delta, margin, dev = 10.0, 2.0, 5.0
    r = reach(delta, margin, speed, horizon, tau, dev)
    rings = halo_tiles(r, size)
    for _ in range(20):
        p = rng.uniform(-3 * r, 3 * r, (2, 2))
        v = rng.normal(size=(2, 2))
        v *= (speed * rng.uniform(0, 1, (2, 1))) / np.linalg.norm(v, axis=1, keepdims=True)
        off = rng.uniform(-dev, dev, (2, 2))  # where its estimate starts, off its reported position
        t = np.linspace(0, horizon + tau, 400)
        a = p[0] + off[0] + v[0] * t[:, None]
        b = p[1] + off[1] + v[1] * t[:, None]
        if np.linalg.norm(a - b, axis=1).min() < delta + margin:
            ta, tb = tile_of(*p[0], size), tile_of(*p[1], size)
            assert max(abs(ta[0] - tb[0]), abs(ta[1] - tb[1])) <= rings


def test_tiles_and_owners():
    assert tile_of(0.0, 0.0, 100) == (0, 0) and tile_of(-0.1, 99.9, 100) == (-1, 0)
    assert len(dilate({(0, 0)}, 2)) == 25
    members = ["m0", "m1", "m2"]
    owners = {preferred_owner((i, j), members) for i in range(10) for j in range(10)}
    assert owners == set(members)  # rendezvous hashing spreads the tiles
    # a monitor's loss moves only its tiles
    before = {(i, j): preferred_owner((i, j), members) for i in range(20) for j in range(20)}
    after = {t: preferred_owner(t, ["m0", "m2"]) for t in before}
    assert all(after[t] == o for t, o in before.items() if o != "m1")
    # blocks keep neighbouring tiles together
    assert len({preferred_owner((i, j), members, block=4) for i in range(4) for j in range(4)}) == 1


@settings(max_examples=500, deadline=None, derandomize=True)
@given(st.integers(-2, 2), st.integers(-2, 2), st.booleans(), st.booleans(), st.sampled_from(["m0", "m1", "m2"]),
       st.sampled_from(["m0", "m1", "m2"]), st.sampled_from(["a", "b"]))
def test_each_pair_is_decided_by_exactly_one_monitor(pa, pb, ma, mb, oa, ob, first):
    """The owner of a computes the pair with its ranks, the owner of b with its own: exactly one
    says it decides, and it is the one decider() names; within one monitor, that monitor."""
    ida, idb = ("a", "b") if first == "a" else ("b", "a")

    def view(me):
        snaps = []
        for did, p, mv, o in ((ida, pa, ma, oa), (idb, pb, mb, ob)):
            rank, _ = effective_priority(p, mv, o == me, o, me, UNHEARD)
            snaps.append(DroneSnapshot(did, p, 5.0, np.zeros((2, 4)), 0.0, None, mv, o == me, rank))
        return decides(*snaps)

    deciders = {me for me in {oa, ob} if view(me)}
    assert len(deciders) == 1
    assert deciders == {decider(pa, pb, ma, mb, oa, ob, ida, idb)}


def test_a_cycle_split_over_two_monitors_revises_what_the_single_hub_revises():
    """hubsim's crossing pair (lo, priority 0, dips 2 m from hi): the single hub revises lo. Monitor A
    owning lo (hi in its halo) revises lo the same way; monitor B owning hi revises nothing and
    decides nothing."""
    hi, lo = crossing_pair()
    cfg = HubConfig(safety_distance=4.0, tau=1.0, horizon=30.0, margin=0.5)
    now = 2.0

    def snaps(owner_of, me):
        out = []
        for p in (hi, lo):
            o = owner_of[p.id]
            rank, _ = effective_priority(p.priority, True, o == me, o, me, UNHEARD) if me else (None, 0)
            out.append(DroneSnapshot(p.id, p.priority, p.max_speed, p.waypoints, 0.0, None, True,
                                     True if me is None else o == me, rank))
        return out

    single = monitoring_cycle(snaps({"hi": None, "lo": None}, None), now, cfg)
    owners = {"hi": "B", "lo": "A"}
    a = monitoring_cycle(snaps(owners, "A"), now, cfg)
    b = monitoring_cycle(snaps(owners, "B"), now, cfg)
    assert list(single.revised) == [1] and list(a.revised) == [1] and b.revised == {}
    np.testing.assert_allclose(a.revised[1], single.revised[1])
    assert len(a.events) == 1 and b.events == [] and b.continuous == []
