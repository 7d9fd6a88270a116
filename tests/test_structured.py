"""Structured traffic (issue 26): the generators, altitude layers by heading, passing lanes, pad
sequencing by ground holds, the time budget, and the CLI around them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from utm4d import deconfliction as dc
from utm4d.bench.density import flown_losses
from utm4d.bench.structured import _task, make_traffic
from utm4d.cli import main
from utm4d.deconfliction.flows import heading_sector
from utm4d.deconfliction.pads import Pad, find_pads, sequence_pads
from utm4d.kinematics import HEADROOM, PX4_MPC_Z_VEL_MAX_DN, PX4_MPC_Z_VEL_MAX_UP, traffic_over_limits
from utm4d.plans import Traffic, resample
from utm4d.structured import corridor_traffic, depot_traffic, mixed_speed_traffic

DELTA, TAU = 50.0, 5.0


def _speeds(tr: Traffic) -> np.ndarray:
    same = tr.owner[1:] == tr.owner[:-1]
    v = np.linalg.norm(np.diff(tr.points[:, :3], axis=0), axis=1) / np.diff(tr.points[:, 3])
    return v[same]


def _vertical_rates(points: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    owner = np.repeat(np.arange(offsets.shape[0] - 1), np.diff(offsets))
    same = owner[1:] == owner[:-1]
    return (np.diff(points[:, 2]) / np.diff(points[:, 3]))[same]


# -- generators ---------------------------------------------------------------------------------


def test_generators_are_seeded_and_shaped_like_their_traffic():
    a, b = corridor_traffic(40, 3), corridor_traffic(40, 3)
    assert np.array_equal(a.points, b.points) and not np.array_equal(a.points, corridor_traffic(40, 4).points)
    # corridors: level at one altitude, 8-12 m/s, each plan on one of 4 lines through the centre
    assert np.allclose(a.points[:, 2], 60.0)
    v = _speeds(a)
    assert v.min() > 8.0 - 1e-6 and v.max() < 12.0 + 1e-6
    first, last = a.points[a.offsets[:-1], :2], a.points[a.offsets[1:] - 1, :2]
    assert np.allclose(first, -last)  # through the origin, end to end
    heading = np.degrees(np.arctan2(last[:, 1] - first[:, 1], last[:, 0] - first[:, 0])) % 180.0
    assert set(np.round(heading).astype(int) % 180) <= {0, 45, 90, 135}
    # the depot: every plan takes off from and lands on the pad, climbs at 2.5 m/s, descends at 1.5
    d, pad = depot_traffic(12, 0)
    for k in range(d.n_plans):
        w = d.plan_points(k)
        assert np.allclose(w[0, :3], [pad.x, pad.y, pad.z]) and np.allclose(w[-1, :3], [pad.x, pad.y, pad.z])
    rates = _vertical_rates(d.points, d.offsets)
    assert rates.max() == pytest.approx(2.5) and rates.min() == pytest.approx(-1.5)
    # mixed speeds: each plan at its own speed in 2-18 m/s
    m = mixed_speed_traffic(300, 1, width=3000.0)
    per = np.array([_speeds(Traffic.from_arrays(["x"], [0], [20.0], [m.plan_points(k)]))[0] for k in range(m.n_plans)])
    assert per.min() >= 2.0 - 1e-6 and per.max() <= 18.0 + 1e-6 and per.std() > 3.0


# -- altitude layers by heading -----------------------------------------------------------------


def _head_on_flows(n_each=6, gap=30.0, speed=10.0):
    """Two flows on one line, head on, equal priority, 3 km long, a departure every ``gap`` s."""
    wps = []
    for k in range(n_each):
        t0 = k * gap
        wps.append(resample(np.array([[-1500.0, 0, 60, t0], [1500.0, 0, 60, t0 + 3000 / speed]]), TAU))
        wps.append(resample(np.array([[1500.0, 0, 60, t0 + 7], [-1500.0, 0, 60, t0 + 7 + 3000 / speed]]), TAU))
    return Traffic.from_arrays([f"f{k}" for k in range(len(wps))], [0] * len(wps), [15.0] * len(wps), wps)


def test_head_on_flows_go_to_their_heading_layers_at_rates_a_multicopter_flies():
    tr = _head_on_flows()
    res = dc.resolve_continuous(tr, DELTA, TAU)
    rev = res.revised(tr)
    assert flown_losses(rev.points, rev.offsets, DELTA)[0].shape[0] == 0
    assert res.stages["layer"] >= 6
    # eastbound (sector 0) stays, westbound (sector 2) cruises two layers up; nobody is delayed
    spacing = DELTA + dc.DEFAULT_CLEARANCE
    for k in range(tr.n_plans):
        w = rev.plan_points(k)
        east = w[-1, 0] > w[0, 0]
        assert heading_sector(np.array([1.0 if east else -1.0]), np.array([0.0]), 4)[0] == (0 if east else 2)
        top = w[:, 2].max()
        if not east:
            assert top == pytest.approx(60.0 + 2 * spacing, abs=0.01)
    assert res.delay.max() == 0.0
    rates = _vertical_rates(rev.points, rev.offsets)
    assert rates.max() <= HEADROOM * PX4_MPC_Z_VEL_MAX_UP + 1e-9
    assert rates.min() >= -HEADROOM * PX4_MPC_Z_VEL_MAX_DN - 1e-9
    # the layers come from the stage: with layers=0 the pushes separate the pairs one by one
    flat = dc.resolve_continuous(tr, DELTA, TAU, layers=0)
    assert flat.stages["layer"] == 0 and flat.points[:, 2].max() < 60.0 + 2 * spacing - 1.0


@pytest.mark.parametrize("dynamics", [None, dc.PX4_DYNAMICS])
def test_a_higher_priority_flow_keeps_its_altitude(dynamics):
    """The westbound flow has priority: it keeps its plans, the eastbound one (whose heading's
    layer is the base one) gives way by pushes. Under max_speed only, every loss is removed; held to
    PX4's accelerations (3 m/s^2), the pushes of four head-on encounters in a row leave a pair
    boxed in (a known limit: the layer stage does not yet move a base-layer flow out of the way
    of a higher-priority one), and it is reported."""
    tr = _head_on_flows(n_each=4)
    prio = np.where(np.arange(tr.n_plans) % 2 == 1, 5, 0)  # the westbound flow has priority
    tr = Traffic.from_arrays(tr.ids, prio, tr.max_speed, [tr.plan_points(k) for k in range(tr.n_plans)])
    res = dc.resolve_continuous(tr, DELTA, TAU, dynamics=dynamics)
    rev = res.revised(tr)
    for k in range(1, tr.n_plans, 2):
        assert np.array_equal(rev.plan_points(k), tr.plan_points(k))
    left = flown_losses(rev.points, rev.offsets, DELTA)[0]
    if dynamics is None:
        assert left.shape[0] == 0
    else:
        assert len({(u.plan, u.other) for u in res.unresolved}) == left.shape[0] <= 1
        over_speed, over_dyn = traffic_over_limits(rev.points, rev.offsets, rev.max_speed, reference=tr.points)
        assert not over_speed.any() and not over_dyn.any()


def test_an_overtaker_gets_a_passing_lane_not_a_delay():
    slow = resample(np.array([[0.0, 0, 60, 0], [2400.0, 0, 60, 300]]), TAU)  # 8 m/s
    fast = resample(np.array([[0.0, 0, 60, 20], [2400.0, 0, 60, 220]]), TAU)  # 12 m/s, 20 s behind
    tr = Traffic.from_arrays(["slow", "fast"], [0, 0], [15.0, 15.0], [slow, fast])
    res = dc.resolve_continuous(tr, DELTA, TAU)
    rev = res.revised(tr)
    assert flown_losses(rev.points, rev.offsets, DELTA)[0].shape[0] == 0
    assert res.stages["lane"] == 1 and res.delay.max() == 0.0
    assert np.array_equal(rev.plan_points(0), slow)  # the slower one flies on
    y = rev.plan_points(1)[:, 1]  # collinear: the overtaker passes on its left
    assert y.max() == pytest.approx(DELTA + dc.DEFAULT_CLEARANCE, abs=0.01)  # its left, by the separation
    assert _speeds(rev).max() <= 15.0 * (1 + 1e-6)


# -- pads ---------------------------------------------------------------------------------------


def test_pad_departures_are_held_on_the_ground_until_the_pad_is_free():
    tr, pad = depot_traffic(10, 1)
    before = flown_losses(tr.points, tr.offsets, DELTA)[0].shape[0]
    assert before > 0
    res = dc.resolve_continuous(tr, DELTA, TAU, pads=[pad])
    rev = res.revised(tr)
    assert flown_losses(rev.points, rev.offsets, DELTA)[0].shape[0] == 0
    assert res.stages["hold"] > 0 and res.hold.max() > 0
    # a hold is a later start: the held plan is the filed one, shifted in time as a whole
    k = int(np.argmax(res.hold))
    assert np.allclose(rev.plan_points(k)[:, 3] - tr.plan_points(k)[:, 3], res.hold[k]) or res.delay[k] > res.hold[k]
    (report,) = res.pads
    assert report.pad == "depot" and report.uses == 10 and report.takeoff_spacing > 6.0
    # take-offs are spaced at least as long as one climb-out holds the pad
    starts = np.sort(rev.points[rev.offsets[:-1], 3])
    assert np.diff(starts).min() >= report.takeoff_spacing * 0.5


def test_a_pad_over_capacity_is_reported_with_the_spacing_it_needs():
    tr, pad = depot_traffic(12, 2)
    hold, reports = sequence_pads(tr.points, tr.offsets, tr.ids, tr.priority, np.ones(tr.n_plans, bool),
                                  DELTA + 0.5, [pad], max_hold=30.0)
    (r,) = reports
    assert r.not_held and max(hold) <= 30.0
    assert "take-offs filed" in r.reason() and "need" in r.reason()
    # twice the capacity: fewer drones wait, none longer than with capacity 1
    two = Pad("depot", pad.x, pad.y, pad.z, capacity=2)
    hold2, _ = sequence_pads(tr.points, tr.offsets, tr.ids, tr.priority, np.ones(tr.n_plans, bool),
                             DELTA + 0.5, [two], max_hold=3600.0)
    hold1, _ = sequence_pads(tr.points, tr.offsets, tr.ids, tr.priority, np.ones(tr.n_plans, bool),
                             DELTA + 0.5, [pad], max_hold=3600.0)
    assert hold2.sum() < hold1.sum()
    # airborne plans (may not start later) are never held
    none, _ = sequence_pads(tr.points, tr.offsets, tr.ids, tr.priority, np.zeros(tr.n_plans, bool),
                            DELTA + 0.5, [pad])
    assert not none.any()


def test_pads_are_found_where_plans_share_a_take_off_point():
    tr, pad = depot_traffic(5, 0)
    (found,) = find_pads(tr.points, tr.offsets)
    assert abs(found.x - pad.x) < 1e-6 and abs(found.y - pad.y) < 1e-6
    assert find_pads(corridor_traffic(10, 0).points, corridor_traffic(10, 0).offsets) == []
    with pytest.raises(ValueError, match="capacity"):
        Pad("p", 0.0, 0.0, capacity=0)


# -- budget --------------------------------------------------------------------------------------


def test_the_budget_ends_the_resolution_with_every_pair_left_reported():
    tr = corridor_traffic(60, 5)
    res = dc.resolve_continuous(tr, DELTA, TAU, budget=1e-9, layers=0)
    assert res.iterations == 0 and res.points.shape == tr.points.shape
    assert res.unresolved and all("time budget of 1e-09 s ran out" in u.reason for u in res.unresolved)
    with pytest.raises(ValueError, match="budget"):
        dc.resolve_continuous(tr, DELTA, TAU, budget=0.0)


# -- CLI and battery -----------------------------------------------------------------------------


def test_generate_and_resolve_a_depot_from_the_cli(tmp_path, capsys):
    f = tmp_path / "depot.yaml"
    assert main(["generate", "depot", "12", "--seed", "4", "-o", str(f)]) == 0
    assert "pads:" in f.read_text()
    capsys.readouterr()
    rc = main(["resolve", str(f), "-o", str(tmp_path / "out"), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["flown_losses"] == 0
    assert out["held_plans"] > 0 and out["pads"][0]["pad"] == "depot" and out["stages"]["hold"] == out["held_plans"]
    assert out["plans_over_max_speed"] == 0
    # --max-hold 0: no ground holds at all
    main(["resolve", str(f), "-o", str(tmp_path / "out0"), "--json", "--max-hold", "0"])
    assert json.loads(capsys.readouterr().out)["held_plans"] == 0


@pytest.mark.parametrize("argv,needle", [
    (["--layers", "1"], "--layers must be 0 (off) or a whole number >= 2"),
    (["--budget", "0"], "--budget"),
    (["--max-hold", "-5"], "--max-hold"),
])
def test_resolve_refuses_options_that_make_no_sense(tmp_path, capsys, argv, needle):
    f = tmp_path / "c.yaml"
    main(["generate", "corridor", "4", "-o", str(f)])
    capsys.readouterr()
    out = tmp_path / "out"
    assert main(["resolve", str(f), "-o", str(out), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1 and not out.exists()


def test_a_bad_pad_declaration_names_its_file_field_and_index(tmp_path, capsys):
    f = tmp_path / "bad.yaml"
    f.write_text("pads:\n  - {name: a, x: 0, y: 0}\n  - {name: b, x: 0, y: 0, capacity: 0}\n"
                 "plans:\n  - {id: u1, max_speed: 5, waypoints: [[0, 0, 0, 0], [0, 0, 10, 5]]}\n")
    rc = main(["resolve", str(f), "-o", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and f"{f}: pads[1].capacity" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_the_structured_battery_sample_checks_what_it_reports():
    s = _task("corridor", 30, 100, DELTA, TAU, 20.0)
    tr, _ = make_traffic("corridor", 30, 100)
    assert s["losing_before"] == flown_losses(tr.points, tr.offsets, DELTA)[0].shape[0] > 0
    assert s["losing_after"] == 0 and s["plans_over_max_speed"] == 0 and s["peak_mib"] > 0
    assert s["stages"]["layer"] > 0


def test_the_hub_cycle_stops_at_its_deadline_and_leaves_the_pair_for_the_next_cycle():
    from pathlib import Path

    from utm4d.hub import DroneSnapshot, HubConfig, monitoring_cycle
    from utm4d.plans import load_plans

    root = Path(__file__).resolve().parents[1]
    plans = load_plans([root / "utm4d" / "data" / "inflight" / f"uav{i}.yaml" for i in (0, 1)]).plans
    snaps = [DroneSnapshot(p.id, p.priority, p.max_speed, p.waypoints, 0.0, None, True) for p in plans]
    base = dict(safety_distance=10.0, tau=5.0, horizon=60.0, margin=2.0)
    assert HubConfig(**base).cycle_budget_s == pytest.approx(3.0)  # 0.6 tau
    ok = monitoring_cycle(snaps, -5.0, HubConfig(**base))
    assert list(ok.revised) == [0] and ok.unresolved == []
    late = monitoring_cycle(snaps, -5.0, HubConfig(**base, cycle_budget=1e-9))
    assert late.revised == {} and late.unresolved == [(0, 1)]
