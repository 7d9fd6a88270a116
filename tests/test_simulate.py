"""``utm4d simulate`` (issue 27): a traffic flown in fast time, the flown losses from the true
tracks, per policy; perturbations; what it writes; bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from utm4d.simulation.losses import Tracks, flown_losses
from utm4d.simulation.run import Perturbations, airframe, fly

ROOT = Path(__file__).resolve().parents[1]

HEAD_ON = """params: {delta: 20.0, tau: 5.0}
plans:
  - {id: east, priority: 1, max_speed: 8.0, waypoints: [[0, 0, 30, 0], [300, 0, 30, 60]]}
  - {id: west, priority: 0, max_speed: 8.0, waypoints: [[300, 0, 30, 0], [0, 0, 30, 60]]}
  - {id: far, priority: 0, max_speed: 6.0, waypoints: [[0, 500, 40, 10], [200, 500, 40, 60]]}
"""


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "utm4d.cli", "simulate", *map(str, args)], capture_output=True,
                          text=True, cwd=ROOT, timeout=300)


def test_flown_losses_are_the_exact_closest_approach_of_the_tracks():
    """Two tracks crossing 3 m apart at t = 5 s, sampled at 2 Hz: one event, 3 m, and the time
    inside 10 m is the chord's (both at 4 m/s, closing at 4 sqrt 2 m/s)."""
    t = np.arange(0.0, 10.01, 0.5)
    a = np.column_stack([4.0 * (t - 5.0), np.zeros_like(t), np.full_like(t, 30.0)])
    b = np.column_stack([np.zeros_like(t), 4.0 * (t - 5.0), np.full_like(t, 33.0)])
    tr = Tracks(t, np.stack([a, b], axis=1).astype(np.float32), np.ones((t.shape[0], 2), bool), ["a", "b"])
    lo = flown_losses(tr, 10.0)
    assert lo.a.tolist() == [0] and lo.b.tolist() == [1]
    assert lo.distance[0] == pytest.approx(3.0, abs=1e-4)
    half = np.sqrt(10.0 ** 2 - 3.0 ** 2) / (4.0 * np.sqrt(2.0))
    assert lo.t_end[0] - lo.t_start[0] == pytest.approx(2 * half, abs=1e-3)
    # a drone on the ground (not in the air) is in nobody's way
    tr.air[:, 1] = False
    assert flown_losses(tr, 10.0).a.size == 0


def test_fly_two_head_on_drones_lose_separation_and_resolved_they_do_not(tmp_path):
    """The real CLI on a real traffic file: as filed, the head-on pair meets (a flown loss well
    inside delta); resolved before take-off, none. The track file recomputes the same losses."""
    f = tmp_path / "traffic.yaml"
    f.write_text(HEAD_ON)
    r = run_cli(f, "--json", "--out", tmp_path / "out")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    by = {p["policy"]: p for p in doc["policies"]}
    filed, resolved = by["filed"]["losses"], by["resolved"]["losses"]
    assert filed["pairs"] == 1 and filed["events"] == 1 and filed["min_distance_m"] < 5.0
    assert resolved["events"] == 0 and resolved["pairs"] == 0
    assert by["filed"]["deviation_m"]["max"] < 3.0  # flown as filed: on the plan
    assert by["filed"]["speed_vs_real_time"] > 1.0
    assert json.loads((tmp_path / "out" / "simulate.json").read_text()) == doc
    z = np.load(tmp_path / "out" / "tracks_filed.npz")
    tr = Tracks(z["t"], z["pos"], z["air"], list(z["ids"]))
    again = flown_losses(tr, 20.0).summary()
    assert again["events"] == filed["events"] and again["min_distance_m"] == pytest.approx(filed["min_distance_m"])
    assert list(z["ids"]) == ["east", "west", "far"]


def test_takeoff_delays_make_drones_late_and_seeded():
    plans = [np.array([[0.0, 0.0, 30.0, 0.0], [200.0, 0.0, 30.0, 50.0]]),
             np.array([[0.0, 100.0, 30.0, 0.0], [200.0, 100.0, 30.0, 50.0]])]
    calm = fly(plans, np.array([8.0, 8.0]), ["a", "b"], 20.0)
    late = fly(plans, np.array([8.0, 8.0]), ["a", "b"], 20.0, perturbations=Perturbations(takeoff_delay=10.0, seed=3))
    again = fly(plans, np.array([8.0, 8.0]), ["a", "b"], 20.0, perturbations=Perturbations(takeoff_delay=10.0, seed=3))
    first = lambda f: np.array([f.tracks.t[np.flatnonzero(f.tracks.air[:, i])[0]] for i in range(2)])  # noqa: E731
    assert (first(late) > first(calm) + 0.5).all()
    np.testing.assert_array_equal(late.tracks.pos, again.tracks.pos)  # seeded: the same flight
    assert calm.losses.a.size == 0 and late.losses.a.size == 0  # 100 m apart all along


