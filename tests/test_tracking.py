"""Offline tracking: metrics on hand-made logs, the PX4-model goals, the constant-speed baseline,
CSV and plots, the shipped flight plans, and ``utm4d track`` through the real CLI."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from utm4d.monitoring import detect_exhaustive
from utm4d.plans import Traffic, load_plans, position_at, resample
from utm4d.tracking import (FlightLog, format_metrics, metrics, plot_flight, read_log_csv, simulate,
                            write_log_csv)

ROOT = Path(__file__).resolve().parents[1]
PLANS = ROOT / "flightplans"


def plan(name):
    return load_plans([PLANS / f"{name}.yaml"]).plans[0]


def schedule_log(wp, delay=0.0, offset=(0.0, 0.0, 0.0), t_end=None):
    """A drone exactly on the plan's path, ``delay`` s late, shifted by ``offset`` m."""
    t = np.arange(wp[0, 3], (t_end or wp[-1, 3] + 3.0) + 1e-9, 0.05)
    pos = position_at(wp, t - delay) + np.asarray(offset)
    vel = np.gradient(pos, t, axis=0)
    return FlightLog(t, pos, vel, vel.copy())


# ------------------------------------------------------------------------------------------ metrics


def test_metrics_on_schedule_late_and_offset():
    wp = plan("turn_climb").waypoints
    m = metrics(schedule_log(wp), wp)
    assert m["space_error"]["max"] < 1e-9
    assert m["time_error"]["max"] < 1e-6
    for a in m["arrivals"][:-1]:
        assert a["error"] == pytest.approx(0.0, abs=1e-6)
    # the last arrival is counted 5 cm short of the final waypoint: 0.05 m / 2.7 m/s early
    assert m["finish_time"] == pytest.approx(wp[-1, 3] - 0.05 / 2.7, abs=0.01)  # 20 Hz samples
    # 1 s late and 0.25 m to the side (level plan): time error -1 s once moving, space 0.25 m
    wp = plan("single").waypoints
    m = metrics(schedule_log(wp, delay=1.0, offset=(0, 0.25, 0)), wp)
    assert m["space_error"]["mean"] == pytest.approx(0.25, abs=1e-6)
    assert m["time_error"]["max"] == pytest.approx(1.0, abs=1e-6)
    assert m["time_error"]["mean"] == pytest.approx(1.0 - 0.5 / wp[-1, 3], abs=0.01)
    for a in m["arrivals"][1:-1]:
        assert a["error"] == pytest.approx(1.0, abs=1e-6)
    text = format_metrics(m)
    assert "Space Error (m)" in text and "Time Error (s)" in text and "finish time" in text


def test_metrics_never_arrives():
    wp = plan("single").waypoints
    log = schedule_log(wp, t_end=20.0)  # the flight stops half-way
    m = metrics(log, wp)
    assert m["finish_time"] is None
    assert m["arrivals"][-1]["error"] is None
    assert "not reached" in format_metrics(m)


# --------------------------------------------------------------------------- PX4-calibrated goals


def test_carrot_meets_table1_time_error_on_px4_model():
    p = plan("single")
    m = metrics(simulate(p.waypoints, p.max_speed, "carrot"), p.waypoints)
    assert m["time_error"]["mean"] <= 0.196  # the paper's Table 1
    assert m["time_error"]["max"] <= 1.047
    assert abs(m["finish_time"] - 37.5) < 0.3


def test_trajectory_beats_carrot_in_space_and_time():
    """As on real PX4 SITL (README: 0.06-0.08 m / 0.04 s against the carrot's 0.14 m / 0.145 s on
    this plan), the default follower is nearer the plan and on time; the model is noisier than
    SITL for it (about 1.2-1.6x its space error)."""
    p = plan("single")
    tr = metrics(simulate(p.waypoints, p.max_speed, "trajectory"), p.waypoints)
    ca = metrics(simulate(p.waypoints, p.max_speed, "carrot"), p.waypoints)
    assert tr["space_error"]["mean"] < ca["space_error"]["mean"]
    assert tr["time_error"]["mean"] <= 0.5 * ca["time_error"]["mean"]
    assert tr["max_speed_flown"] <= p.max_speed
    assert abs(tr["finish_time"] - 37.5) < 0.5


