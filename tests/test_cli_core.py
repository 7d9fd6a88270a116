"""`utm4d detect` / `utm4d resolve` on real files: bad input (one line, exit 2, nothing written) and round trips."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from utm4d.cli import main
from utm4d.monitoring import detect_exhaustive
from utm4d.plans import Traffic, load_plans

ROOT = Path(__file__).resolve().parents[1]
CROSSING = ROOT / "flightplans" / "scenario_crossing.yaml"


def write_crossing(tmp_path, max_speed, east, north):
    """A scenario file (delta 50 m, tau 5 s): ``east`` (priority 1) and ``north`` (priority 0),
    each given as its [[x, y, z, t], ...] waypoints."""
    doc = {
        "params": {"delta": 50.0, "tau": 5.0},
        "plans": [
            {"id": "east", "priority": 1, "max_speed": max_speed, "waypoints": east},
            {"id": "north", "priority": 0, "max_speed": max_speed, "waypoints": north},
        ],
    }
    f = tmp_path / "s.yaml"
    f.write_text(yaml.safe_dump(doc))
    return f

GOOD = """id: {id}
priority: 0
max_speed: 20.0
waypoints:
  - [0, 0, 50, 0]
  - [100, 0, 50, 10]
  - [200, 0, 50, 20]
"""

# (name, file text, expected fragments of the one-line error besides the file name)
BAD = [
    ("one_waypoint", "id: u1\nmax_speed: 5\nwaypoints:\n  - [0, 0, 10, 0]\n", ["plan u1", "waypoints", "at least 2"]),
    (
        "time_not_increasing",
        "id: u1\nmax_speed: 5\nwaypoints:\n  - [0, 0, 10, 0]\n  - [5, 0, 10, 5]\n  - [6, 0, 10, 5]\n",
        ["plan u1", "waypoints[2].t", "not after"],
    ),
    (
        "position_nan",
        "id: u1\nmax_speed: 5\nwaypoints:\n  - {x: 0, y: 0, z: 10, t: 0}\n  - {x: 1, y: .nan, z: 10, t: 5}\n",
        ["plan u1", "waypoints[1].y", "not finite"],
    ),
    (
        "time_inf",
        "id: u1\nmax_speed: 5\nwaypoints:\n  - [0, 0, 10, 0]\n  - [1, 0, 10, .inf]\n",
        ["plan u1", "waypoints[1].t", "not finite"],
    ),
    (
        "waypoint_unknown_key",
        "id: u1\nmax_speed: 5\nwaypoints:\n  - {x: 0, y: 0, z: 10, t: 0}\n  - {x: 1, y: 0, z: 10, t: 5, w: 1}\n",
        ["plan u1", "waypoints[1]", "unknown key 'w'"],
    ),
    (
        "plan_unknown_key",
        "id: u1\nmax_speed: 5\nspeed: 3\nwaypoints:\n  - [0, 0, 10, 0]\n  - [1, 0, 10, 5]\n",
        ["plan u1", "speed", "unknown key"],
    ),
    (
        "too_fast",
        "id: u1\nmax_speed: 5\nwaypoints:\n  - [0, 0, 10, 0]\n  - [10, 0, 10, 5]\n  - [100, 0, 10, 10]\n",
        ["plan u1", "waypoints[2]", "max_speed 5"],
    ),
    (
        "not_a_number",
        "id: u1\nmax_speed: 5\nwaypoints:\n  - {x: abc, y: 0, z: 10, t: 0}\n  - {x: 1, y: 0, z: 10, t: 5}\n",
        ["plan u1", "waypoints[0].x", "not a number"],
    ),
    (
        "scenario_second_plan_short_waypoint",
        "plans:\n  - id: ok\n    max_speed: 5\n    waypoints: [[0, 0, 10, 0], [1, 0, 10, 5]]\n"
        "  - id: u1\n    max_speed: 5\n    waypoints: [[0, 0, 10, 0], [1, 0, 10]]\n",
        ["plan u1", "waypoints[1]", "expected [x, y, z, t]"],
    ),
    ("missing_max_speed", "id: u1\nwaypoints:\n  - [0, 0, 10, 0]\n  - [1, 0, 10, 5]\n", ["plan u1", "max_speed", "missing"]),
]


def run(argv, capsys):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def commands(paths, out_dir):
    return {
        "detect": ["detect", *paths, "--json"],
        "resolve": ["resolve", *paths, "-o", out_dir, "--json"],
    }


@pytest.mark.parametrize("command", ["detect", "resolve"])
@pytest.mark.parametrize("name,text,fragments", BAD, ids=[b[0] for b in BAD])
def test_bad_input_one_line_exit_2_nothing_written(tmp_path, capsys, command, name, text, fragments):
    good = tmp_path / "good.yaml"
    good.write_text(GOOD.format(id="good"))
    bad = tmp_path / f"{name}.yaml"
    bad.write_text(text)
    out_dir = tmp_path / "out"
    rc, out, err = run(commands([good, bad], out_dir)[command], capsys)
    assert rc == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert str(bad) in lines[0]
    for f in fragments:
        assert f in lines[0], (f, lines[0])
    assert not out_dir.exists()


@pytest.mark.parametrize("command", ["detect", "resolve"])
def test_duplicate_ids_across_files(tmp_path, capsys, command):
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text(GOOD.format(id="u1"))
    b.write_text(GOOD.format(id="u1"))
    out_dir = tmp_path / "out"
    rc, out, err = run(commands([a, b], out_dir)[command], capsys)
    assert rc == 2 and out == ""
    (line,) = err.strip().splitlines()
    assert str(b) in line and "plan u1" in line and "id" in line and "duplicate" in line and str(a) in line
    assert not out_dir.exists()


def test_bad_input_leaves_an_existing_out_dir_untouched(tmp_path, capsys):
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    (out_dir / "good.yaml").write_text("old\n")
    good = tmp_path / "good.yaml"
    good.write_text(GOOD.format(id="good"))
    bad = tmp_path / "bad.yaml"
    bad.write_text(BAD[1][1])
    rc, _, _ = run(["resolve", good, bad, "-o", out_dir], capsys)
    assert rc == 2
    assert sorted(p.name for p in out_dir.iterdir()) == ["good.yaml"]
    assert (out_dir / "good.yaml").read_text() == "old\n"


@pytest.mark.parametrize(
    "extra,fragment",
    [
        (["--cell", "10"], "safety distance"),
        (["--cell", "60"], "tau*v_max"),  # 5 s * 20 m/s = 100 m
        (["--cell", "1,2"], "--cell"),
        (["--delta", "-5"], "--delta"),
        (["--max-iterations", "-1"], "--max-iterations"),
        (["--method", "timeshift", "--mode", "continuous"], "waypoint-rule baseline"),
        (["--clearance", "-1"], "--clearance"),
    ],
)
def test_bad_options_exit_2(tmp_path, capsys, extra, fragment):
    out_dir = tmp_path / "out"
    rc, out, err = run(["resolve", CROSSING, "-o", out_dir, *extra], capsys)
    assert rc == 2 and out == ""
    (line,) = err.strip().splitlines()
    assert fragment in line
    assert not out_dir.exists()


def test_out_dir_is_a_file(tmp_path, capsys):
    f = tmp_path / "out"
    f.write_text("x")
    rc, _, err = run(["resolve", CROSSING, "-o", f], capsys)
    assert rc == 2 and "not a directory" in err and f.read_text() == "x"


def test_resolve_keeps_pushes_within_px4_unless_told_not_to(tmp_path, capsys):
    """The default keeps every written plan within PX4's climb / descent rates, acceleration and
    jerk (checked afterwards by utm4d.kinematics on the files); --dynamics max-speed is the
    paper's rule, which here asks for climbs and descents PX4 does not fly."""
    from utm4d.kinematics import traffic_over_limits

    sc = load_plans([CROSSING])
    before = Traffic.from_plans(sc.plans, 5.0)
    got = {}
    for dyn in ("px4", "max-speed"):
        out_dir = tmp_path / dyn
        rc, out, _ = run(["resolve", CROSSING, "-o", out_dir, "--json", "--dynamics", dyn], capsys)
        summary = json.loads(out)
        assert rc == 0 and summary["flown_losses"] == 0 and summary["dynamics"] == dyn
        after = Traffic.from_plans(load_plans([out_dir]).plans, 5.0)
        fast, dyn_over = traffic_over_limits(after.points, after.offsets, after.max_speed, reference=before.points)
        assert int(dyn_over.sum()) == summary["plans_over_dynamic_limits"] and not fast.any()
        got[dyn] = summary["plans_over_dynamic_limits"]
    assert got["px4"] == 0 < got["max-speed"], got


