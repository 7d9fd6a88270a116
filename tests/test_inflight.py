"""The paper's in-flight tests (section 4.2, Fig. 14-16) end to end: ``utm4d.demo`` / ``utm4d demo``.

Slow part: scenario 3 (uav0 on the constant-speed follower, resolved once) in a process of its
own (3 mocked PX4s over real MAVLink/UDP, 3 MAVSDK flights, the hub over a real WebSocket), in real
time (~80 s). Every distance asserted is computed here from the flown logs (the vehicles' reported
positions, one plan clock). Scenarios 1 and 2 fly in fast time on the virtual clock, through the
hub's own service (tests/test_hub_loop.py), and scenario 1 in real time is CI's main command
(``utm4d demo``). Fast part: the result table, the JSON, the plots and the CLI wiring on a synthetic
result, and the packaged plans.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
import multiprocessing
from pathlib import Path

import numpy as np
import pytest

from utm4d import demo
from utm4d.cli import main
from utm4d.plans import load_plans
from utm4d.tracking import FlightLog

# the three scenarios fly once, together, in one module-scoped fixture: keep them on one xdist worker
pytestmark = pytest.mark.xdist_group("inflight")

ROOT = Path(__file__).resolve().parents[1]
DELTA = demo.SAFETY_DISTANCE
FINISH_TOL = demo.FINISH_TOLERANCE  # s: "within ~0.5 s of schedule"


def min_distance(a: FlightLog, b: FlightLog, dt: float = 0.02) -> tuple[float, float]:
    """(minimum distance m, at plan time s) of two flown logs over the span both were logged."""
    t = np.arange(max(a.t[0], b.t[0]), min(a.t[-1], b.t[-1]) + 1e-9, dt)
    pa = np.column_stack([np.interp(t, a.t, a.pos[:, k]) for k in range(3)])
    pb = np.column_stack([np.interp(t, b.t, b.pos[:, k]) for k in range(3)])
    d = np.linalg.norm(pa - pb, axis=1)
    return float(d.min()), float(t[np.argmin(d)])


def straight_log(p0, p1, t_end: float = 10.0, rate: float = 20.0) -> FlightLog:
    t = np.arange(0.0, t_end + 1e-9, 1.0 / rate)
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    pos = p0 + (p1 - p0) * (t / t_end)[:, None]
    vel = np.tile((p1 - p0) / t_end, (t.shape[0], 1))
    return FlightLog(t, pos, vel, vel.copy(), {"follower": "carrot"})


# ------------------------------------------------------------------------------------ fast


def test_packaged_plans_are_the_flightplans():
    """The demo's embedded plans (package data, works from an installed package) = flightplans/."""
    packaged = demo.default_plans()
    shipped = load_plans([ROOT / "flightplans" / f"uav{i}.yaml" for i in range(3)]).plans
    assert [p.id for p in packaged] == ["uav0", "uav1", "uav2"]
    for a, b in zip(packaged, shipped):
        assert (a.id, a.priority, a.max_speed, a.origin) == (b.id, b.priority, b.max_speed, b.origin)
        np.testing.assert_array_equal(a.waypoints, b.waypoints)
    assert demo.DATA_DIR.is_relative_to(Path(demo.__file__).parent)


def test_pair_distances_of_crossing_logs():
    # a along x at y = 0 (0 -> 20 m in 10 s), b along y at x = 10 with a 4 m height offset: closest
    # at t = 5 s, 4 m apart; c far away
    logs = {"a": straight_log((0, 0, 10), (20, 0, 10)), "b": straight_log((10, -10, 14), (10, 10, 14)),
            "c": straight_log((100, 0, 10), (100, 5, 10))}
    pairs = {(p.a, p.b): p for p in demo.pair_distances(logs, 10.0)}
    assert set(pairs) == {("a", "b"), ("a", "c"), ("b", "c")}
    ab = pairs[("a", "b")]
    assert ab.min_distance == pytest.approx(4.0, abs=1e-6) and ab.t_min == pytest.approx(5.0, abs=0.05)
    assert ab.below and not pairs[("a", "c")].below
    assert pairs[("a", "c")].min_distance == pytest.approx(np.hypot(80.0, 5.0), abs=1e-6)  # at t = 10 s
    assert pairs[("a", "c")].min_distance == pytest.approx(min_distance(logs["a"], logs["c"])[0], abs=1e-6)


