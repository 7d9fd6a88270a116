"""Followers: the carrot speed law, caps, end behaviour, plan swaps, the factory."""

import math

import numpy as np
import pytest

from utm4d.follower import (DEFAULT_FOLLOWER, FOLLOWERS, CarrotFollower, Follower, cap_velocity,
                            make_follower)
from utm4d.plans import resample
from utm4d.tracking import simulate

STRAIGHT = np.array([[0, 0, 10, 0], [100, 0, 10, 37.5]], dtype=float)  # 2.667 m/s
V_SCHED = 100 / 37.5


def carrot(**kw):
    return CarrotFollower(STRAIGHT, 4.0, 1.5, **kw)


def test_speed_law_on_schedule_ahead_behind_capped():
    # on schedule: at x = 2.667 t the carrot 1.5 m ahead is due 1.5 / 2.667 s later -> cruise speed
    f = carrot()
    v = f.command(10.0, np.array([V_SCHED * 10, 0, 10]), np.zeros(3))
    assert np.linalg.norm(v) == pytest.approx(V_SCHED, rel=1e-6)
    np.testing.assert_allclose(v / np.linalg.norm(v), [1, 0, 0], atol=1e-9)
    assert f.time_error == pytest.approx(0.0, abs=1e-9)
    # ahead of schedule by 0.3 s -> slower: 1.5 m in 1.5 / 2.667 + 0.3 s
    f = carrot()
    v = f.command(10.0, np.array([V_SCHED * 10.3, 0, 10]), np.zeros(3))
    assert f.time_error == pytest.approx(0.3, abs=1e-9)
    assert np.linalg.norm(v) == pytest.approx(1.5 / (1.5 / V_SCHED + 0.3), rel=1e-6)
    assert np.linalg.norm(v) < V_SCHED
    # behind by 0.1 s -> faster than the schedule, below the cap
    f = carrot()
    v = f.command(10.0, np.array([V_SCHED * 9.9, 0, 10]), np.zeros(3))
    assert f.time_error == pytest.approx(-0.1, abs=1e-9)
    assert V_SCHED < np.linalg.norm(v) < 4.0
    assert np.linalg.norm(v) == pytest.approx(1.5 / (1.5 / V_SCHED - 0.1), rel=1e-6)
    # far behind: the carrot's time has passed -> max speed; a little behind but needing > max: cap
    for x in (V_SCHED * 5, V_SCHED * 9.6):
        f = carrot()
        v = f.command(10.0, np.array([x, 0, 10]), np.zeros(3))
        assert np.linalg.norm(v) == pytest.approx(4.0, rel=1e-9)


def test_command_points_at_the_carrot_when_off_the_path():
    f = carrot()
    v = f.command(10.0, np.array([V_SCHED * 10, 1.0, 10]), np.zeros(3))
    assert f.space_error == pytest.approx(1.0, abs=1e-9)
    d = np.array([1.5, -1.0, 0.0])
    np.testing.assert_allclose(v / np.linalg.norm(v), d / np.linalg.norm(d), atol=1e-9)


def test_cap_velocity_keeps_direction_and_vertical_limits():
    v = cap_velocity(np.array([3.0, 0.0, 4.0]), 4.0, 5.0, 1.5)
    assert np.linalg.norm(v) == pytest.approx(4.0)
    np.testing.assert_allclose(v / np.linalg.norm(v), [0.6, 0, 0.8])
    v = cap_velocity(np.array([3.0, 0.0, 4.0]), 4.0, 3.0, 1.5)  # then the climb limit
    np.testing.assert_allclose(v, [2.25, 0, 3.0])
    v = cap_velocity(np.array([1.0, 0.0, -3.0]), 4.0, 3.0, 1.5)
    assert v[2] == pytest.approx(-1.5)
    assert v[0] == pytest.approx(0.5)
    v = np.array([1.0, 2.0, 0.5])
    assert np.array_equal(cap_velocity(v, 4.0, 3.0, 1.5), v)


@pytest.mark.parametrize("name", FOLLOWERS)
def test_converges_onto_the_final_waypoint_and_holds(name):
    log = simulate(STRAIGHT, 4.0, name, vehicle="ideal", settle=8.0)
    end = log.t >= 37.5 + 6.0
    assert end.any()
    d = np.linalg.norm(log.pos[end] - STRAIGHT[-1, :3], axis=1)
    # trajectory: on an instant vehicle its 0.1 s lead (PX4's latency) puts it ahead in flight, which
    # its integral learns and then unwinds over seconds once holding
    assert d.max() < (0.15 if name == "trajectory" else 0.05)
    assert d[-1] < 0.06 and d[-1] <= d[0]
    assert np.linalg.norm(log.cmd[-1]) < 0.05