def test_a_fast_drone_gets_an_airframe_that_flies_its_max_speed():
    """PX4's SIH quadrotor tops out at 9.8 m/s: an 18 m/s drone is set up with less drag and a
    higher MPC_XY_VEL_MAX, and flies its plan on time."""
    assert airframe(5.0).SIH_KDV == 1.0
    fast = airframe(18.0)
    assert fast.SIH_KDV < 0.5 and fast.MPC_XY_VEL_MAX >= 18.0 * 1.2
    plan = np.array([[0.0, 0.0, 50.0, 0.0], [1800.0, 0.0, 50.0, 120.0]])  # 15 m/s
    f = fly([plan], np.array([18.0]), ["fast"], 50.0)
    assert f.deviation[0] < 5.0 and f.delay[0] < 2.0


@pytest.mark.parametrize("args,needle", [(("--spread", "1.5"), "--spread"), (("--sample", "50"), "--sample"),
                                         (("--wind", "-1"), "--wind"), (("--policy", "ghost"), "--policy")])
def test_bad_options_get_one_line_and_exit_2(tmp_path, args, needle):
    f = tmp_path / "traffic.yaml"
    f.write_text(HEAD_ON)
    r = run_cli(f, *args)
    assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) <= 2, r.stderr


def test_a_bad_traffic_file_names_the_field(tmp_path):
    f = tmp_path / "traffic.yaml"
    f.write_text(HEAD_ON.replace("max_speed: 6.0", "max_speed: -6.0"))
    r = run_cli(f)
    assert r.returncode == 2 and "far" in r.stderr and "max_speed" in r.stderr, r.stderr
    assert not (tmp_path / "out").exists()


def test_losses_are_marked_in_plan_only_where_both_drones_fly_their_plans():
    from utm4d.simulation.losses import FlownLosses

    lo = FlownLosses(np.array([0, 0, 1]), np.array([1, 2, 2]), np.array([-5.0, 50.0, 95.0]),
                     np.array([-1.0, 60.0, 99.0]), np.array([10.0, 20.0, 30.0]), 1.0, 50.0)
    lo.mark_in_plan(np.array([0.0, 0.0, 10.0]), np.array([100.0, 90.0, 100.0]))
    # before both plans started; during both; after drone 1's plan ended (its settling)
    assert lo.in_plan.tolist() == [False, True, False]
    s = lo.summary()
    assert s["in_plan"] == {"pairs": 1, "events": 1, "per_flight_hour": 1.0, "min_distance_m": 20.0}
    assert s["outside_plans"]["events"] == 2 and s["outside_plans"]["min_distance_m"] == 10.0


def test_simulate_refuses_link_faults_that_make_no_sense(tmp_path, capsys):
    from utm4d.cli import main

    traffic = tmp_path / "t.yaml"
    assert main(["generate", "mixed", "4", "--seed", "1", "-o", str(traffic)]) == 0
    capsys.readouterr()
    for opt, value in (("--telemetry-loss", "1.5"), ("--ignore-revisions", "2"), ("--latency", "11")):
        assert main(["simulate", str(traffic), "--policy", "hub", opt, value]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and opt in err[0], err


def test_the_simulate_battery_has_a_speed_and_a_safety_part_on_its_own_seeds():
    from utm4d.bench import make_config
    from utm4d.bench.simulate import table_rows

    cfg = make_config("simulate", quick=True)
    assert cfg.seed == 31  # not the seeds the hub policy was looked into with (11, 21)
    speed = [(p["policy"], p["n_uavs"]) for p in cfg.points if p["part"] == "speed"]
    safety = [(p["density_multiple"], p["policy"]) for p in cfg.points if p["part"] == "safety"]
    assert ("filed", 100) in speed and ("hub", 100) in speed
    assert {pol for _, pol in safety} == {"filed", "resolved", "hub", "resolved+hub"}
    assert {m for m, _ in safety} == {1.0, 16.0}
    fake = {"points": [dict(p, summary={}) for p in cfg.points]}
    rows = table_rows(fake)  # a point without figures prints dashes, not a crash
    assert any("resolved+hub" in r for r in rows) and any("hub" in r and "-" in r for r in rows)