def synthetic_result(scenario: int = 3) -> demo.DemoResult:
    logs = {"uav0": straight_log((0, 0, 10), (20, 0, 10)), "uav2": straight_log((10, -10, 14), (10, 10, 14))}
    wp0 = np.array([[0, 0, 10, 0], [10, 3, 10, 5], [20, 0, 10, 10]], float)
    wp2 = np.array([[10, -10, 14, 0], [10, 10, 14, 10]], float)
    drones = [
        demo.DroneReport("uav0", 0, "constant", "completed", 1, 12.25, 10.0, 0.2, 0.9, 1.5, 2.5, 21.0),
        demo.DroneReport("uav2", 0, "feedforward", "completed", 0, 9.9, 10.0, 0.1, 0.5, 0.1, 0.9, 20.0),
    ]
    conflicts = [{"id": 1, "drones": ["uav0", "uav2"], "detected": 1000.0, "updated": 1001.0, "time": 1005.0,
                  "distance": 1.5, "status": "resolved", "cycles": 2,
                  "resolution": {"revisions": [{"drone": "uav0", "revision": 1, "issued_at": 1000.0}]}}]
    events = [demo.DemoEvent(-3.0, "conflict", None, "conflict 1 found"),
              demo.DemoEvent(10.1, "reached", "uav2", "uav2 reached its last waypoint")]
    return demo.DemoResult(scenario, "synthetic", "Fig. 16", 10.0, 5.0, 2.0, 1000.0, 42.0, drones,
                           demo.pair_distances(logs, 10.0), conflicts, events, logs,
                           {"uav0": wp0, "uav2": wp2}, {"uav0": wp0[[0, 2]], "uav2": wp2})


def test_result_table_and_json():
    r = synthetic_result()
    text = demo.format_result(r)
    lines = text.splitlines()
    assert lines[0].startswith("scenario 3 (Fig. 16): synthetic; delta 10 m, tau 5 s")
    row0 = next(line for line in lines if line.startswith("uav0 "))
    assert row0.split() == ["uav0", "0", "constant", "1", "12.25", "10.00", "+2.25", "0.20", "0.90", "1.50", "2.50",
                            "completed"]
    pair = next(line for line in lines if line.startswith("uav0-uav2 "))
    assert pair.split()[:4] == ["uav0-uav2", "4.00", "5.0", "10"] and "BELOW delta" in pair
    conflict = next(line for line in lines if line.startswith("1 "))
    assert conflict.split() == ["1", "uav0-uav2", "5.0", "1.50", "resolved", "uav0#1"]
    d = json.loads(json.dumps(r.to_dict()))
    assert d["scenario"] == 3 and d["safety_distance"] == 10.0
    assert [x["id"] for x in d["drones"]] == ["uav0", "uav2"]
    assert d["drones"][0]["finish_error"] == pytest.approx(2.25)
    assert d["pairs"] == [{"a": "uav0", "b": "uav2", "min_distance": pytest.approx(4.0), "t_min": pytest.approx(5.0),
                           "safety_distance": 10.0, "below_safety_distance": True}]
    assert d["events"][0] == {"t": -3.0, "kind": "conflict", "drone": None, "text": "conflict 1 found"}
    assert "logs" not in d


def test_missing_finish_is_a_dash_not_a_number():
    r = synthetic_result()
    r.drones[0].finish_time = None
    row0 = next(line for line in demo.format_result(r).splitlines() if line.startswith("uav0 "))
    assert row0.split()[4:7] == ["-", "10.00", "-"]
    assert r.to_dict()["drones"][0]["finish_error"] is None