@pytest.mark.parametrize("vehicle,drag", [("ideal", None), ("px4", 0.2)])
def test_feedforward_is_stable_on_faster_vehicles(vehicle, drag):
    """The lag compensation must not make a vehicle faster than modelled oscillate."""
    from dataclasses import replace

    from utm4d.vehicle_model import PX4Params

    p = plan("turn_climb")
    par = replace(PX4Params(), SIH_KDV=drag) if drag is not None else None
    m = metrics(simulate(p.waypoints, p.max_speed, "feedforward", vehicle=vehicle, params=par), p.waypoints)
    assert m["time_error_after_catch_up"]["mean"] < 0.08
    assert m["space_error"]["mean"] < 0.3  # an oscillating follower: 0.6 m and more
    # it brakes for the lag it expects, so an instant vehicle creeps onto the final waypoint
    assert abs(m["finish_time"] - p.waypoints[-1, 3]) < 1.5


def test_identified_response_matches_the_predictive_model():
    """The predictive follower's PX4 model is what a FOPDT fit of the model's step gives."""
    from utm4d.follower import RESPONSE_MODELS, identify_response
    from utm4d.vehicle_model import step_response

    fits = [identify_response(*step_response("x", a, 2.5), a, t_max=1.5) for a in (1.0, 2.0, 4.0)]
    th, tau, g = fits[1]
    px4 = RESPONSE_MODELS[0]
    assert px4.name == "px4"
    # the prediction horizon is the dead time of the larger steps a catch-up commands
    dead = [f[0] for f in fits]
    assert 0.3 <= th <= 0.45 and min(dead) - 0.02 <= px4.dead_time[0] <= max(dead) + 0.02, fits
    assert 0.75 <= g <= 0.9 and abs(px4.gain[0] - g) < 0.1
    assert 0.3 <= tau <= 0.6 <= px4.tau[0]  # the law's tau is deliberately slower (robustness)
    thz, tauz, gz = identify_response(*step_response("z", 1.0, 2.0), 1.0, t_max=1.5)
    assert abs(px4.dead_time[1] - thz) < 0.05 and abs(px4.tau[1] - tauz) < 0.05


def test_trajectory_on_the_model_and_its_flying_start():
    """The default follower on the model: the errors of the straight plan, and its flying start:
    it passes the first waypoint at t0 at the scheduled speed (not from rest)."""
    p = plan("single")
    log = simulate(p.waypoints, p.max_speed, "trajectory")
    m = metrics(log, p.waypoints)
    assert m["space_error"]["mean"] <= 0.12 and m["time_error"]["mean"] <= 0.06, m
    assert np.linalg.norm(log.vel[0]) == pytest.approx(100 / 37.5, abs=0.6)
    assert np.linalg.norm(log.pos[0] - p.waypoints[0, :3]) < 0.5
    assert m["time_error_after_catch_up"]["mean"] <= 0.06


def test_predictive_is_stable_on_an_instant_vehicle():
    """The internal lag model must not make an instant vehicle oscillate: it is detected and gets
    its own gains."""
    p = plan("turn_climb")
    log = simulate(p.waypoints, p.max_speed, "predictive", vehicle="ideal")
    m = metrics(log, p.waypoints)
    assert m["time_error_after_catch_up"]["mean"] < 0.05
    assert m["space_error"]["mean"] < 0.1  # an oscillating follower: 0.4 m and more
    assert abs(m["finish_time"] - p.waypoints[-1, 3]) < 0.5
    # no sustained oscillation of the command on the level first leg (x east, 5-15 s)
    leg = (log.t > 5.0) & (log.t < 15.0)
    assert np.ptp(log.cmd[leg, 0]) < 2.5 and np.std(log.cmd[leg, 1]) < 0.5