@pytest.mark.parametrize("name", FOLLOWERS)
def test_factory_and_protocol(name):
    f = make_follower(name, STRAIGHT, 4.0)
    assert isinstance(f, Follower)
    v = f.command(0.0, STRAIGHT[0, :3], np.zeros(3))
    assert v.shape == (3,) and np.all(np.isfinite(v))
    # from rest the predictive follower's setpoint may exceed max speed by its overdrive
    limit = 4.0 * (1.0 + getattr(f, "overdrive", 0.0))
    assert 0 < np.linalg.norm(v) <= limit + 1e-9
    assert f.closest_index == 0 and f.s == pytest.approx(0.0)


def test_factory_rejects_unknown_and_bad_values():
    assert DEFAULT_FOLLOWER in FOLLOWERS
    with pytest.raises(ValueError, match="unknown follower"):
        make_follower("pid", STRAIGHT, 4.0)
    with pytest.raises(ValueError):
        make_follower("carrot", STRAIGHT, 4.0, lookahead=0)
    with pytest.raises(ValueError):
        make_follower("carrot", STRAIGHT, 0.0)


def test_follower_options_by_name():
    from utm4d.follower import parse_follower_options

    assert parse_follower_options("trajectory", ["drag=0.5", "k_pos=2"]) == {"drag": 0.5, "k_pos": 2.0}
    assert parse_follower_options("carrot", None) == {}
    assert make_follower("trajectory", STRAIGHT, 4.0, **parse_follower_options("trajectory", ["lead=0.2"])).lead == 0.2
    with pytest.raises(ValueError, match="trajectory has no option 'pos_gain'"):  # a pair, not a number
        parse_follower_options("trajectory", ["pos_gain=1"])


def _drift_fit(f, d, t_end, t_step=None, d_after=None):
    """Feed ``f`` a vehicle exactly on its smoothed reference whose velocity *estimate* is off by
    ``d`` (ENU m/s; from ``t_step`` on ``d_after``): returns times and the fitted drift."""
    ts, fits = [], []
    t = -f.prestart
    while t < t_end:
        p, v, _ = f.reference(t)
        dd = d if t_step is None or t < t_step else d_after
        f.command(t, p, v + dd)
        ts.append(t)
        fits.append(f._drift.copy())
        t += 0.05
    return np.array(ts), np.array(fits)


def test_trajectory_drift_fit_follows_a_change_within_half_a_second():
    """The drift estimate (v - dp/dt, what PX4's velocity loop adds to the position's motion) is
    fitted over 0.5 s: a step of the drift is in the estimate 0.5 s later (a 2 s fit, the default
    until issue 12c, had a quarter of it)."""
    f = make_follower("trajectory", STRAIGHT, 4.0)
    t, fit = _drift_fit(f, np.zeros(3), 12.0, t_step=10.0, d_after=np.array([0.0, 0.2, -0.1]))
    k = np.searchsorted(t, 10.55)
    assert fit[k] == pytest.approx([0.0, 0.2, -0.1], abs=0.02)
    assert np.abs(fit[t < 9.95]).max() < 0.01  # (the smoothed reference's own slight inconsistency)


def test_trajectory_drift_fit_runs_through_corners_and_a_paused_fit_holds():
    """The fit runs in corners by default (the drift is what it is there too); with ``drift_gate``
    it pauses while the reference accelerates and holds its estimate (until issue 12c a pause of
    more than 0.5 s was taken for a link loss and reset it to 0 at every corner)."""
    corner = np.array([[0, 0, 10, 0], [30, 0, 10, 10], [30, 30, 10, 20]], dtype=float)  # 90 deg at 10 s
    d = np.array([0.15, -0.1, 0.05])
    for gate, tol in ((math.inf, 0.02), (0.5, 0.04)):  # (the reset: 0.15; the rectangle rule: 0.07)
        f = make_follower("trajectory", corner, 4.0, drift_gate=gate)
        t, fit = _drift_fit(f, d, 20.0)
        err = np.abs(fit[t >= 0.0] - d).max()
        assert err < tol, (gate, err)


