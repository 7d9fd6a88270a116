"""The batch flight core (issue 27, item 2): one follower law and one vehicle model for one drone
or thousands. A drone flown among others flies as it does alone; one drone through the batch
core is what ``utm4d track`` flies."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from utm4d.follower import make_follower
from utm4d.follower_batch import TrajectoryBatch
from utm4d.plans import load_plans
from utm4d.simulation.flights import FlightBatch
from utm4d.tracking import read_log_csv, simulate
from utm4d.vehicle_batch import VehicleBatch
from utm4d.vehicle_model import PX4Params, VehicleModel, quiet

ROOT = Path(__file__).resolve().parents[1]
PLANS = ROOT / "flightplans"


def plan(name):
    return load_plans([PLANS / f"{name}.yaml"]).plans[0]


def calm(**kw) -> PX4Params:
    """PX4's defaults without the random terms (and no gusts): a deterministic vehicle."""
    return replace(quiet(PX4Params()), GUST_INTENSITY=0.0, **kw)


def test_a_batch_of_vehicles_is_each_vehicle_alone():
    """Four vehicles with different PX4 parameters, wind and commands, stepped as one batch, are
    the four stepped alone (no drone's state leaks into another's row)."""
    params = [calm(), calm(DEAD_TIME_XY=0.15, MPC_XY_P=1.3), calm(MPC_Z_VEL_MAX_UP=2.0, EST_DELAY_XY=0.1),
              calm(MPC_TILTMAX_AIR=30.0, SIH_KDV=0.6)]
    start = np.array([[0.0, 0.0, 10.0], [50.0, 0.0, 20.0], [0.0, 50.0, 0.0], [-30.0, 5.0, 15.0]])
    wind = np.array([0.0, 3.0, 0.0, 5.0])
    batch = VehicleBatch(start, params, wind_mps=wind, wind_dir_deg=[0.0, 90.0, 0.0, 200.0], seed=1)
    alone = [VehicleModel(p, position=tuple(s), wind_mps=w, wind_dir_deg=d, seed=1)
             for p, s, w, d in zip(params, start, wind, [0.0, 90.0, 0.0, 200.0])]
    for k in range(600):  # 30 s at 20 Hz: velocity steps, a trajectory setpoint, a climb from the ground
        t = 0.05 * k
        v = np.array([[3.0 * np.sin(t / 4), 1.0, 0.0], [-2.0, 4.0, 0.5 * np.cos(t)], [0.0, 0.0, 1.5 if t < 10 else -1.0],
                      [4.0, 0.0, 0.0]])
        p = np.full((4, 3), np.nan)
        p[3] = [-30.0 + 4.0 * t, 5.0, 15.0]
        batch.step(0.05, velocity_sp=v, position_sp=p, offboard=True)
        for i, m in enumerate(alone):
            m.step(0.05, velocity_sp=v[i], position_sp=None if i < 3 else p[i], offboard=True)
    got = np.array([m.position for m in alone])
    np.testing.assert_allclose(batch.position, got, atol=1e-9)
    assert np.ptp(batch.position[:, 0]) > 50  # they did fly apart


def test_the_batch_law_for_many_drones_is_the_follower_of_each():
    """The trajectory follower's law for three drones at once commands each as its own follower
    does (the one-drone class is the batch core with one row)."""
    plans = [plan(n).waypoints for n in ("single", "turn_climb", "mixed_speed")]
    law = TrajectoryBatch(plans, np.array([5.0, 4.0, 4.0]))
    solo = [make_follower("trajectory", w, s) for w, s in zip(plans, (5.0, 4.0, 4.0))]
    rng = np.random.default_rng(0)
    for k in range(400):
        t = -3.0 + 0.05 * k
        pos = np.array([w[0, :3] for w in plans]) + rng.normal(0, 0.5, (3, 3)) + [0.1 * k, 0.0, 0.0]
        vel = rng.normal(0, 1.0, (3, 3))
        v, p, a = law.command(t, pos, vel)
        for i, f in enumerate(solo):
            np.testing.assert_allclose(v[i], f.command(t, pos[i], vel[i]), atol=1e-9)
            np.testing.assert_allclose(p[i], f.position_setpoint, atol=1e-9)
            np.testing.assert_allclose(a[i], f.acceleration_setpoint, atol=1e-9)