@pytest.mark.parametrize("name,seed", [("mixed_speed", 0), ("turn_climb", 3)])
def test_predictive_is_stable_on_the_low_drag_variant(name, seed):
    """SIH_KDV 0.2 (lightly damped, 2-9 % overshoot): no limit cycle on the slow legs (an unbounded
    correction gave a 0.2-0.4 s along-track time error or 0.5 m of space error here)."""
    from dataclasses import replace

    from utm4d.vehicle_model import PX4Params

    p = plan(name)
    par = replace(PX4Params(), SIH_KDV=0.2)
    log = simulate(p.waypoints, p.max_speed, "predictive", params=par, seed=seed)
    m = metrics(log, p.waypoints)
    # unbounded (before): mixed_speed seed 0 time 0.23 s; turn_climb seed 3 space 0.54 / 3.2 m
    # the predictive follower was tuned on the model before its refit to real PX4 (2026-12-15);
    # no longer the default, it keeps a bounded error here (a limit cycle: 0.5 m and 3 m max)
    # (0.109 s on mixed_speed seed 0 since the model's refit of issue 12c)
    assert m["time_error_after_catch_up"]["mean"] < 0.12
    assert m["space_error"]["mean"] < 0.3
    assert m["space_error"]["max"] < 1.0


@pytest.mark.parametrize("name,wind,noise", [("turn_climb", 3.0, 0.0), ("uav2", 0.0, 0.3),
                                              ("single", 3.0, 0.3)])
def test_predictive_under_wind_and_gnss_noise(name, wind, noise):
    """Wind pushes it sideways while it catches up, GNSS noise shakes the observer: it must keep
    moving along and keep the schedule (a cross-track correction that took the whole speed cap
    once stalled it 3 m off the track, never arriving)."""
    p = plan(name)
    pr = metrics(simulate(p.waypoints, p.max_speed, "predictive", wind_mps=wind, noise_m=noise),
                 p.waypoints)
    ff = metrics(simulate(p.waypoints, p.max_speed, "feedforward", wind_mps=wind, noise_m=noise),
                 p.waypoints)
    assert pr["finish_time"] is not None and abs(pr["finish_time"] - p.waypoints[-1, 3]) < 0.3
    # as near the path as feedforward within 5 cm (the stall: 3 m off; since issue 12c's model refit
    # predictive is 0.006 m behind it on two of these, on real PX4 it is 2x worse than feedforward)
    assert pr["space_error"]["mean"] < ff["space_error"]["mean"] + 0.05
    assert pr["time_error"]["mean"] < ff["time_error"]["mean"] + 0.1


def test_predictive_switches_to_the_instant_model_only_on_an_instant_vehicle():
    from utm4d.follower import make_follower
    from utm4d.vehicle_model import VehicleModel

    p = plan("single")
    for ideal, expected in ((False, "px4"), (True, "ideal")):
        f = make_follower("predictive", p.waypoints, p.max_speed)
        m = VehicleModel(position=tuple(p.waypoints[0, :3]), seed=1, ideal=ideal)
        seen = set()
        for k in range(200):  # 10 s at 20 Hz
            v = f.command(k * 0.05, m.measured_position(), m.measured_velocity())
            m.step(0.05, velocity_sp=v)
            if k >= 40:
                seen.add(f.model)
        assert seen == {expected}


def test_constant_speed_accumulates_time_error_on_mixed_speeds_carrot_does_not():
    p = plan("mixed_speed")
    ca = metrics(simulate(p.waypoints, p.max_speed, "carrot"), p.waypoints)
    co = metrics(simulate(p.waypoints, p.max_speed, "constant"), p.waypoints)
    err_ca = np.array([a["error"] for a in ca["arrivals"][1:]])
    err_co = np.array([a["error"] for a in co["arrivals"][1:]])
    assert np.abs(err_ca).max() < 0.5  # PX4 SITL's carrot flights: within 0.25 s; the model's seeds 0-3: 0.1-0.5 s at the corner
    # mean speed 2.11 m/s: early at the end of the slow 1.5 m/s segment (t = 20 s; 2-5 s on the model)
    assert err_co[0] < -1.5
    # then late after the fast 3.5 m/s one and still late at the end
    assert err_co[1] > err_co[0] + 5.0 and err_co[-1] > 1.0
    assert co["time_error"]["mean"] > 5 * ca["time_error"]["mean"]


