"""Resolution of the flown paths (issue 11): the incremental monitor, the resolver chain, honesty."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from utm4d import deconfliction as dc
from utm4d.monitoring import LossMonitor, detect_continuous, detect_continuous_exhaustive, loss_pieces
from utm4d.monitoring.continuous import segments_at
from utm4d.kinematics import traffic_over_limits
from utm4d.plans import SPEED_TOLERANCE, Traffic, resample

DELTA, TAU = 50.0, 5.0
SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def straight(start, goal, t0, t1, tau=TAU):
    return resample(np.array([[*start, t0], [*goal, t1]], dtype=float), tau)


def traffic_of(wps, priority=None, max_speed=20.0):
    n = len(wps)
    pr = [0] * n if priority is None else priority
    vm = max_speed if np.ndim(max_speed) else [max_speed] * n
    return Traffic.from_arrays([f"u{k}" for k in range(n)], pr, vm, wps)


@st.composite
def scenarios(draw, n_min=3, n_max=6, box=300.0, priorities=(0, 1, 2)):
    """Straight lines through a small box at <= 10 m/s (max 20), random phases, some climbing,
    each at most 60 s long and starting within 10 s: a resolution always exists (at worst the
    plans fly one after the other), so the resolver must leave nothing."""
    n = draw(st.integers(n_min, n_max))
    coord = st.floats(0.0, box, allow_nan=False)
    wps, prio = [], []
    for _ in range(n):
        a = np.array([draw(coord), draw(coord), draw(st.floats(20.0, 120.0))])
        b = np.array([draw(coord), draw(coord), a[2] if draw(st.booleans()) else draw(st.floats(20.0, 120.0))])
        t0 = draw(st.floats(0.0, 10.0))
        dur = max(draw(st.floats(20.0, 50.0)), float(np.linalg.norm(b - a)) / 10.0)
        wps.append(straight(a, b, t0, t0 + dur))
        prio.append(draw(st.sampled_from(priorities)))
    return traffic_of(wps, prio)


def pair_set(p) -> set[tuple[int, int]]:
    return set(zip(p.ia.tolist(), p.ib.tolist()))


def check_resolution(traffic: Traffic, res: dc.Resolution, separation: float = DELTA, band=None) -> None:
    """Everything a resolution must keep, checked independently of the resolver: no loss of the
    flown paths (the all-pairs oracle), every segment within max_speed, the top-priority plan and
    every higher-priority arrival untouched, times only later and still increasing, the band."""
    pts, own, off = res.points, traffic.owner, traffic.offsets
    left = detect_continuous_exhaustive(pts, own, off, separation)
    assert len(left) == 0, f"{len(left)} losses left, closest {left.distance.min():.2f} m"
    assert res.remaining.shape[0] == 0 and res.unresolved == []
    for k in range(traffic.n_plans):
        p, q = pts[off[k]:off[k + 1]], traffic.points[off[k]:off[k + 1]]
        v = np.linalg.norm(np.diff(p[:, :3], axis=0), axis=1) / np.diff(p[:, 3])
        assert v.max() <= traffic.max_speed[k] * (1 + SPEED_TOLERANCE)
        assert (np.diff(p[:, 3]) > 0).all() and (p[:, 3] >= q[:, 3] - 1e-9).all()
        if traffic.priority[k] > np.delete(traffic.priority, k).max(initial=-1):
            np.testing.assert_array_equal(p, q)  # the top priority never moves
        if band is not None:
            assert (p[:, 2] >= np.minimum(band[0], q[:, 2]) - 1e-9).all()
        # first and last waypoints keep their positions (take-off, landing)
        np.testing.assert_array_equal(p[[0, -1], :3], q[[0, -1], :3])
    # and nothing asks more than PX4 flies (climb / descent rates, acceleration, jerk) where the
    # filed plan did not already
    over_speed, over_dyn = traffic_over_limits(pts, off, traffic.max_speed, reference=traffic.points)
    assert not over_speed.any() and not over_dyn.any(), (np.flatnonzero(over_speed), np.flatnonzero(over_dyn))


# ----------------------------------------------------------------------------------------------
# The incremental monitor is exact


@SETTINGS
@given(scenarios(3, 8, box=200.0), st.integers(0, 2**31 - 1))
def test_loss_monitor_equals_full_detection_after_random_changes(traffic, seed):
    rng = np.random.default_rng(seed)
    pts = traffic.points.copy()
    mon = LossMonitor(pts, traffic.owner, traffic.offsets, DELTA, TAU, reach=DELTA + 5)
    assert pair_set(mon.pieces) == pair_set(loss_pieces(pts, traffic.owner, traffic.offsets, DELTA, TAU))
    for _ in range(4):
        rows = rng.choice(pts.shape[0], size=min(6, pts.shape[0]), replace=False)
        pts[rows, :3] += rng.normal(0.0, 40.0, (rows.shape[0], 3))
        plan = int(rng.integers(traffic.n_plans))  # delay the rest of one plan (a long segment)
        r0 = int(traffic.offsets[plan] + rng.integers(traffic.offsets[plan + 1] - traffic.offsets[plan]))
        pts[r0:traffic.offsets[plan + 1], 3] += rng.uniform(0.0, 40.0)
        mon.update(pts, np.concatenate([rows, np.arange(r0, traffic.offsets[plan + 1])]))
        full = loss_pieces(pts, traffic.owner, traffic.offsets, DELTA, TAU)
        assert pair_set(mon.pieces) == pair_set(full)
        np.testing.assert_allclose(np.sort(mon.pieces.distance), np.sort(full.distance))


def test_loss_monitor_probe_sees_what_a_detection_would():
    a = straight((-300, 0, 50), (300, 0, 50), 0, 60)
    b = straight((0, -300, 50), (0, 300, 50), 0, 60)
    tr = traffic_of([a, b])
    mon = LossMonitor(tr.points, tr.owner, tr.offsets, DELTA, TAU, reach=60.0)
    assert len(mon.pieces) > 0
    later = tr.points.copy()
    later[tr.offsets[1]:, 3] += 20.0  # b 20 s later: 200 m behind at the crossing
    probe = segments_at(later, tr.owner, np.arange(tr.offsets[1], tr.offsets[2] - 1))
    assert len(mon.probe(probe)) == 0
    assert len(mon.probe(segments_at(tr.points, tr.owner, np.arange(tr.offsets[1], tr.offsets[2] - 1)))) > 0
    with pytest.raises(ValueError):
        mon.probe(probe, threshold=61.0)


@SETTINGS
@given(scenarios(3, 8, box=200.0), st.integers(0, 2**31 - 1))
def test_probe_of_delayed_copies_from_one_neighbour_query(traffic, seed):
    """The time stage's shortcut: the neighbours of a few rows found once, up to the largest delay
    later, then every delayed or stretched copy of them checked against those only, gives
    exactly the pieces a full probe of each copy gives."""
    from utm4d.deconfliction.continuous import _probe_segments

    rng = np.random.default_rng(seed)
    mon = LossMonitor(traffic.points, traffic.owner, traffic.offsets, DELTA, TAU, reach=DELTA + 5)
    n_opt = 6
    mover = rng.integers(traffic.n_plans, size=n_opt)
    size = traffic.offsets[mover + 1] - traffic.offsets[mover]
    first = (rng.random(n_opt) * size).astype(np.int64)  # from this local row on, later by delay
    delay = rng.choice([0.5, 3.0, 12.5, 40.0, 60.0], size=n_opt)
    probe, _ = _probe_segments(traffic.points, traffic.offsets, mover, first, delay)
    rows = np.unique(probe.row)
    near = mon.near_later(rows, float(delay.max()), threshold=DELTA + 2)
    got = mon.probe_later(probe, np.searchsorted(rows, probe.row), near, threshold=DELTA + 2)
    want = mon.probe(probe, threshold=DELTA + 2)
    key = lambda p: sorted(zip(p.sa.tolist(), p.sb.tolist(), np.round(p.distance, 9).tolist()))  # noqa: E731
    assert key(got) == key(want)
    with pytest.raises(ValueError):
        mon.near_later(rows, 1.0, threshold=DELTA + 6)  # beyond the reach its cells were sized for


# ----------------------------------------------------------------------------------------------
# The chain leaves nothing where a resolution exists


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenarios())
def test_random_plans_are_always_resolved(traffic):
    res = dc.resolve_continuous(traffic, DELTA, TAU, altitude_limits=(0.0, None))
    check_resolution(traffic, res, band=(0.0, None))


SWAP = [np.array([[0, 4, 20, 0], [0, 3, 20, 5], [0, 2, 20, 10], [0, 1, 20, 15], [0, 0, 20, 20]], float),
        np.array([[0, 0, 20, 1], [0, 0.25, 20, 6], [0, 0.5, 20, 11], [0, 0.75, 20, 16], [0, 1, 20, 21]], float)]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenarios(2, 2, priorities=(0, 1)))
@example(traffic_of(SWAP))  # the paper's rule cannot swap these over (tests/test_deconfliction.py)
@example(traffic_of(SWAP, [0, 1]))
def test_two_plans_are_always_resolved(traffic):
    """Paper 3.1.2's claim (two plans at <= max_speed / 2 can always be separated), on the flown
    paths, holds for the default chain."""
    res = dc.resolve_continuous(traffic, DELTA, TAU)
    check_resolution(traffic, res)


def test_a_resolver_that_does_nothing_fails_the_check():
    tr = traffic_of([straight((-300, 0, 50), (300, 0, 50), 0, 60), straight((0, -300, 50), (0, 300, 50), 0, 60)])
    n = tr.points.shape[0]
    nothing = dc.Resolution(tr.points.copy(), 0, np.empty((0, 2), dtype=np.int64), [], np.zeros(n, bool), tr.offsets)
    with pytest.raises(AssertionError, match="losses left"):
        check_resolution(tr, nothing)
    check_resolution(tr, dc.resolve_continuous(tr, DELTA, TAU))


@settings(max_examples=10, deadline=None)
@given(scenarios(6, 8))
def test_deterministic(tr):
    a = dc.resolve_continuous(tr, DELTA, TAU)
    b = dc.resolve_continuous(tr, DELTA, TAU)
    np.testing.assert_array_equal(a.points, b.points)
    assert a.stages == b.stages and a.iterations == b.iterations


def test_running_along_a_higher_priority_line_is_resolved():
    # the oscillating case: a lower-priority drone crossing the line of a higher-priority
    # one that moves along it; the joining line at the closest approach lies along that line
    hi = straight((-500, 0, 50), (500, 0, 50), 0, 100)
    lo = straight((-300, 0, 50), (300, 0, 50), 0, 100)  # same line, slower: overtaken
    tr = traffic_of([hi, lo], [1, 0])
    res = dc.resolve_continuous(tr, DELTA, TAU)
    check_resolution(tr, res)


def test_head_on_on_one_line_both_keep_right():
    a = straight((-400, 0, 50), (400, 0, 50), 0, 80)
    b = straight((400, 0, 50), (-400, 0, 50), 0, 80)
    tr = traffic_of([a, b])
    res = dc.resolve_continuous(tr, DELTA, TAU)
    check_resolution(tr, res)
    mid = tr.offsets[1] // 2
    assert res.points[mid, 1] < 0 < res.points[tr.offsets[1] + mid, 1]  # a east-bound goes south (its right)


def test_a_crossing_resolved_geometrically_keeps_every_arrival_time():
    a = straight((-450, 0, 50), (450, 0, 50), 2.5, 47.5)
    b = straight((0, -450, 50), (0, 450, 50), 2.5, 47.5)
    tr = traffic_of([a, b], [1, 0], max_speed=40.0)
    res = dc.resolve_continuous(tr, DELTA, TAU)
    check_resolution(tr, res)
    np.testing.assert_array_equal(res.points[:, 3], tr.points[:, 3])
    assert not res.moved[tr.owner == 0].any() and res.moved[tr.owner == 1].any()
    assert res.delay.max() == 0.0


def test_a_conflict_at_take_off_starts_the_lower_priority_plan_later():
    # both take off from the same pad at the same time: no push can help (the first waypoint is
    # where the drone is), the lower-priority one starts later
    a = straight((0, 0, 10), (400, 0, 10), 0, 40)
    b = straight((0, 0, 10), (0, 400, 10), 0, 40)
    tr = traffic_of([a, b], [1, 0])
    res = dc.resolve_continuous(tr, DELTA, TAU)
    check_resolution(tr, res)
    assert res.delay[1] > 0 and res.delay[0] == 0
    off = tr.offsets
    assert res.points[off[1], 3] > 0  # b's start moved


def test_a_mover_that_would_wait_inside_the_others_path_slows_down_earlier():
    """Three drones meet at one point 10 s ahead (5 m/s, max_speed 12; delta 10 m + margin 2), the
    lowest priority from the south-east. The pushes leave it 9.2 m from the top priority; slowing
    the segment just before that loss would have it wait 4 m beside the top drone's line. It slows
    an earlier segment instead (it was reported "boxed in", unresolved)."""
    from hubsim import converging

    point = (0.0, 100.0)
    plans = [converging("top", 2, point, 180.0, 22.0), converging("mid", 1, point, 60.0, 22.0),
             converging("low", 0, point, -60.0, 22.0)]
    wps = [p.waypoints[p.waypoints[:, 3] >= 12.0] for p in plans]  # seen from t = 12 s
    tr = Traffic.from_arrays([p.id for p in plans], [p.priority for p in plans], [p.max_speed for p in plans], wps)
    frozen = tr.points[:, 3] <= 14.0  # the hub's freeze window, 2 tau
    res = dc.resolve_continuous(tr, 10.0, 1.0, margin=2.0, frozen=frozen, may_start_later=False)
    check_resolution(tr, res, separation=12.0)
    assert res.delay[2] > 0 and res.delay[0] == 0


def test_one_stuck_pair_does_not_stop_the_others():
    # pair 1: both first waypoints frozen 10 m apart at t = 0 (nothing can change it); pair 2: a
    # plain crossing elsewhere, which must still be resolved
    s1 = straight((0, 0, 10), (300, 0, 10), 0, 30)
    s2 = straight((10, 0, 10), (10, 300, 10), 0, 30)
    c1 = straight((5000, 0, 50), (5600, 0, 50), 0, 60)
    c2 = straight((5300, -300, 50), (5300, 300, 50), 0, 60)
    tr = traffic_of([s1, s2, c1, c2], [0, 0, 1, 0])
    frozen = np.zeros(tr.points.shape[0], dtype=bool)
    frozen[tr.offsets[0]] = frozen[tr.offsets[1]] = True
    res = dc.resolve_continuous(tr, DELTA, TAU, frozen=frozen, may_start_later=False)
    left = detect_continuous(res.points, tr.owner, tr.offsets, DELTA, TAU)
    assert set(map(tuple, left.plan_pairs().tolist())) == {(0, 1)}
    [u] = res.unresolved
    assert (u.plan, u.other) == ("u0", "u1") and u.time == pytest.approx(0.0) and u.distance == pytest.approx(10.0)
    assert "neither plan may change" in u.reason


def test_boxed_in_by_a_higher_priority_plan_is_reported_with_the_reason():
    # a higher-priority drone hovers on the lower one's path for 20 min; the lower one flies at its
    # max speed (no detour possible) and is already flying (may not start later)
    lo = straight((-300, 0, 50), (300, 0, 50), 0, 60)
    hover = np.array([[0, 0, 50, 0.0], [0, 0, 50, 1200.0]])
    tr = traffic_of([lo, resample(hover, TAU)], [0, 5], max_speed=[10.0, 5.0])
    res = dc.resolve_continuous(tr, DELTA, TAU, may_start_later=False, altitude_limits=(0.0, 60.0))
    [u] = res.unresolved
    assert (u.plan, u.other) == ("u0", "u1") and "boxed in by higher-priority u1" in u.reason
    assert u.distance < DELTA and res.remaining.shape[0] > 0
    np.testing.assert_array_equal(res.points[tr.owner == 1], tr.points[tr.owner == 1])


def test_hysteresis_trigger_leaves_a_pair_inside_the_clearance_alone():
    # 49.7 m at the closest approach: a loss at delta 50 with the trigger at delta, none with the
    # trigger 0.5 m lower (what the hub uses so that tracking noise does not cause revisions)
    a = straight((-300, 0, 50), (300, 0, 50), 0, 60)
    b = straight((-300, 49.7, 50), (300, 49.7, 50), 0, 60)
    tr = traffic_of([a, b], [1, 0])
    quiet = dc.resolve_continuous(tr, DELTA, TAU, trigger=DELTA - 0.5)
    assert not quiet.moved.any() and quiet.iterations == 0
    res = dc.resolve_continuous(tr, DELTA, TAU)
    check_resolution(tr, res)
    gap = np.abs(res.points[tr.offsets[1] + 3, 1] - res.points[3, 1])
    assert gap >= DELTA + dc.DEFAULT_CLEARANCE - 1e-6  # pushed to delta + clearance, not just delta


@pytest.mark.parametrize("direction", ["horizontal", "vertical"])
def test_direction_restricts_the_pushes(direction):
    a = straight((-450, 0, 60), (450, 0, 60), 0, 90)
    b = straight((0, -450, 60), (0, 450, 60), 0, 90)
    tr = traffic_of([a, b], [1, 0])
    res = dc.resolve_continuous(tr, DELTA, TAU, direction=direction)
    check_resolution(tr, res)
    moved = res.points[tr.owner == 1] - tr.points[tr.owner == 1]
    if direction == "horizontal":
        assert np.abs(moved[:, 2]).max() == 0.0
    else:
        assert np.abs(moved[:, :2]).max() == 0.0


def test_bad_arguments():
    tr = traffic_of([straight((0, 0, 10), (100, 0, 10), 0, 20)])
    for kw in ({"direction": "up"}, {"clearance": -1}, {"trigger": 60.0}, {"max_iterations": -1}):
        with pytest.raises(ValueError):
            dc.resolve_continuous(tr, DELTA, TAU, **kw)