# ----------------------------------------------------------------------------------------------
# Round trips


@pytest.mark.parametrize("method,mode", [("geometric", "waypoint"), ("timeshift", "waypoint"), ("geometric", "continuous")])
def test_resolve_shipped_scenario_round_trips(tmp_path, capsys, method, mode):
    sc = load_plans([CROSSING])
    out_dir = tmp_path / "out"
    before = Traffic.from_plans(sc.plans, 5.0)
    assert detect_exhaustive(before.points, before.owner, 50.0, 5.0).shape[0] > 0  # real conflicts
    rc, out, err = run(["resolve", CROSSING, "-o", out_dir, "--json", "--method", method, "--mode", mode], capsys)
    summary = json.loads(out)
    assert list(summary) == [
        "mode", "method", "iterations", "initial_conflicts", "remaining_conflicts", "flown_losses",
        "closest_approach", "mean_deviation", "delayed_plans", "mean_delay", "max_delay", "seconds", "unresolved",
        "plans_over_max_speed", "plans_over_dynamic_limits", "dynamics",
    ] + (["held_plans", "max_hold", "mean_hold", "pads", "stages", "budget_s", "budget_exhausted"]
         if mode == "continuous" else [])
    assert summary["remaining_conflicts"] == 0 and summary["unresolved"] == [] and summary["iterations"] >= 1
    assert summary["plans_over_max_speed"] == 0
    if mode == "continuous":  # the default holds its pushes to PX4's limits; the paper's rule does not
        assert summary["plans_over_dynamic_limits"] == 0 and summary["dynamics"] == "px4"
    else:
        assert summary["dynamics"] == "max-speed"
    assert summary["mean_deviation"] > 0 and summary["seconds"] >= 0 and summary["mode"] == mode
    assert sorted(p.name for p in out_dir.iterdir()) == sorted(f"{p.id}.yaml" for p in sc.plans)
    # the written plans load and keep their attributes; the flown paths are checked whatever the mode
    rc_flown, out, err = run(["detect", "--json", out_dir], capsys)  # the default: the flown paths
    flown = json.loads(out)["conflicts"]
    assert summary["flown_losses"] == len(flown)
    if mode == "continuous":
        assert rc == 0 and flown == [] and summary["closest_approach"] >= 50.0
    else:  # the paper's rule clears the samples, not the flown paths: reported, exit 1
        assert rc == 1 and len(flown) > 0 and summary["closest_approach"] < 50.0
        rc, out, err = run(["detect", "--mode", "exhaustive", "--json", "--delta", "50", "--tau", "5", out_dir], capsys)
        assert rc == 0 and json.loads(out)["conflicts"] == []
    revised = {p.id: p for p in load_plans([out_dir]).plans}
    for p in sc.plans:
        r = revised[p.id]
        assert (r.priority, r.max_speed, r.origin, r.start) == (p.priority, p.max_speed, p.origin, p.start)
        if method == "geometric" and summary["delayed_plans"] == 0:  # resampled to tau, arrival times kept
            np.testing.assert_allclose(r.times, before.plan_points(sc.plans.index(p))[:, 3], atol=1e-6)
        else:
            assert r.times[0] >= p.times[0] - 1e-9 and r.times[-1] >= p.times[-1] - 1e-9