def _fly_and_swap(name, new_wp, t_swap=15.0):
    """Fly STRAIGHT with the PX4 model until t_swap, then command once with the old and once with a
    copy swapped to ``new_wp``, from the same state."""
    import copy

    from utm4d.vehicle_model import VehicleModel

    f = make_follower(name, STRAIGHT, 4.0)
    m = VehicleModel(position=tuple(STRAIGHT[0, :3]), seed=3)
    t = 0.0
    while t < t_swap - 1e-9:
        v = f.command(t, m.measured_position(), m.measured_velocity())
        m.step(0.05, velocity_sp=v)
        t += 0.05
    g = copy.deepcopy(f)
    p, vel = m.measured_position(), m.measured_velocity()
    before = f.command(t, p, vel)
    g.set_plan(new_wp)
    after = g.command(t, p, vel)
    return f, g, before, after


@pytest.mark.parametrize("name", FOLLOWERS)
def test_plan_swap_to_the_same_path_is_seamless(name):
    # the same plan resampled to tau = 5 s (what the hub sends back): nothing should change
    f, g, before, after = _fly_and_swap(name, resample(STRAIGHT, 5.0))
    assert g.s == pytest.approx(f.s, abs=1e-6)  # re-anchored near the drone, not at the start
    assert g.time_error == pytest.approx(f.time_error, abs=1e-6)
    assert np.linalg.norm(after - before) < 0.05


def test_plan_swap_to_a_revision_only_changes_what_the_schedule_needs():
    # revision: the waypoint due at t = 20 s pushed 10 m aside; the drone is at ~40 m at t = 15 s
    rev = resample(STRAIGHT, 5.0)
    k = int(np.argmin(np.abs(rev[:, 3] - 20.0)))
    rev[k, 1] += 10.0
    for name in FOLLOWERS:
        f, g, before, after = _fly_and_swap(name, rev)
        assert abs(g.s - f.s) < 0.5
        if g.s > 39.0:  # at the changed leg (constant is ~2.5 s late, still on the unchanged part)
            assert after[1] > 0.3  # it turns towards the pushed waypoint (37 deg off the old track)
        if name in ("feedforward", "predictive", "trajectory"):
            # reacts to the cross-track error of the position predicted ahead (1.2 m here); has
            # internal state (integral / observer / drift estimate), so not identical to a fresh
            # follower
            assert np.linalg.norm(after - before) < 4.0
            continue
        # exactly what a follower started on the revision from this state commands
        fresh = make_follower(name, rev, 4.0)
        np.testing.assert_allclose(after, fresh.command(15.0, g._last_position, np.zeros(3)), atol=1e-9)
        # the new leg needs 3.33 m/s at 37 deg: a change of ~2 m/s, not more
        assert np.linalg.norm(after - before) < 2.5
    # a revision that comes back near the old path later must not make the drone jump there
    loop = np.array([[0, 0, 10, 0], [60, 0, 10, 22.5], [60, 5, 10, 24.4], [0, 5, 10, 46.9]])
    f, g, before, after = _fly_and_swap("carrot", loop)
    assert abs(g.s - f.s) < 0.5
    assert np.linalg.norm(after - before) < 0.3


@pytest.mark.parametrize("plan_name", ["single", "turn_climb", "mixed_speed"])
@pytest.mark.parametrize("noise", [0.0, 0.1])
def test_predictive_overdrive_keeps_the_flown_speed_within_max_speed(plan_name, noise):
    """The setpoint may exceed max_speed (PX4's velocity loop under drag creeps up to it), the
    drone itself may not: on the PX4 model, flown speed <= max_speed (1 % for the model's
    turbulence), setpoints <= (1 + overdrive) max_speed and above max_speed only while the drone
    is slower; without the overdrive the catch-up from rest costs more time error."""
    from pathlib import Path

    from utm4d.plans import load_plans
    from utm4d.tracking import metrics

    p = load_plans([Path(__file__).resolve().parents[1] / "flightplans" / f"{plan_name}.yaml"]).plans[0]
    log = simulate(p.waypoints, p.max_speed, "predictive", noise_m=noise, seed=0)
    speed = np.linalg.norm(log.vel, axis=1)
    cmd = np.linalg.norm(log.cmd, axis=1)
    assert speed.max() <= 1.01 * p.max_speed, speed.max()
    assert cmd.max() <= 1.25 * p.max_speed + 1e-9
    over = cmd > p.max_speed + 1e-9
    assert over.any() and speed[over].max() < p.max_speed
    plain = simulate(p.waypoints, p.max_speed, "predictive", noise_m=noise, seed=0, overdrive=0.0)
    assert np.linalg.norm(plain.cmd, axis=1).max() <= p.max_speed + 1e-9
    assert metrics(log, p.waypoints)["time_error"]["mean"] < metrics(plain, p.waypoints)["time_error"]["mean"]