def test_ideal_vehicle_tracks_almost_perfectly():
    p = plan("turn_climb")
    m = metrics(simulate(p.waypoints, p.max_speed, "carrot", vehicle="ideal"), p.waypoints)
    assert m["space_error"]["mean"] < 0.03  # only the corner, cut by the 1.5 m look-ahead
    px4 = metrics(simulate(p.waypoints, p.max_speed, "carrot"), p.waypoints)
    assert px4["space_error"]["mean"] > 3 * m["space_error"]["mean"]  # the lag is what costs


def test_wind_and_noise_are_seeded_and_hurt():
    p = plan("single")
    a = simulate(p.waypoints, p.max_speed, "carrot", wind_mps=3.0, noise_m=0.3, seed=5)
    b = simulate(p.waypoints, p.max_speed, "carrot", wind_mps=3.0, noise_m=0.3, seed=5)
    np.testing.assert_array_equal(a.pos, b.pos)
    calm = metrics(simulate(p.waypoints, p.max_speed, "carrot", seed=5), p.waypoints)
    rough = metrics(a, p.waypoints)
    assert rough["space_error"]["mean"] > 2 * calm["space_error"]["mean"]


def test_plan_swap_in_simulation_follows_the_revision():
    p = plan("uav0")
    rev = p.waypoints.copy()
    rev[2, :3] = [40, 9, 10]  # the resolved plan of the shipped scenario
    log = simulate(p.waypoints, p.max_speed, "carrot", swap=(5.0, rev))
    m = metrics(log, rev)
    k = np.argmin(np.abs(log.t - 15.0))
    assert log.pos[k, 1] > 8.0  # it went round uav1
    assert m["space_error"]["mean"] < 0.3
    assert abs(m["finish_time"] - 37.5) < 0.5


# ------------------------------------------------------------------------------------- CSV, plots


def test_csv_log_round_trip_and_rate(tmp_path):
    p = plan("single")
    log = simulate(p.waypoints, p.max_speed, "carrot", rate_hz=4.0, settle=1.0)  # slow follower
    path = tmp_path / "sub" / "flight.csv"
    write_log_csv(log, path)
    assert path.read_text().splitlines()[0] == "t,x,y,z,vx,vy,vz,cmd_vx,cmd_vy,cmd_vz"
    back = read_log_csv(path)
    np.testing.assert_allclose(back.pos, log.pos, atol=1e-4)
    assert np.diff(back.t).max() <= 0.1 + 1e-6  # at least 10 Hz whatever the follower rate
    assert back.t[0] == 0.0
    assert list(tmp_path.joinpath("sub").iterdir()) == [path]  # no temporary left behind


def test_plot_flight_writes_four_pngs(tmp_path):
    wp = plan("turn_climb").waypoints
    files = plot_flight(schedule_log(wp, delay=0.5), wp, tmp_path, prefix="tc")
    assert len(files) == 4
    for f in files:
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f.stat().st_size > 5000


# ------------------------------------------------------------------------------------ shipped plans


def test_shipped_plans_load_and_match_the_paper():
    for name in ("single", "uav0", "uav1", "uav2", "turn_climb", "mixed_speed"):
        p = plan(name)
        assert p.max_speed == 4.0
    for name in ("single", "uav0", "uav1"):
        wp = plan(name).waypoints
        assert np.linalg.norm(np.diff(wp[:, :3], axis=0), axis=1).sum() == pytest.approx(100.0)
        assert wp[-1, 3] == 37.5
    wp2 = plan("uav2").waypoints
    assert wp2[-1, 3] == 45.0  # 7.5 s more, at the same 2.667 m/s
    speeds = np.linalg.norm(np.diff(wp2[:, :3], axis=0), axis=1) / np.diff(wp2[:, 3])
    np.testing.assert_allclose(speeds, 100 / 37.5)
    assert len({plan(n).origin.model_dump_json() for n in ("uav0", "uav1", "uav2")}) == 1
    mixed = plan("mixed_speed").waypoints
    sp = np.linalg.norm(np.diff(mixed[:, :3], axis=0), axis=1) / np.diff(mixed[:, 3])
    assert len(set(np.round(sp, 3))) == 3


