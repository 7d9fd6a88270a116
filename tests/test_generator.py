"""Generator: dense reference curve timing and geometry; the windowed closest-point search."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from utm4d.generator import CurveTracker, densify

# non-integer segment lengths (10.37 m, 7.21 m, ...), a turn, a climb, different speeds
WP = np.array([
    [0.0, 0.0, 10.0, 0.0],
    [10.37, 0.0, 10.0, 5.0],
    [10.37, 7.21, 13.0, 8.0],
    [3.0, 12.0, 13.0, 15.5],
])


def piece_speeds(c):
    ds = np.diff(c.s)
    dt = np.diff(c.time)
    return ds / dt


@pytest.mark.parametrize("smooth", [False, True])
def test_passes_through_every_waypoint_last_point_exact(smooth):
    c = densify(WP, spacing=0.1, smooth=smooth)
    np.testing.assert_allclose(c.points[c.waypoint_index], WP[:, :3], atol=1e-12)
    np.testing.assert_allclose(c.time[c.waypoint_index], WP[:, 3], atol=1e-12)
    assert np.array_equal(c.points[-1], WP[-1, :3])  # exactly, not one step short
    assert c.time[-1] == WP[-1, 3]
    assert c.waypoint_index[-1] == c.points.shape[0] - 1


@pytest.mark.parametrize("smooth", [False, True])
def test_scheduled_speed_constant_inside_each_segment(smooth):
    c = densify(WP, spacing=0.1, smooth=smooth)
    v = piece_speeds(c)
    seg = c.segment[:-1]
    for k in range(WP.shape[0] - 1):
        vk = v[seg == k]
        assert vk.size > 10
        np.testing.assert_allclose(vk, vk[0], rtol=1e-9)
        # the segment's curve length divided by its duration
        i0, i1 = c.waypoint_index[k], c.waypoint_index[k + 1]
        assert vk[0] == pytest.approx((c.s[i1] - c.s[i0]) / (WP[k + 1, 3] - WP[k, 3]), rel=1e-9)
    if not smooth:  # linear: the straight segment length
        L = np.linalg.norm(np.diff(WP[:, :3], axis=0), axis=1)
        np.testing.assert_allclose(np.diff(c.waypoint_s), L, rtol=1e-12)


def test_spacing_and_arc_length_consistent():
    c = densify(WP, spacing=0.1)
    d = np.linalg.norm(np.diff(c.points, axis=0), axis=1)
    assert d.max() <= 0.1 + 1e-12
    np.testing.assert_allclose(np.diff(c.s), d, atol=1e-12)
    # non-integer length: 10.37 m -> 104 pieces of 0.0997 m, ending on the waypoint
    assert c.waypoint_index[1] == 104


def test_smooth_is_c1_at_interior_waypoints_and_near_the_polyline():
    c = densify(WP, spacing=0.05, smooth=True)
    for k in (1, 2):
        i = c.waypoint_index[k]
        before = c.points[i] - c.points[i - 1]
        after = c.points[i + 1] - c.points[i]
        cos = before @ after / np.linalg.norm(before) / np.linalg.norm(after)
        assert cos > 0.99  # no corner
    lin = densify(WP, spacing=0.05)
    assert c.length > lin.length - 1e-9  # a curve through the same points is not shorter


def test_hover_segment():
    wp = np.array([[0, 0, 5, 0], [10, 0, 5, 5], [10, 0, 5, 9], [20, 0, 5, 14.0]])
    c = densify(wp)
    assert c.length == pytest.approx(20.0)
    # on the hover point the scheduled time follows the clock inside [5, 9]
    assert c.scheduled_time(10.0, 7.0) == pytest.approx(7.0)
    assert c.scheduled_time(10.0, 12.0) == pytest.approx(9.0)
    assert c.scheduled_time(5.0, 0.0) == pytest.approx(2.5)
    np.testing.assert_allclose(c.position_at_time(7.0), [10, 0, 5])


def test_bad_input():
    with pytest.raises(ValueError):
        densify(WP[:1])
    with pytest.raises(ValueError):
        densify(WP, spacing=0)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(0, 30), st.floats(0.5, 20)),
                min_size=2, max_size=6), st.booleans())
def test_property_monotone_and_through_waypoints(rows, smooth):
    a = np.array(rows)
    wp = np.column_stack([a[:, :3], np.cumsum(a[:, 3])])
    c = densify(wp, spacing=0.5, smooth=smooth)
    assert np.all(np.diff(c.s) >= 0)
    assert np.all(np.diff(c.time) >= -1e-9)
    np.testing.assert_allclose(c.points[c.waypoint_index], wp[:, :3], atol=1e-9)
    np.testing.assert_allclose(c.time[c.waypoint_index], wp[:, 3], atol=1e-9)


# ---------------------------------------------------------------------------------- closest point


def figure_loop():
    """A path that crosses itself at (20, 0): east 40 m, a loop back north/west, then south through
    the first leg's middle and on."""
    return np.array([
        [0, 0, 10, 0], [40, 0, 10, 15], [40, 20, 10, 22], [20, 20, 10, 30], [20, -20, 10, 45],
    ], dtype=float)