def test_cli_demo_json_and_plots(tmp_path, monkeypatch, capsys):
    """The CLI wiring (options, --json, --plot, exit code) on a synthetic result instead of a flight."""
    seen = {}

    async def fake_run_demo(config, on_event=None, stop=None, drones_in_process=None, serve=None):
        seen["config"] = config
        on_event(demo.DemoEvent(0.5, "info", None, "live line"))
        return synthetic_result(config.scenario)

    monkeypatch.setattr(demo, "run_demo", fake_run_demo)
    out = tmp_path / "plots"
    assert main(["demo", "--scenario", "3", "--json", "--plot", str(out), "--seed", "7"]) == 0
    captured = capsys.readouterr()
    assert seen["config"].scenario == 3 and seen["config"].seed == 7
    d = json.loads(captured.out)  # stdout: exactly one JSON object
    assert d["scenario"] == 3 and d["pairs"][0]["below_safety_distance"] is True
    assert "[t=  +0.50 s] live line" in captured.err
    for name in ("scenario3_paths3d.png", "scenario3_distances.png"):
        assert (out / name).stat().st_size > 10_000
    assert json.loads((out / "scenario3.json").read_text())["drones"][1]["id"] == "uav2"
    rows = np.loadtxt(out / "scenario3_uav0.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(rows[:, 1:4], synthetic_result().logs["uav0"].pos, atol=1e-4)
    # table mode; a drone that did not complete -> exit 1
    failed = synthetic_result(1)
    failed.drones[1].status = "aborted"

    async def failing(config, on_event=None, stop=None, drones_in_process=None, serve=None):
        return failed

    monkeypatch.setattr(demo, "run_demo", failing)
    assert main(["demo", "--scenario", "1"]) == 1
    assert "uav0-uav2  4.00" in capsys.readouterr().out


def test_cli_demo_bad_options(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["demo", "--plot", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"utm4d: error: --plot: {f} exists and is not a directory"]
    assert main(["demo", "--scenario", "5"]) == 2  # argparse's error: one line, exit 2
    assert "--scenario" in capsys.readouterr().err


def test_cli_demo_vehicle_not_found_is_one_line(monkeypatch, capsys):
    from utm4d.vehicle_link import VehicleTimeout

    async def no_vehicle(config, on_event=None, stop=None, drones_in_process=None, serve=None):
        raise ExceptionGroup("flights", [VehicleTimeout("fly uav1: no vehicle found on udpin://127.0.0.1:1 within 20 s")])

    monkeypatch.setattr(demo, "run_demo", no_vehicle)
    assert main(["demo", "--scenario", "1"]) == 3
    assert capsys.readouterr().err.strip().splitlines() == [
        "utm4d: error: demo: fly uav1: no vehicle found on udpin://127.0.0.1:1 within 20 s"]


# ------------------------------------------------------------------------------------ slow


def fly_scenario(n: int) -> tuple[demo.DemoResult, list[str]]:
    """One scenario in this (child) process: its result and its event lines."""
    lines: list[str] = []
    result = asyncio.run(demo.run_demo(demo.DemoConfig(scenario=n), lambda e: lines.append(f"scenario {n} {e.line()}")))
    return result, lines


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """Scenario 3 in a process of its own (one event loop with the vehicles, flights and hub
    needs a whole core: on a loaded 2-core machine it fell behind); results by scenario number,
    plots written."""
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        flights = list(pool.map(fly_scenario, (3,)))
    out = tmp_path_factory.mktemp("inflight")
    for r, _ in flights:
        r.plot_files = demo.write_plots(r, out)
        print(demo.format_result(r))
    print("\n".join(line for _, lines in flights for line in lines))
    return {r.scenario: r for r, _ in flights}


def _check_common(r: demo.DemoResult, ids: tuple[str, ...]) -> dict[str, demo.DroneReport]:
    drones = {d.id: d for d in r.drones}
    assert tuple(drones) == ids
    for d in r.drones:
        assert d.status == "completed", (d, [e.text for e in r.events])
        assert r.logs[d.id].t[0] == pytest.approx(0.0, abs=0.3)  # one plan clock from t = 0 (20 Hz, loaded machine)
        # every drone was waiting at its first waypoint when the shared clock started
        assert any(e.startswith("at the first waypoint; plan") for e in r.flight_events[d.id]), r.flight_events[d.id]
    for f in r.plot_files:  # Fig. 14-16 like plots and the logs
        assert f.stat().st_size > 1000
    return drones


def _revised_drones(r: demo.DemoResult) -> set[str]:
    return {v["drone"] for c in r.conflicts for v in c["resolution"]["revisions"]}


@pytest.mark.cpu(1)
@pytest.mark.slow
def test_scenario_3_constant_speed_runs_late_and_loses_separation_to_uav2(flown):
    r = flown[3]
    drones = _check_common(r, ("uav0", "uav1", "uav2"))
    assert drones["uav0"].follower == "constant"
    assert _revised_drones(r) == {"uav0"} and drones["uav0"].revisions == 1  # resolved once
    assert any(e.kind == "info" and "resolve once" in e.text for e in r.events)
    late = drones["uav0"].finish_error
    assert late is None or late > 1.0, drones["uav0"]  # None: not even at the end when the log stops
    dist, at = min_distance(r.logs["uav0"], r.logs["uav2"])
    assert dist < DELTA, (dist, at)
    assert 25.0 < at < 45.0  # where their paths cross, not at the start
    # uav1 and uav2 still fly on schedule with the 4D follower
    for pid in ("uav1", "uav2"):
        assert abs(drones[pid].finish_error) <= FINISH_TOL, drones[pid]