def test_resolve_keeps_the_higher_priority_plan_and_readable_summary(tmp_path, capsys):
    out_dir = tmp_path / "out"
    rc, out, _ = run(["resolve", CROSSING, "-o", out_dir], capsys)
    assert rc == 0
    assert "6 losses of separation of the flown paths" in out
    assert "flown paths after: 0 losses of separation" in out and "mean deviation" in out
    sc = load_plans([CROSSING])
    top = max(sc.plans, key=lambda p: p.priority)
    written = load_plans([out_dir / f"{top.id}.yaml"]).plans[0]
    expect = Traffic.from_plans([top], 5.0).points
    np.testing.assert_allclose(written.waypoints, expect, atol=1e-6)


def test_resolve_reports_what_it_cannot_fix_exit_1(tmp_path, capsys):
    # a slow drone (2 m/s) taking off 20 m from where a higher-priority one hovers for 10 min: it
    # cannot dodge 50 m in time, and no delay of its start up to 3 x 60 s helps
    doc = {
        "params": {"delta": 50.0, "tau": 5.0},
        "plans": [
            {"id": "slow", "priority": 0, "max_speed": 2.0, "waypoints": [[0, 0, 50, 0], [20, 0, 50, 10]]},
            {"id": "hover", "priority": 1, "max_speed": 5.0, "waypoints": [[20, 0, 50, 0], [20, 0, 50, 600]]},
        ],
    }
    f = tmp_path / "s.yaml"
    f.write_text(yaml.safe_dump(doc))
    out_dir = tmp_path / "out"
    rc, out, _ = run(["resolve", f, "-o", out_dir, "--json"], capsys)
    assert rc == 1
    summary = json.loads(out)
    assert summary["remaining_conflicts"] > 0
    [u] = summary["unresolved"]
    assert (u["plan"], u["other"]) == ("slow", "hover") and "boxed in by higher-priority hover" in u["reason"]
    assert u["distance"] < 50.0 and summary["flown_losses"] == 1
    assert {p.id for p in load_plans([out_dir]).plans} == {"slow", "hover"}  # written, and still valid plans