def test_drones_flown_together_fly_as_they_do_alone():
    """Three plans starting at different times flown in one batch (a deterministic vehicle): each
    drone's log is its log flown alone, sample for sample."""
    plans = [plan("single").waypoints, plan("turn_climb").waypoints.copy(), plan("mixed_speed").waypoints.copy()]
    plans[1][:, 3] += 7.0  # later starts: the others wait, parked, until theirs
    plans[2][:, 3] += 12.35
    plans[2][:, 0] += 200.0
    first = FlightBatch(plans, [5.0, 4.0, 4.0], params=calm())
    # each drone holds its start from the batch's first tick (so that its vehicle's clock starts
    # where its solo flight's does: one clock for a batch, and ties of a dead time with a substep
    # go by that clock's rounding)
    holds = (first.k_fly - first.k_hold.min()) * first.period
    together = FlightBatch(plans, [5.0, 4.0, 4.0], params=calm(), hold=holds, log=True)
    together.run()
    assert together.finished
    for i, w in enumerate(plans):
        alone = FlightBatch([w], [together.max_speed[i]], params=calm(), hold=holds[i], log=True)
        alone.run()
        a, b = together.logs[i].arrays(), alone.logs[0].arrays()
        assert a[0].shape == b[0].shape and a[0][0] >= w[0, 3] - 1e-9
        for x, y in zip(a, b):
            np.testing.assert_allclose(x, y, atol=1e-9)
    # and they flew their plans
    ends = np.array([lg.pos[-1] for lg in together.logs])
    np.testing.assert_allclose(ends, [w[-1, :3] for w in plans], atol=0.5)


def test_one_drone_through_the_batch_core_is_utm4d_track(tmp_path):
    """``utm4d track`` (the CLI a user runs, noise and wind on) writes the log the batch core flies
    for that one drone."""
    p = plan("turn_climb")
    csv = tmp_path / "log.csv"
    r = subprocess.run([sys.executable, "-m", "utm4d.cli", "track", str(PLANS / "turn_climb.yaml"), "--log", str(csv),
                        "--wind", "3", "--noise", "0.2", "--seed", "7"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    fb = FlightBatch([p.waypoints], [p.max_speed], wind_mps=3.0, noise_m=0.2, seed=7, log=True)
    fb.run()
    t, pos, vel, cmd = fb.logs[0].arrays()
    got = read_log_csv(csv)
    assert got.t.shape == t.shape
    for x, y in ((got.t, t), (got.pos, pos), (got.vel, vel), (got.cmd, cmd)):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-4)  # (the CSV's 4 decimals)
    # and what tracking.simulate (utm4d track's core) returns is that log exactly
    log = simulate(p.waypoints, p.max_speed, wind_mps=3.0, noise_m=0.2, seed=7)
    np.testing.assert_array_equal(log.pos, pos)


def test_a_late_start_is_caught_up_on_the_plan_clock():
    """A drone that starts 3 s late flies its plan's clock: it is late at first, then on
    schedule (the follower catches up within the plan's max speed)."""
    p = plan("single")
    fb = FlightBatch([p.waypoints], [p.max_speed], start_delay=3.0, params=calm(), log=True)
    fb.run()
    t, pos, _, _ = fb.logs[0].arrays()
    assert t[0] >= p.waypoints[0, 3] + 3.0 - 0.05
    np.testing.assert_allclose(pos[-1], p.waypoints[-1, :3], atol=0.5)


@pytest.mark.parametrize("bad", [dict(vehicle="plane"), dict(rate_hz=0.0), dict(lookahead=-1.0)])
def test_bad_flight_options_are_refused(bad):
    with pytest.raises(ValueError):
        FlightBatch([plan("single").waypoints], [5.0], **bad)