def test_shipped_uav_geometry():
    """The three in-flight drones (delta 10 m, tau 5 s), as described in the files' headers."""
    delta, tau = 10.0, 5.0
    u0, u1, u2 = plan("uav0"), plan("uav1"), plan("uav2")
    tr = Traffic.from_plans([u0, u1, u2], tau=tau)
    pairs = detect_exhaustive(tr.points, tr.owner, delta, tau)
    assert len(pairs) == 1
    i, j = pairs[0]
    assert {tr.ids[tr.owner[i]], tr.ids[tr.owner[j]]} == {"uav0", "uav1"}
    assert tr.points[i, 3] == tr.points[j, 3] == 15.0
    # uav0 (priority 0) pushed aside to delta from uav1 at t = 15 s
    assert u1.priority > u0.priority
    rev = resample(u0.waypoints, tau)  # what `utm4d resolve --delta 10 --tau 5` writes
    k = int(np.flatnonzero(rev[:, 3] == 15.0)[0])
    np.testing.assert_allclose(rev[k, :3], [40, 0, 10])
    rev[k, :3] = [40, 9.001, 10]
    res = u0.with_waypoints(rev)
    tr = Traffic.from_plans([res, u1, u2], tau=tau)
    assert len(detect_exhaustive(tr.points, tr.owner, delta, tau)) == 0
    # uav0 passes (80, 0) at 30 s, uav2 at 37.5 s
    np.testing.assert_allclose(position_at(res.waypoints, 30.0), [80, 0, 10])
    np.testing.assert_allclose(position_at(u2.waypoints, 37.5), [80, 0, 10])
    # running late: a 4 s delay of the resolved uav0 meets uav2 below delta
    late = res.with_waypoints(res.waypoints + [0, 0, 0, 4.0])
    tr = Traffic.from_plans([late, u2], tau=tau)
    assert len(detect_exhaustive(tr.points, tr.owner, delta, tau)) > 0
    # and flown: constant 2.667 m/s (Fig. 16) goes below delta, the 4D followers do not
    for fol, kw, below in (("constant", {"cruise_speed": 100 / 37.5}, True), ("carrot", {}, False),
                           ("feedforward", {}, False)):
        log = simulate(res.waypoints, res.max_speed, fol, **kw)
        d = np.linalg.norm(log.pos - position_at(u2.waypoints, log.t), axis=1)
        assert (d.min() < delta) == below, (fol, d.min())


# ------------------------------------------------------------------------------------------- CLI


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "utm4d.cli", "track", *map(str, args)],
                          capture_output=True, text=True, timeout=120, cwd=cwd or ROOT)


def test_cli_track_json_log_and_plot(tmp_path):
    csv = tmp_path / "log.csv"
    r = run_cli(PLANS / "turn_climb.yaml", "--follower", "carrot", "--json", "--log", csv,
                "--plot", tmp_path / "png", "--wind", "1", "--seed", "3")
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert m["plan"] == "turn_climb" and m["follower"] == "carrot" and m["wind_mps"] == 1.0
    assert set(m["space_error"]) == {"min", "mean", "max", "std", "var"}
    assert 0 < m["space_error"]["mean"] < 0.5 and m["time_error"]["max"] < 1.047
    assert [a["index"] for a in m["arrivals"]] == [0, 1, 2, 3]
    assert abs(m["finish_time"] - 37.638) < 0.5
    assert read_log_csv(csv).t.shape[0] > 700
    assert len(list((tmp_path / "png").glob("turn_climb_*.png"))) == 4