def test_resolve_exhaustive_mode_matches_grid(tmp_path, capsys):
    outs = []
    for mode in ("waypoint", "exhaustive"):
        rc, out, _ = run(["resolve", CROSSING, "-o", tmp_path / mode, "--json", "--mode", mode], capsys)
        assert rc == 1  # the paper's rule clears the samples but leaves losses of the flown paths
        outs.append(json.loads(out))
    for key in ("iterations", "mean_deviation", "flown_losses", "closest_approach"):
        assert outs[0][key] == outs[1][key]
    assert outs[0]["flown_losses"] > 0 and outs[0]["remaining_conflicts"] == 0


def test_console_script_subprocess(tmp_path):
    exe = shutil.which("utm4d", path=str(Path(sys.executable).parent))
    assert exe, "utm4d console script not installed in this environment"
    out_dir = tmp_path / "out"
    p = subprocess.run([exe, "resolve", str(CROSSING), "-o", str(out_dir), "--json"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["remaining_conflicts"] == 0
    p = subprocess.run([exe, "resolve", str(tmp_path / "missing.yaml"), "-o", str(out_dir)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "missing.yaml" in p.stderr


def test_resolve_continuous_mode_clears_losses_between_samples(tmp_path, capsys):
    f = write_crossing(tmp_path, 40.0, [[-450, 0, 50, 2.5], [450, 0, 50, 47.5]], [[0, -450, 50, 2.5], [0, 450, 50, 47.5]])
    rc, out, _ = run(["detect", f, "--mode", "continuous", "--json"], capsys)
    assert rc == 0 and len(json.loads(out)["conflicts"]) == 1
    rc, out, _ = run(["resolve", f, "-o", tmp_path / "wp", "--json", "--mode", "waypoint"], capsys)
    summary = json.loads(out)  # the waypoint rule sees nothing, the flown check sees the loss: exit 1
    assert rc == 1 and summary["iterations"] == 0 and summary["flown_losses"] == 1
    rc, out, _ = run(["resolve", f, "-o", tmp_path / "cont", "--json"], capsys)  # the default
    assert rc == 0 and json.loads(out)["remaining_conflicts"] == 0 and json.loads(out)["mode"] == "continuous"
    for mode in ("continuous", "exhaustive"):
        rc, out, _ = run(["detect", tmp_path / "cont", "--mode", mode, "--json"], capsys)
        assert rc == 0 and json.loads(out)["conflicts"] == []


def test_resolve_altitude_band(tmp_path, capsys):
    """Vertical resolution of a crossing 10 m under a higher-priority drone, 20 m up: by default
    (floor at ENU z 0) over it, with ``--min-altitude none`` the paper's rule goes underground, and
    a band that fits neither side turns the move horizontal. A reversed band: exit 2, nothing written.
    (Under the paper's max-speed rule: within PX4's descent rate no 50 s plan climbs 50 m and back.)"""
    f = write_crossing(tmp_path, 20.0, [[-250, 0, 30, 0], [250, 0, 30, 50]], [[0, -250, 20, 0], [0, 250, 20, 50]])

    def lowest_highest(out_dir):
        wp = load_plans([out_dir / "north.yaml"]).plans[0].waypoints
        return float(wp[:, 2].min()), float(wp[:, 2].max())

    for name, extra in (("free", ["--min-altitude", "none"]), ("default", []),
                        ("band", ["--min-altitude", "5", "--max-altitude", "60"])):
        rc, out, _ = run(["resolve", f, "-o", tmp_path / name, "--json", "--direction", "vertical",
                          "--mode", "continuous", "--dynamics", "max-speed", *extra], capsys)
        assert rc == 0 and json.loads(out)["remaining_conflicts"] == 0, out
    assert lowest_highest(tmp_path / "free")[0] < 0.0
    lo, hi = lowest_highest(tmp_path / "default")
    assert lo >= 0.0 and hi > 30.0 + 50.0
    lo, hi = lowest_highest(tmp_path / "band")
    assert (lo, hi) == (20.0, 20.0)  # sideways
    rc, _, err = run(["resolve", f, "-o", tmp_path / "bad", "--min-altitude", "50", "--max-altitude", "40"], capsys)
    assert rc == 2 and "--min-altitude 50 must be below --max-altitude 40" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "bad").exists()
