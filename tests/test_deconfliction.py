"""Tactical deconfliction (paper 3.1.2) and the time-shift baseline, checked against the exhaustive oracle."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from utm4d import deconfliction as dc
from utm4d.deconfliction.waypoint import _Neighbourhood as Neighbourhood
from utm4d.monitoring import detect_exhaustive
from utm4d.plans import SPEED_TOLERANCE, Traffic, resample

DELTA, TAU = 50.0, 5.0
SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def straight(start, goal, t0, t1, tau=TAU):
    wp = np.array([[*start, t0], [*goal, t1]], dtype=float)
    return resample(wp, tau)


def traffic_of(wps, priority=None, max_speed=20.0):
    n = len(wps)
    pr = [0] * n if priority is None else priority
    vm = max_speed if np.ndim(max_speed) else [max_speed] * n
    return Traffic.from_arrays([f"u{k}" for k in range(n)], pr, vm, wps)


def speeds(traffic: Traffic, points: np.ndarray, offsets=None) -> list[tuple[float, float]]:
    """(max segment speed, max_speed) per plan."""
    offsets = traffic.offsets if offsets is None else offsets
    out = []
    for k in range(traffic.n_plans):
        p = points[offsets[k] : offsets[k + 1]]
        v = np.linalg.norm(np.diff(p[:, :3], axis=0), axis=1) / np.diff(p[:, 3])
        out.append((float(v.max()), float(traffic.max_speed[k])))
    return out


def assert_feasible(traffic, points, offsets=None):
    for v, vmax in speeds(traffic, points, offsets):
        assert v <= vmax * (1 + SPEED_TOLERANCE), (v, vmax)


@st.composite
def scenarios(draw, n_min=2, n_max=6, box=300.0, priorities=(0, 1, 2), max_speed=20.0):
    """Straight-line plans crossing a small box at <= 10 m/s (half of max_speed 20), random phases."""
    n = draw(st.integers(n_min, n_max))
    coord = st.floats(0.0, box, allow_nan=False)
    wps, prio = [], []
    for _ in range(n):
        a = np.array([draw(coord), draw(coord), draw(st.floats(20.0, 120.0))])
        b = np.array([draw(coord), draw(coord), draw(st.floats(20.0, 120.0))])
        t0 = draw(st.floats(0.0, 10.0))
        dur = max(draw(st.floats(20.0, 60.0)), np.linalg.norm(b - a) / 10.0)
        wps.append(straight(a, b, t0, t0 + dur))
        prio.append(draw(st.sampled_from(priorities)))
    return traffic_of(wps, prio, max_speed)


# ----------------------------------------------------------------------------------------------
# Geometric resolution: properties


@SETTINGS
@given(scenarios(), st.sampled_from(dc.DIRECTIONS))
def test_geometric_properties(traffic, direction):
    res = dc.resolve_geometric(traffic, DELTA, TAU, direction=direction, detector=detect_exhaustive)
    oracle = detect_exhaustive(res.points, traffic.owner, DELTA, TAU)
    # what is reported as left is exactly what the oracle finds; resolved means conflict-free
    np.testing.assert_array_equal(res.remaining, oracle)
    assert (len(res.unresolved) == 0) == (oracle.shape[0] == 0)
    # arrival times never change, rows stay the same
    assert res.points.shape == traffic.points.shape
    np.testing.assert_array_equal(res.points[:, 3], traffic.points[:, 3])
    np.testing.assert_array_equal(res.moved, np.any(res.points != traffic.points, axis=1))
    assert_feasible(traffic, res.points)
    if direction == "horizontal":
        np.testing.assert_array_equal(res.points[:, 2], traffic.points[:, 2])
    if direction == "vertical":
        np.testing.assert_array_equal(res.points[:, :2], traffic.points[:, :2])
    # the top-priority plans never move unless they conflict among themselves
    top = traffic.priority == traffic.priority.max()
    pairs0 = detect_exhaustive(traffic.points, traffic.owner, DELTA, TAU)
    among_top = top[traffic.owner[pairs0[:, 0]]] & top[traffic.owner[pairs0[:, 1]]]
    if not among_top.any():
        assert not res.moved[top[traffic.owner]].any()
    # a plan moves only if it is in (or its waypoints got pushed into) conflict: never without any
    if pairs0.shape[0] == 0:
        assert not res.moved.any() and res.iterations == 0


def test_the_papers_rule_cannot_swap_two_plans_over_and_says_so():
    """Paper 3.1.2 says two plans cruising <= max_speed / 2 can always be separated. Not by its
    rule: two near-coincident plans that swap sides along y (u0 from y 4 to 0, u1 from 0 to 1)
    are pushed apart along their joining line, +y at the start and -y at the end, so they must
    cross each other in between; the pushes oscillate. The rule reports it (the default chain
    resolves it: tests/test_resolution.py)."""
    u0 = np.array([[0, 4, 20, 0], [0, 3, 20, 5], [0, 2, 20, 10], [0, 1, 20, 15], [0, 0, 20, 20]], float)
    u1 = np.array([[0, 0, 20, 1], [0, 0.25, 20, 6], [0, 0.5, 20, 11], [0, 0.75, 20, 16], [0, 1, 20, 21]], float)
    traffic = traffic_of([u0, u1])
    res = dc.resolve_geometric(traffic, DELTA, TAU, detector=detect_exhaustive)
    left = detect_exhaustive(res.points, traffic.owner, DELTA, TAU)
    assert left.shape[0] > 0
    np.testing.assert_array_equal(res.remaining, left)
    assert res.unresolved and res.unresolved[0].reason == "still in conflict after 100 iterations"


@settings(max_examples=30, deadline=None)
@given(scenarios(n_min=3, n_max=8, box=400.0), st.sampled_from(dc.DIRECTIONS))
def test_incremental_redetection_equals_full(traffic, direction):
    a = dc.resolve_geometric(traffic, DELTA, TAU, direction=direction, detector=detect_exhaustive)
    b = dc.resolve_geometric(traffic, DELTA, TAU, direction=direction, detector=detect_exhaustive, incremental=False)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.remaining, b.remaining)
    assert a.iterations == b.iterations


def test_redetect_matches_full_detection_after_random_moves():
    rng = np.random.default_rng(11)
    wps = [straight(rng.uniform(-300, 300, 3), rng.uniform(-300, 300, 3), rng.uniform(0, 5), 60) for _ in range(30)]
    tr = traffic_of(wps)
    pts = tr.points.copy()
    prev = detect_exhaustive(pts, tr.owner, DELTA, TAU)
    index = Neighbourhood(pts, DELTA, TAU)
    for _ in range(5):
        rows = np.unique(rng.integers(0, pts.shape[0], 40))
        pts[rows, :3] += rng.normal(0, 60, (rows.shape[0], 3))
        if not index.update(pts, rows):
            index = Neighbourhood(pts, DELTA, TAU)
        got = dc.redetect(detect_exhaustive, pts, tr.owner, DELTA, TAU, prev, rows, index)
        prev = detect_exhaustive(pts, tr.owner, DELTA, TAU)
        np.testing.assert_array_equal(got, prev)


def test_grid_detector_gives_the_same_resolution():
    rng = np.random.default_rng(7)
    wps = [straight(rng.uniform(0, 600, 3) * [1, 1, 0.2], rng.uniform(0, 600, 3) * [1, 1, 0.2], 0, 100) for _ in range(12)]
    tr = traffic_of(wps)
    a = dc.resolve_geometric(tr, DELTA, TAU, detector=detect_exhaustive)
    b = dc.resolve_geometric(tr, DELTA, TAU, cell=100.0)
    assert a.initial_conflicts > 0
    np.testing.assert_array_equal(a.points, b.points)
    assert a.remaining.shape[0] == b.remaining.shape[0] == 0


# ----------------------------------------------------------------------------------------------
# Geometric resolution: hand-checked cases


def crossing_pair(priority=(0, 0), z=(50.0, 50.0)):
    """Two plans crossing at (250, 250) at t = 25 s: one waypoint pair 0 m apart (+ neighbours)."""
    a = straight((0, 250, z[0]), (500, 250, z[0]), 0, 50)
    b = straight((250, 0, z[1]), (250, 500, z[1]), 0, 50)
    return traffic_of([a, b], list(priority))


def test_equal_priorities_share_the_manoeuvre():
    tr = traffic_of(
        [straight((0, 250, 50), (500, 250, 50), 0, 50), straight((0, 280, 50), (500, 280, 50), 0, 50)]
    )
    res = dc.resolve_geometric(tr, DELTA, TAU, detector=detect_exhaustive)
    assert res.remaining.shape[0] == 0 and res.iterations == 1
    da = res.points[tr.owner == 0, :3] - tr.points[tr.owner == 0, :3]
    db = res.points[tr.owner == 1, :3] - tr.points[tr.owner == 1, :3]
    # parallel tracks 30 m apart: each moves 10 m (+ epsilon) away from the other, half each
    np.testing.assert_allclose(da[:, 1], -(20 + dc.SEPARATION_EPSILON) / 2, atol=1e-6)
    np.testing.assert_allclose(db[:, 1], +(20 + dc.SEPARATION_EPSILON) / 2, atol=1e-6)
    np.testing.assert_allclose(da[:, [0, 2]], 0, atol=1e-12)
    gap = np.linalg.norm(res.points[tr.owner == 0, :3] - res.points[tr.owner == 1, :3], axis=1)
    assert (gap > DELTA).all() and (gap < DELTA + 2 * dc.SEPARATION_EPSILON).all()


def test_lower_priority_moves_alone():
    tr = traffic_of(
        [straight((0, 250, 50), (500, 250, 50), 0, 50), straight((0, 280, 50), (500, 280, 50), 0, 50)],
        priority=[3, 1],
    )
    res = dc.resolve_geometric(tr, DELTA, TAU, detector=detect_exhaustive)
    np.testing.assert_array_equal(res.points[tr.owner == 0], tr.points[tr.owner == 0])
    np.testing.assert_allclose(res.points[tr.owner == 1, 1], 300 + dc.SEPARATION_EPSILON, atol=1e-6)


def test_coincident_waypoints_separate_deterministically():
    tr = crossing_pair()
    r1 = dc.resolve_geometric(tr, DELTA, TAU, detector=detect_exhaustive)
    r2 = dc.resolve_geometric(tr, DELTA, TAU, detector=detect_exhaustive)
    assert tr.points[5, 0] == tr.points[16, 0] and tr.points[5, 1] == tr.points[16, 1]  # coincident at t=25
    assert r1.remaining.shape[0] == 0
    np.testing.assert_array_equal(r1.points, r2.points)
    assert_feasible(tr, r1.points)


@pytest.mark.parametrize("direction", ["horizontal", "vertical"])
def test_stacked_or_level_fallbacks(direction):
    # plans 20 m apart vertically over the same track: horizontal must use the sideways fallback
    # (there is no horizontal component), vertical the plain one; level crossing the reverse
    z = (50.0, 70.0) if direction == "horizontal" else (50.0, 50.0)
    a = straight((0, 250, z[0]), (500, 250, z[0]), 0, 50)
    b = straight((0, 250, z[1]), (500, 250, z[1]), 0, 50) if direction == "horizontal" else straight(
        (250, 0, z[1]), (250, 500, z[1]), 0, 50
    )
    tr = traffic_of([a, b], [0, 1])
    res = dc.resolve_geometric(tr, DELTA, TAU, direction=direction, detector=detect_exhaustive)
    assert res.remaining.shape[0] == 0
    assert res.moved[tr.owner == 0].any() and not res.moved[tr.owner == 1].any()
    if direction == "horizontal":
        np.testing.assert_array_equal(res.points[:, 2], tr.points[:, 2])
    else:
        np.testing.assert_array_equal(res.points[:, :2], tr.points[:, :2])
        assert (res.points[res.moved, 2] > tr.points[res.moved, 2]).all()  # the mover climbs


def test_margin_separates_further():
    tr = crossing_pair(priority=(0, 1))
    res = dc.resolve_geometric(tr, DELTA, TAU, detector=detect_exhaustive, margin=10.0)
    assert detect_exhaustive(res.points, tr.owner, DELTA + 10.0, TAU).shape[0] == 0
    assert detect_exhaustive(dc.resolve_geometric(tr, DELTA, TAU, detector=detect_exhaustive).points, tr.owner, DELTA + 10.0, TAU).shape[0] > 0


def test_three_plans_iterate_like_fig8():
    """Three plans in a row, 30 m apart (paper Fig. 8): separating one pair pushes into the third."""
    wps = [straight((0, y, 50), (400, y, 50), 0, 40) for y in (200.0, 230.0, 260.0)]
    tr = traffic_of(wps, [0, 0, 0])
    res = dc.resolve_geometric(tr, DELTA, TAU, detector=detect_exhaustive)
    assert res.iterations > 1
    assert res.remaining.shape[0] == 0
    y = res.points[::9, 1]  # waypoint 0 of each plan (9 waypoints per plan)
    assert np.all(np.diff(y) > DELTA)  # order kept, all pairs now 50 m apart
    assert_feasible(tr, res.points)


def test_frozen_waypoints_never_move_and_both_frozen_is_reported():
    tr = crossing_pair(priority=(0, 0))
    frozen = tr.points[:, 3] < 22.0  # everything before t = 22 s is too close to change
    res = dc.resolve_geometric(tr, DELTA, TAU, detector=detect_exhaustive, frozen=frozen)
    np.testing.assert_array_equal(res.points[frozen], tr.points[frozen])
    assert res.remaining.shape[0] == 0
    # freeze the conflict itself: nothing can move, reported with the reason
    frozen_all = tr.points[:, 3] < 40.0
    res = dc.resolve_geometric(tr, DELTA, TAU, detector=detect_exhaustive, frozen=frozen_all)
    assert res.iterations == 0 and res.remaining.shape[0] > 0
    np.testing.assert_array_equal(res.points, tr.points)
    assert {u.reason for u in res.unresolved} == {"both waypoints frozen"}
    # a frozen lower-priority waypoint: the higher-priority plan still never moves
    tr = crossing_pair(priority=(0, 5))
    res = dc.resolve_geometric(tr, DELTA, TAU, detector=detect_exhaustive, frozen=(tr.owner == 0))
    assert not res.moved.any() and res.remaining.shape[0] > 0
    assert all("lower-priority plan u0 frozen" in u.reason for u in res.unresolved)


def test_equal_priority_partner_takes_all_when_one_is_frozen():
    tr = crossing_pair(priority=(2, 2))
    res = dc.resolve_geometric(tr, DELTA, TAU, detector=detect_exhaustive, frozen=(tr.owner == 1))
    assert res.remaining.shape[0] == 0
    assert not res.moved[tr.owner == 1].any() and res.moved[tr.owner == 0].any()


def test_taper_spreads_displacement_when_near_max_speed():
    # cruise 14 m/s with max 16 m/s: a 50 m sideways jump of one waypoint needs
    # hypot(70, 50) / 5 = 17.2 m/s, so the neighbours must move too
    a = straight((0, 250, 50), (700, 250, 50), 0, 50)
    b = straight((350, 250, 50), (350, 250.5, 50), 24.0, 26.0)  # a hovering drone at (350, 250)
    tr = traffic_of([a, b], [0, 1], max_speed=[16.0, 16.0])
    res = dc.resolve_geometric(tr, DELTA, TAU, detector=detect_exhaustive)
    assert res.remaining.shape[0] == 0
    assert_feasible(tr, res.points)
    moved = np.flatnonzero(res.moved[tr.owner == 0])
    assert moved.size >= 3  # the conflicting waypoint and at least its two neighbours
    d = np.linalg.norm(res.points[moved, :3] - tr.points[moved, :3], axis=1)
    assert d.max() == pytest.approx(d[np.argmax(d)]) and d.max() > 49.0


def test_infeasible_plan_is_reported_not_written_faster():
    # a slow drone (max 2 m/s) on a 3-waypoint plan cannot dodge 50 m within 10 s in any way
    a = straight((0, 250, 50), (20, 250, 50), 0, 10)
    b = straight((10, 250, 50), (10, 250.1, 50), 4.0, 6.0)
    tr = traffic_of([a, b], [0, 1], max_speed=[2.0, 2.0])
    res = dc.resolve_geometric(tr, DELTA, TAU, detector=detect_exhaustive)
    assert res.remaining.shape[0] > 0
    assert_feasible(tr, res.points)
    assert not res.moved.any()
    assert any(u.reason == "cannot be separated within max_speed" for u in res.unresolved)


def test_no_conflicts_no_change():
    tr = traffic_of([straight((0, 0, 50), (500, 0, 50), 0, 50), straight((0, 300, 50), (500, 300, 50), 0, 50)])
    res = dc.resolve_geometric(tr, DELTA, TAU)
    assert res.iterations == 0 and res.initial_conflicts == 0 and not res.moved.any()
    np.testing.assert_array_equal(res.points, tr.points)


def test_bad_arguments():
    tr = crossing_pair()
    with pytest.raises(ValueError, match="direction"):
        dc.resolve_geometric(tr, DELTA, TAU, direction="sideways")
    with pytest.raises(ValueError, match="shape"):
        dc.resolve_geometric(tr, DELTA, TAU, frozen=np.zeros(3, dtype=bool))
    with pytest.raises(ValueError, match="safety distance"):
        dc.resolve_geometric(tr, DELTA, TAU, cell=20.0)


# ----------------------------------------------------------------------------------------------
# Time shift


def strip_holds(p: np.ndarray) -> np.ndarray:
    """Positions with consecutive duplicates (hover rows) removed."""
    keep = np.r_[True, np.any(np.diff(p[:, :3], axis=0) != 0, axis=1)]
    return p[keep, :3]


@SETTINGS
@given(scenarios(n_max=5))
def test_timeshift_properties(traffic):
    res = dc.resolve_timeshift(traffic, DELTA, TAU, detector=detect_exhaustive, max_iterations=400)
    assume(res.iterations < 400)
    revised = res.revised(traffic)
    assert res.remaining.shape[0] == 0
    assert detect_exhaustive(revised.points, revised.owner, DELTA, TAU).shape[0] == 0
    assert_feasible(traffic, res.points, res.offsets)
    pairs0 = detect_exhaustive(traffic.points, traffic.owner, DELTA, TAU)
    top = traffic.priority == traffic.priority.max()
    first = int(np.argmax(traffic.priority))  # first listed of the top priority: yields to nobody
    n_delayed = 0
    for k in range(traffic.n_plans):
        a, b = traffic.plan_points(k), revised.plan_points(k)
        # same path in the same order, arriving no earlier; equally spaced plans stay spaced by tau
        np.testing.assert_array_equal(strip_holds(a), strip_holds(b))
        assert b[0, 3] >= a[0, 3] and b[-1, 3] >= a[-1, 3]
        assert np.all(np.diff(b[:, 3]) > 0)
        delayed = b.shape != a.shape or not np.array_equal(a, b)
        n_delayed += delayed
        if k == first or (top[k] and np.count_nonzero(top) == 1):
            assert not delayed  # the top-priority plan never yields
        if delayed:  # only plans that were (or came) into conflict and had to yield
            assert pairs0.shape[0] > 0
            assert k != first
    assert n_delayed == 0 if pairs0.shape[0] == 0 else n_delayed >= 1


def test_timeshift_delays_lower_priority_by_tau_with_hover():
    tr = crossing_pair(priority=(0, 1))
    res = dc.resolve_timeshift(tr, DELTA, TAU, detector=detect_exhaustive)
    assert res.remaining.shape[0] == 0 and res.iterations >= 1
    rev = res.revised(tr)
    np.testing.assert_array_equal(rev.plan_points(1), tr.plan_points(1))
    a0, a1 = tr.plan_points(0), rev.plan_points(0)
    n_holds = a1.shape[0] - a0.shape[0]
    assert n_holds >= 1
    np.testing.assert_allclose(np.diff(a1[:, 3]), TAU)  # still equally spaced (hover rows)
    np.testing.assert_allclose(a1[-1, 3], a0[-1, 3] + n_holds * TAU)  # arrives n * tau later
    assert res.moved.shape == (res.points.shape[0],) and res.moved.any()


def test_timeshift_conflict_at_start_delays_take_off():
    a = straight((0, 0, 50), (300, 0, 50), 0, 30)
    b = straight((10, 0, 50), (10, 300, 50), 0, 30)
    tr = traffic_of([a, b], [1, 0])
    res = dc.resolve_timeshift(tr, DELTA, TAU, detector=detect_exhaustive)
    rev = res.revised(tr)
    assert res.remaining.shape[0] == 0
    b1 = rev.plan_points(1)
    assert b1[0, 3] > 0  # take-off delayed: no hover row at its start
    np.testing.assert_array_equal(b1[0, :3], tr.plan_points(1)[0, :3])


# ----------------------------------------------------------------------------------------------
# Mean deviation


def test_mean_deviation_hand_computed():
    a = np.array([[0, 0, 0, 0], [5, 0, 0, 5], [10, 0, 0, 10]], dtype=float)
    b = np.array([[0, 100, 0, 0], [5, 100, 0, 5], [10, 100, 0, 10]], dtype=float)
    tr = traffic_of([a, b])
    rev = tr.points.copy()
    rev[1, :3] += (3.0, 4.0, 0.0)  # one waypoint 5 m off, five unchanged
    assert dc.mean_deviation(tr, rev) == pytest.approx(5.0 / 6.0)
    # time shift: plan a delayed by 5 s from its start (x = 0 at t = 5, 5 at 10, 10 at 15)
    delayed = np.vstack([a + [0, 0, 0, 5], b])
    # at the original times 0, 5, 10 the delayed plan is at x = 0, 0, 5: deviations 0, 5, 5
    assert dc.mean_deviation(tr, delayed, tr.offsets) == pytest.approx(10.0 / 6.0)
    # a hover row (different row count): hold at x = 5 from t = 5 to 10, then on
    held = np.array([[0, 0, 0, 0], [5, 0, 0, 5], [5, 0, 0, 10], [10, 0, 0, 15]], dtype=float)
    offs = np.array([0, 4, 7])
    # at t = 0, 5, 10: x = 0, 5, 5 -> deviations 0, 0, 5
    assert dc.mean_deviation(tr, np.vstack([held, b]), offs) == pytest.approx(5.0 / 6.0)


def test_mean_deviation_of_results():
    tr = crossing_pair(priority=(0, 1))
    g = dc.resolve_geometric(tr, DELTA, TAU, detector=detect_exhaustive)
    t = dc.resolve_timeshift(tr, DELTA, TAU, detector=detect_exhaustive)
    dg = dc.mean_deviation(tr, g.points)
    assert dg == pytest.approx(np.linalg.norm(g.points[:, :3] - tr.points[:, :3], axis=1).mean())
    assert 0 < dg < dc.mean_deviation(tr, t)
    assert dc.mean_deviation(tr, t) == dc.mean_deviation(tr, t.points, t.offsets)


# ----------------------------------------------------------------------------------------------
# Continuous mode (beyond the paper)


def test_continuous_resolves_a_crossing_the_waypoint_rule_misses():
    # perpendicular at 20 m/s, both sampled at t = 22.5 and 27.5 s: 70.7 m apart at the samples,
    # so no waypoint pair conflicts... but both are at the origin at t = 25 s
    a = straight((-450, 0, 50), (450, 0, 50), 2.5, 47.5)
    b = straight((0, -450, 50), (0, 450, 50), 2.5, 47.5)
    tr = traffic_of([a, b], [1, 0], max_speed=40.0)
    from utm4d.monitoring import detect_continuous

    assert detect_exhaustive(tr.points, tr.owner, DELTA, TAU).shape[0] == 0
    assert len(detect_continuous(tr.points, tr.owner, tr.offsets, DELTA, TAU)) == 1
    plain = dc.resolve_geometric(tr, DELTA, TAU)
    assert plain.iterations == 0 and not plain.moved.any()  # the paper's rule sees nothing to do
    res = dc.resolve_continuous(tr, DELTA, TAU)
    assert res.remaining.shape[0] == 0 and res.unresolved == []
    assert len(detect_continuous(res.points, tr.owner, tr.offsets, DELTA, TAU)) == 0
    assert detect_exhaustive(res.points, tr.owner, DELTA, TAU).shape[0] == 0
    assert not res.moved[tr.owner == 0].any() and res.moved[tr.owner == 1].any()
    np.testing.assert_array_equal(res.points[:, 3], tr.points[:, 3])
    assert_feasible(tr, res.points)


@settings(max_examples=25, deadline=None)
@given(scenarios(n_min=2, n_max=2, priorities=(0, 1)))
def test_continuous_two_plans(traffic):
    from utm4d.monitoring import detect_continuous

    res = dc.resolve_continuous(traffic, DELTA, TAU)
    left = detect_continuous(res.points, traffic.owner, traffic.offsets, DELTA, TAU)
    # honest report: remaining is empty exactly when the flown paths are clear
    assert (res.remaining.shape[0] == 0) == (len(left) == 0)
    assert res.remaining.shape[0] == 0, res.unresolved  # two plans at half max_speed: always clear
    assert_feasible(traffic, res.points)
    hi = int(np.argmax(traffic.priority))
    if traffic.priority[hi] > traffic.priority[1 - hi]:  # the higher priority never changes
        np.testing.assert_array_equal(res.points[traffic.owner == hi], traffic.points[traffic.owner == hi])
    assert (res.points[:, 3] >= traffic.points[:, 3]).all()  # a plan may only be delayed


# ----------------------------------------------------------------------------------------------
# Altitude band: no revision takes a waypoint below the floor or above the ceiling


def in_band(original: np.ndarray, revised: np.ndarray, lo: float, hi: float) -> bool:
    """Every waypoint within [lo, hi], or no further out than it was (a plan may start below)."""
    z0, z = original[:, 2], revised[:, 2]
    return bool(((z >= np.minimum(lo, z0) - 1e-9) & (z <= np.maximum(hi, z0) + 1e-9)).all())


def _geometric_exhaustive(*args, **kw):
    return dc.resolve_geometric(*args, detector=detect_exhaustive, **kw)


def _continuous_max_speed(*args, **kw):
    return dc.resolve_continuous(*args, dynamics=None, **kw)


@pytest.mark.parametrize("resolver", [_geometric_exhaustive, _continuous_max_speed])
def test_vertical_push_goes_over_the_partner_rather_than_under_the_floor(resolver):
    # the low-priority plan crosses 10 m below the high one: vertically it would be pushed down
    # to 60 - 50 = 10 m; with a 30 m floor it must go over the partner instead (the band's rule,
    # under max_speed only: within PX4's rates a 50 s plan cannot climb 60 m and back)
    tr = crossing_pair(priority=(0, 1), z=(60.0, 70.0))
    free = resolver(tr, DELTA, TAU, direction="vertical")
    assert free.remaining.shape[0] == 0 and free.points[tr.owner == 0, 2].min() < 30.0  # would dive
    res = resolver(tr, DELTA, TAU, direction="vertical", altitude_limits=(30.0, None))
    assert res.remaining.shape[0] == 0, res.unresolved
    assert detect_exhaustive(res.points, tr.owner, DELTA, TAU).shape[0] == 0
    assert in_band(tr.points, res.points, 30.0, np.inf)
    mover = res.moved & (tr.owner == 0)
    assert (res.points[mover, 2] > 70.0).all()  # over the partner
    np.testing.assert_array_equal(res.points[:, :2], tr.points[:, :2])  # still a vertical manoeuvre
    assert_feasible(tr, res.points)


def test_vertical_push_between_floor_and_ceiling_turns_horizontal():
    # a 30-90 m band: neither under (10 m) nor over (120 m) the partner fits, so the move is sideways
    tr = crossing_pair(priority=(0, 1), z=(60.0, 70.0))
    res = dc.resolve_geometric(tr, DELTA, TAU, direction="vertical", detector=detect_exhaustive,
                               altitude_limits=(30.0, 90.0))
    assert res.remaining.shape[0] == 0, res.unresolved
    assert in_band(tr.points, res.points, 30.0, 90.0)
    np.testing.assert_array_equal(res.points[:, 2], tr.points[:, 2])
    assert res.moved[tr.owner == 0].any() and not res.moved[tr.owner == 1].any()


def test_joint_push_keeps_above_the_floor():
    # the mover is below and beside its partner: the joint push points down and sideways
    a = straight((0, 250, 40), (500, 250, 40), 0, 50)
    b = straight((250, 0, 60), (250, 500, 60), 0, 50)
    tr = traffic_of([a, b], [0, 1])
    free = dc.resolve_geometric(tr, DELTA, TAU, detector=detect_exhaustive)
    assert free.points[tr.owner == 0, 2].min() < 35.0
    res = dc.resolve_geometric(tr, DELTA, TAU, detector=detect_exhaustive, altitude_limits=(35.0, None))
    assert res.remaining.shape[0] == 0, res.unresolved
    assert in_band(tr.points, res.points, 35.0, np.inf)
    assert_feasible(tr, res.points)


def test_a_plan_starting_below_the_floor_is_not_pushed_further_down():
    # take-off from the ground (z = 0) under a hovering high-priority drone, 20 m floor
    a = resample(np.array([[0, 0, 0.0, 0], [0, 0, 40.0, 20], [200, 0, 40.0, 40]]), TAU)
    b = resample(np.array([[0, 0, 45.0, 0], [0, 0, 45.0, 40]]), TAU)
    tr = traffic_of([a, b], [0, 1])
    res = dc.resolve_geometric(tr, DELTA, TAU, detector=detect_exhaustive, altitude_limits=(20.0, None))
    assert in_band(tr.points, res.points, 20.0, np.inf)
    assert res.moved.any()


@SETTINGS
@given(scenarios(max_speed=12.0), st.sampled_from(dc.DIRECTIONS), st.floats(20.0, 60.0), st.floats(80.0, 140.0))
def test_altitude_band_property(traffic, direction, lo, hi):
    """Near max_speed (12 m/s for <= 10 m/s cruise) the displacements are tapered over neighbours,
    which must stay in the band too."""
    res = dc.resolve_geometric(traffic, DELTA, TAU, direction=direction, detector=detect_exhaustive,
                               altitude_limits=(lo, hi))
    assert in_band(traffic.points, res.points, lo, hi)
    oracle = detect_exhaustive(res.points, traffic.owner, DELTA, TAU)
    np.testing.assert_array_equal(res.remaining, oracle)  # the report stays honest
    assert_feasible(traffic, res.points)
    np.testing.assert_array_equal(res.points[:, 3], traffic.points[:, 3])


def test_altitude_limits_validated():
    with pytest.raises(ValueError, match="lowest < highest"):
        dc.resolve_geometric(crossing_pair(), DELTA, TAU, altitude_limits=(50.0, 40.0))


def test_the_vectorised_taper_gives_what_the_distance_by_distance_one_gives():
    """The taper over (displaced row, neighbour) pairs (2026-12-25) against the loop it replaced,
    on random plans, widths and displacements, ties included (rounded displacements)."""
    from utm4d.deconfliction.feasibility import _taper_by_distance, taper

    rng = np.random.default_rng(7)
    for trial in range(600):
        lens = rng.integers(1, 30, rng.integers(1, 5))
        plan = np.repeat(np.arange(lens.size), lens)
        disp = np.zeros((plan.size, 3))
        idx = rng.choice(plan.size, size=int(rng.integers(0, plan.size // 3 + 2)) % (plan.size + 1), replace=False)
        vals = rng.normal(size=(idx.size, 3))
        disp[idx] = np.round(vals) if trial % 3 == 0 else vals
        width = rng.integers(0, 12, lens.size)[plan]
        np.testing.assert_array_equal(taper(disp, plan, width), _taper_by_distance(disp, plan, width))


def test_vertical_ramps_within_the_rates():
    """ramp_z: every displaced row reaches its displacement (or more, the same way) from 0 and
    back at the climb / descent rates, fixed rows stay, plans do not leak into each other; where
    an up and a down ask more than the rates allow between them, the up gives way."""
    from utm4d.deconfliction.feasibility import ramp_z

    dz = np.array([0, 0, 0, 50, 0, 0, 0, 0, 0, 0, 0, 0, -30, 0, 0, 0, 0, 20, 0, -20, 0, 0], dtype=float)
    plan = np.repeat([0, 1, 2], [10, 5, 7])
    fixed = np.zeros(22, dtype=bool)
    fixed[[0, 21]] = True
    z = ramp_z(dz, plan, np.full(21, 5.0), 2.4, 1.2, fixed)
    same = plan[1:] == plan[:-1]
    rate = np.diff(z)[same] / 5.0
    assert rate.max() <= 2.4 + 1e-9 and rate.min() >= -1.2 - 1e-9
    assert z[fixed].tolist() == [0.0, 0.0]
    assert z[12] == -30.0 and z[10] == pytest.approx(-18.0) and z[14] == pytest.approx(-6.0)  # down 6 m / 5 s, up 12
    # 50 m up 3 rows after a fixed take-off: as high as 2.4 m/s allows there (36 m), higher after
    assert z[3] == pytest.approx(36.0) and z[4] == pytest.approx(44.0)
    assert z[19] == -20.0 and z[17] < 0.0  # the up (20 m) two rows before the down gives way
    np.testing.assert_array_equal(ramp_z(np.zeros(5), np.zeros(5, dtype=int), np.full(4, 5.0), 2.4, 1.2), 0.0)
    # a plan of ten days raised 50 m at its last row, the next plan 1 s later: nothing leaks
    long = ramp_z(np.array([0.0, 50.0, 0.0, 0.0]), np.array([0, 0, 1, 1]), np.array([864000.0, 1.0, 5.0]), 2.4, 1.2)
    assert long.tolist() == [0.0, 50.0, 0.0, 0.0]