def test_cli_track_text_default_follower():
    from utm4d.follower import DEFAULT_FOLLOWER

    r = run_cli(PLANS / "single.yaml", "--vehicle", "ideal")
    assert r.returncode == 0, r.stderr
    assert f"follower {DEFAULT_FOLLOWER}" in r.stdout
    assert "Time Error (s)" in r.stdout and "finish time" in r.stdout


def test_cli_track_bad_input_exit_2_nothing_written(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("id: fast\nmax_speed: 2\nwaypoints:\n  - [0, 0, 10, 0]\n  - [100, 0, 10, 10]\n")
    csv = tmp_path / "out.csv"
    r = run_cli(bad, "--log", csv)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "bad.yaml" in lines[0] and "plan fast" in lines[0] and "waypoints[1]" in lines[0]
    assert not csv.exists()
    r = run_cli(PLANS / "single.yaml", "--lookahead", "-1")
    assert r.returncode == 2 and "--lookahead" in r.stderr
    r = run_cli(PLANS / "single.yaml", "--follower", "pid")
    assert r.returncode == 2


def test_catch_up_floor_bounds_the_time_error_from_rest():
    """Starting from rest at t0 costs time error that no follower with setpoints capped at max
    speed can avoid on the PX4 model (and almost none on an instant vehicle): the carrot pays it;
    the default follower, whose setpoints may exceed max speed by its overdrive while the drone
    is slower, beats that floor and sits above the one of its own setpoint limit."""
    from utm4d.follower import DEFAULT_OVERDRIVE as od
    from utm4d.tracking import catch_up_floor, metrics, simulate

    plan = load_plans([ROOT / "flightplans" / "single.yaml"]).plans[0]
    px4 = catch_up_floor(plan.waypoints, plan.max_speed, seed=0)
    ideal = catch_up_floor(plan.waypoints, plan.max_speed, seed=0, vehicle="ideal")
    fast = catch_up_floor(plan.waypoints, plan.max_speed, seed=0, command_speed=(1 + od) * plan.max_speed)
    assert 3.0 < px4["catch_up_time"] < 10.0 and 0.03 < px4["time_error_mean_floor"] < 0.15
    assert ideal["time_error_mean_floor"] < 0.2 * px4["time_error_mean_floor"]
    assert fast["time_error_mean_floor"] < 0.7 * px4["time_error_mean_floor"]
    m = metrics(simulate(plan.waypoints, plan.max_speed, seed=0), plan.waypoints)
    assert fast["time_error_mean_floor"] <= m["time_error"]["mean"] < px4["time_error_mean_floor"]
    carrot = metrics(simulate(plan.waypoints, plan.max_speed, "carrot", seed=0), plan.waypoints)
    assert carrot["time_error"]["mean"] >= 0.9 * px4["time_error_mean_floor"]


def test_the_models_prediction_of_a_px4_cell_is_the_mean_over_seeds():
    """sitl/px4_flights.py --report and sitl/model_table.py predict PX4's mean over flights by the
    mean over the model's seeds (not their median: the per-seed figures can be skewed), each seed
    one simulated flight with its own noise."""
    from utm4d.tracking import predicted_figures, seed_figures

    wp = np.array([[0.0, 0.0, 10.0, 0.0], [30.0, 0.0, 10.0, 10.0], [30.0, 20.0, 12.0, 17.0]])
    per_seed = seed_figures(wp, 4.0, "carrot", seeds=(0, 1, 2))
    assert per_seed.shape == (3, 2)
    one = metrics(simulate(wp, 4.0, "carrot", seed=1), wp)
    assert tuple(per_seed[1]) == (one["space_error"]["mean"], one["time_error"]["mean"])
    assert len({tuple(r) for r in per_seed}) == 3  # the seeds differ
    assert predicted_figures(wp, 4.0, "carrot", seeds=(0, 1, 2)) == pytest.approx(tuple(per_seed.mean(axis=0)))