def test_windowed_search_follows_a_self_crossing_path():
    wp = figure_loop()
    c = densify(wp)
    tr = CurveTracker(c, window=1.5)
    tr.anchor(wp[0, :3])
    # drive a point along the curve (slightly off it, 0.3 m up) in 0.2 m steps
    s_true = np.arange(0, c.length, 0.2)
    got = np.array([tr.update(c.position_at_s(s) + [0, 0, 0.3]) for s in s_true])
    np.testing.assert_allclose(got, s_true, atol=1e-6)
    assert np.all(np.diff(got) >= -1e-9)  # monotone
    # the crossing point (20, 0) lies on the first leg (s = 20) and the last one (s = 100):
    # a global nearest-point search is ambiguous there, the windowed one is not
    s_first, s_last = 20.0, 40 + 20 + 20 + 20
    np.testing.assert_allclose(c.position_at_s(s_first), c.position_at_s(s_last), atol=1e-9)
    tr2 = CurveTracker(c, window=1.5)
    tr2.anchor(wp[0, :3])
    for s in np.arange(0, 19.0, 0.2):
        tr2.update(c.position_at_s(s))
    assert tr2.update(np.array([20.0, 0.0, 10.0])) == pytest.approx(s_first, abs=1e-6)
    tr3 = CurveTracker(c, window=1.5, s_start=90.0)
    for s in np.arange(90.0, 99.0, 0.2):
        tr3.update(c.position_at_s(s))
    assert tr3.update(np.array([20.0, 0.0, 10.0])) == pytest.approx(s_last, abs=1e-6)


def test_windowed_search_never_jumps_to_a_nearby_return_leg():
    # out 30 m and back 2 m to the side: near the turn the return leg is 2 m away
    wp = np.array([[0, 0, 10, 0], [30, 0, 10, 10], [30, 2, 10, 11], [0, 2, 10, 21]], float)
    c = densify(wp)
    tr = CurveTracker(c, window=1.5)
    tr.anchor(wp[0, :3])
    # the drone drifts 1.2 m towards the return leg while on the way out
    for x in np.arange(0, 25, 0.15):
        s = tr.update(np.array([x, 1.2, 10.0]))
        assert s == pytest.approx(x, abs=1e-6)  # still on the outbound leg (a global search: return leg)


def test_window_slides_for_a_fast_drone_and_projection_is_exact():
    c = densify(np.array([[0, 0, 0, 0], [100, 0, 0, 25.0]]))
    tr = CurveTracker(c, window=1.0)
    tr.anchor(np.zeros(3))
    assert tr.update(np.array([6.0, 0.0, 0.0])) == pytest.approx(6.0)  # 6 m in one step
    s = tr.update(np.array([6.03, 0.4, 0.0]))  # between dense points: projected, not snapped
    assert s == pytest.approx(6.03, abs=1e-9)
    assert tr.distance == pytest.approx(0.4, abs=1e-9)