def test_predictive_observer_survives_a_link_loss():
    """A 3 s link loss mid-plan: PX4 keeps the last setpoint for COM_OF_LOSS_T (1 s), then holds
    position; no commands reach it and the follower is not called. Afterwards the follower must not
    have read the hold as a velocity bias (it saturated at 1.5 m/s per axis before the observer
    restarted on gaps), and it must catch up with the schedule."""
    from pathlib import Path

    from utm4d.plans import load_plans
    from utm4d.vehicle_model import VehicleModel

    plan = load_plans([Path(__file__).resolve().parents[1] / "flightplans" / "single.yaml"]).plans[0]
    wp = plan.waypoints
    f = make_follower("predictive", wp, plan.max_speed, None, rate_hz=20.0)
    model = VehicleModel(None, position=tuple(wp[0, :3]), seed=0)
    loss, dt = (12.0, 15.0), 0.05
    t, cmd, hold = 0.0, np.zeros(3), None
    before = after = None
    errors = []
    while t < wp[-1, 3] + 2.0:
        if loss[0] <= t < loss[1]:
            if t - loss[0] < 1.0:  # COM_OF_LOSS_T
                sp = {"velocity_sp": cmd}
            else:
                hold = model.position.copy() if hold is None else hold
                sp = {"position_sp": hold}
        else:
            cmd = np.asarray(f.command(t, model.measured_position(), model.measured_velocity()), float)
            sp = {"velocity_sp": cmd}
            if before is None and t >= loss[0] - 0.1:
                before = f.bias
            if after is None and t >= loss[1] + 0.2:
                after = f.bias
            if loss[1] < t <= wp[-1, 3]:
                errors.append((t, f.time_error))
        model.step(dt, **sp)
        t += dt
    assert np.abs(after).max() < 1.2 and np.linalg.norm(after - before) < 0.5, (before, after)  # (saturation: 1.5)
    e = np.array(errors)
    assert e[:, 1].min() < -1.5  # the loss did put it behind schedule
    back = e[np.argmax(np.abs(e[:, 1]) < 0.1), 0]
    assert back - loss[1] < 8.0 and np.abs(e[e[:, 0] > back + 1.0, 1]).max() < 0.3


def test_trajectory_follower_clips_a_saturated_descent_alone():
    """A reference descending faster than the descent limit (or pushed past it by the drift term):
    the vertical part is clipped alone, the horizontal feed-forward kept (scaling the whole vector
    slowed a PX4 SITL drone along a revised descent to 1.4-1.8 of 2.4 m/s, 2026-12-24)."""
    from utm4d.follower import TrajectoryFollower

    wp = np.array([[0.0, 0.0, 20.0, 0.0], [20.0, 0.0, 0.0, 10.0]])  # 2 m/s east, 2 m/s down
    f = TrajectoryFollower(wp, 5.0, drift_window=0.0, k_int=0.0, start_acc=0.0)
    p = np.array([10.0, 0.0, 10.0])
    v = f.command(5.0, p, np.array([2.0, 0.0, -1.5]))
    assert v[2] == pytest.approx(-f.max_down)
    assert v[0] == pytest.approx(2.0, abs=1e-6)
    # 1 m above the plan as well: the horizontal correction is not shortened with the vertical one
    f2 = TrajectoryFollower(wp, 5.0, drift_window=0.0, k_int=0.0, start_acc=0.0)
    f2.command(4.95, p - np.array([0.1, 0.0, -0.1]), np.array([2.0, 0.0, -1.5]))
    f2.command(5.0, p + np.array([-1.0, 0.0, 1.0]), np.array([2.0, 0.0, -1.5]))
    assert f2.position_setpoint[0] - (p[0] - 1.0) > 1.5  # toward the plan 1 m ahead (and its lead)
