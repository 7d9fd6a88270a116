"""Resolution around UAS geographical zones: revised plans out of active prohibited zones, kept apart,
within max_speed; what cannot be fixed is reported. Through the CLI on the example files, and as
properties over random zones."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from utm4d.cli import main
from utm4d.deconfliction import resolve_continuous
from utm4d.deconfliction.zones import ZoneStage
from utm4d.monitoring import detect_continuous
from utm4d.kinematics import traffic_over_limits
from utm4d.plans import SPEED_TOLERANCE, Traffic, load_plans, resample
from utm4d.zones import Period, ZoneIndex, detect_zones
from utm4d.zones.synthetic import enu_zone, random_zones

ROOT = Path(__file__).resolve().parents[1]
PLANS = ROOT / "flightplans" / "zones" / "crossing.yaml"
ZONES = ROOT / "flightplans" / "zones" / "zones.ed269.json"
ORIGIN = (37.41, -6.0, 0.0)


def run(argv, capsys):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def speeds_ok(tr: Traffic) -> bool:
    p = tr.points
    same = tr.owner[1:] == tr.owner[:-1]
    v = np.linalg.norm(np.diff(p[:, :3], axis=0), axis=1) / np.diff(p[:, 3])
    return bool((v[same] <= tr.max_speed[tr.owner[1:]][same] * (1 + SPEED_TOLERANCE)).all())


# -- the case, through the command line ---------------------------------------------------


def test_detect_reports_exactly_the_infringing_pairs(capsys):
    rc, out, _ = run(["detect", PLANS, "--zones", ZONES, "--json"], capsys)
    assert rc == 0
    doc = json.loads(out)
    # the polygon, the circle (in feet) and the weekday zone (Tuesday 10:01:40Z); not the expired
    # temporary zone nor the weekend zone that far_north crosses
    assert sorted((r["plan"], r["zone"]) for r in doc["zone_infringements"]) == [
        ("centre", "EX-POLY"), ("north", "EX-CIRC"), ("south", "EX-WEEKDAY")]
    assert [(r["plan"], r["zone"], r["restriction"]) for r in doc["zone_notices"]] == [
        ("south", "EX-AUTH", "REQ_AUTHORISATION")]
    poly = next(r for r in doc["zone_infringements"] if r["zone"] == "EX-POLY")
    # 10 m/s from x = -600 through the 120 m square centred on the origin
    assert poly["t_enter"] == pytest.approx(54.0, abs=0.1) and poly["t_exit"] == pytest.approx(66.0, abs=0.1)
    assert doc["zone_unchecked_plans"] == []


def test_resolve_leaves_no_zone_no_loss_nothing_too_fast(tmp_path, capsys):
    out_dir = tmp_path / "out"
    rc, out, _ = run(["resolve", PLANS, "--zones", ZONES, "-o", out_dir, "--json"], capsys)
    doc = json.loads(out)
    assert rc == 0, doc
    assert doc["zone_infringements"] == [] and doc["flown_losses"] == 0 and doc["unresolved"] == []
    revised = load_plans([out_dir])
    tr = Traffic.from_plans(revised.plans)
    assert speeds_ok(tr)
    assert len(detect_continuous(tr.points, tr.owner, tr.offsets, 50.0, 5.0)) == 0
    # an independent check of the written files, by the command a user would run
    rc, out, _ = run(["detect", *sorted(out_dir.glob("*.yaml")), "--zones", ZONES, "--json"], capsys)
    again = json.loads(out)
    assert again["zone_infringements"] == [] and again["conflicts"] == []
    # arrival times kept: nobody needed a delay, every plan still ends at 120 s
    assert [p.waypoints[-1, 3] for p in revised.plans] == [120.0] * 4
    # ... and the detours keep delta + margin from the outline: 50 m round the 120 m square
    centre = next(p for p in revised.plans if p.id == "centre").waypoints
    assert np.abs(centre[np.abs(centre[:, 0]) < 60, 1]).min() >= 60 + 50 - 0.5


def test_bad_zone_file_exit_2_one_line_nothing_written(tmp_path, capsys):
    doc = json.loads(ZONES.read_text())
    doc["features"][1]["geometry"][0]["horizontalProjection"]["radius"] = -3
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    out_dir = tmp_path / "out"
    rc, out, err = run(["resolve", PLANS, "--zones", bad, "-o", out_dir], capsys)
    assert rc == 2 and out == ""
    assert err.count("\n") == 1
    assert f"{bad}: feature 1 (EX-CIRC): geometry[0].horizontalProjection.radius:" in err
    assert not out_dir.exists()


def test_zones_need_an_origin_and_the_continuous_mode(tmp_path, capsys):
    plan = tmp_path / "p.yaml"
    plan.write_text("id: a\nmax_speed: 10\nwaypoints: [[0, 0, 10, 0], [100, 0, 10, 20]]\n")
    rc, _, err = run(["detect", plan, "--zones", ZONES], capsys)
    assert rc == 2 and "origin" in err and err.count("\n") == 1
    rc, out, _ = run(["detect", plan, "--zones", ZONES, "--origin", "37.41,-6.0", "--json"], capsys)
    assert rc == 0 and json.loads(out)["zone_infringements"][0]["zone"] == "EX-POLY"
    rc, _, err = run(["resolve", PLANS, "--zones", ZONES, "--mode", "waypoint", "-o", tmp_path / "o"], capsys)
    assert rc == 2 and "--mode continuous" in err


# -- what a detour does, and what it cannot do ----------------------------------------------------


def one_plan(wp, max_speed=20.0, tau=5.0) -> Traffic:
    return Traffic.from_arrays(["a"], [0], [max_speed], [resample(np.asarray(wp, dtype=float), tau)])


def resolve(tr: Traffic, zones, starts=None, delta=10.0, limits=(0.0, None), **kw):
    idx = ZoneIndex.from_zones(zones, ORIGIN)
    starts = np.full(tr.n_plans, np.nan) if starts is None else np.asarray(starts, dtype=float)
    res = resolve_continuous(tr, delta, 5.0, zones=ZoneStage(idx, starts, delta), altitude_limits=limits, **kw)
    rv = res.revised(tr)
    left = detect_zones(rv.points, rv.owner, rv.offsets, starts, idx)
    return res, rv, left


def test_first_waypoint_inside_is_reported_never_moved():
    tr = one_plan([[0, 0, 30, 0], [400, 0, 30, 40]])
    zone = enu_zone("home", ORIGIN, circle=(0.0, 0.0, 50.0))
    res, rv, left = resolve(tr, [zone])
    assert rv.points[0].tolist() == tr.points[0].tolist()
    (u,) = [u for u in res.unresolved if u.zone]
    assert u.plan == "a" and u.zone == "home" and "first waypoint" in u.reason
    assert len(left.infringements) == 1


def test_over_a_wide_low_zone_rather_than_round_it():
    tr = one_plan([[-1500, 0, 15, 0], [1500, 0, 15, 300]])
    zone = enu_zone("low", ORIGIN, ring=[(-1000, -1000), (1000, -1000), (1000, 1000), (-1000, 1000)], upper=20.0)
    res, rv, left = resolve(tr, [zone])
    assert len(left.infringements) == 0 and not res.unresolved
    assert res.stages["zone_vertical"] >= 1 and res.stages["zone_horizontal"] == 0
    over = rv.points[np.abs(rv.points[:, 0]) <= 1010.5]
    assert over[:, 2].min() >= 20 + 10 - 1e-6 and speeds_ok(rv)


def test_under_a_raised_zone_when_the_band_allows():
    tr = one_plan([[-1500, 0, 90, 0], [1500, 0, 90, 300]])
    zone = enu_zone("raised", ORIGIN, ring=[(-1000, -1000), (1000, -1000), (1000, 1000), (-1000, 1000)],
                    lower=80.0, upper=500.0)
    res, rv, left = resolve(tr, [zone], limits=(0.0, 300.0))
    assert len(left.infringements) == 0 and not res.unresolved
    under = rv.points[np.abs(rv.points[:, 0]) <= 1010.5]
    assert under[:, 2].max() <= 80 - 10 + 1e-6 and under[:, 2].min() >= 0.0
    # the same with the floor at 75 m: neither under nor over fits; round it on the side
    res, rv, left = resolve(tr, [zone], limits=(75.0, 300.0))
    assert len(left.infringements) == 0 and res.stages["zone_vertical"] == 0
    assert rv.points[:, 2].min() >= 75.0 - 1e-9 or rv.points[:, 2].min() == 90.0


def test_a_temporary_zone_is_waited_out():
    """No way round a 20 km zone up to 5 km in max_speed, none over it: the plan waits until the
    zone ends, 60 s after its start (it would reach it at 20 s)."""
    t0 = 1_800_000_000.0
    tr = one_plan([[-200, 0, 30, 0], [200, 0, 30, 40]])
    zone = enu_zone("temp", ORIGIN, ring=[(0, -10000), (10000, -10000), (10000, 10000), (0, 10000)],
                    upper=5000.0, periods=[Period(t0 - 3600, t0 + 60)])
    res, rv, left = resolve(tr, [zone], starts=[t0], limits=(0.0, 200.0))
    assert len(left.infringements) == 0 and not res.unresolved
    assert res.stages["zone_delay"] >= 1
    assert res.delay[0] >= 40.0 - 1e-9
    # the plan's way is unchanged, only later from the waypoint before the zone
    assert np.array_equal(rv.points[:, :3], tr.points[:, :3])


def test_an_always_active_zone_that_boxes_the_plan_in_is_reported():
    tr = one_plan([[-200, 0, 30, 0], [400, 0, 30, 60]])
    zone = enu_zone("wall", ORIGIN, ring=[(0, -10000), (200, -10000), (200, 10000), (0, 10000)], upper=5000.0)
    res, rv, left = resolve(tr, [zone], limits=(0.0, 200.0))
    (u,) = res.unresolved
    assert u.zone == "wall" and "no detour within max_speed" in u.reason
    assert len(left.infringements) == 1


# -- properties over random zones -----------------------------------------------------------------


def random_case(seed: int, n_zones: int, n_plans: int, width: float = 1500.0, delta: float = 10.0):
    """Random permanent zones; random straight plans at 4-10 m/s (max_speed twice that), priorities
    0-2, both ends at least 3 delta outside every zone."""
    rng = np.random.default_rng(seed)
    zones = random_zones(n_zones, width, ORIGIN, rng, radius=(30.0, 200.0), height=(40.0, 120.0))
    idx = ZoneIndex.from_zones(zones, ORIGIN)
    far = idx.buffered(3 * delta)
    wps, speeds = [], []
    while len(wps) < n_plans:
        a, b = rng.uniform(-200, width + 200, 2), rng.uniform(-200, width + 200, 2)
        z, v = rng.uniform(20, 60), rng.uniform(4, 10)
        dur = float(np.linalg.norm(b - a) / v)
        if dur < 10:
            continue
        ends = np.array([[a[0], a[1], z, 0.0], [a[0], a[1], z, 1.0], [b[0], b[1], z, 0.0], [b[0], b[1], z, 1.0]])
        if len(detect_zones(ends, np.array([0, 0, 1, 1]), np.array([0, 2, 4]), np.full(2, np.nan), far).infringements):
            continue
        wps.append(resample(np.array([[a[0], a[1], z, 0.0], [b[0], b[1], z, dur]]), 5.0))
        speeds.append(2 * v)
    tr = Traffic.from_arrays([f"p{k}" for k in range(n_plans)], rng.integers(0, 3, n_plans), speeds, wps)
    return zones, tr


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_zones=st.integers(1, 7), n_plans=st.integers(1, 9))
@example(seed=1453505, n_zones=5, n_plans=8)  # a failed climb over a zone left no speed for the route round it
def test_resolved_plans_stay_out_of_random_zones(seed, n_zones, n_plans):
    zones, tr = random_case(seed, n_zones, n_plans)
    res, rv, left = resolve(tr, zones)
    # nothing is left inside a zone, nothing is left in loss, nothing flies too fast
    assert len(left.infringements) == 0, [u.reason for u in res.unresolved]
    assert len(detect_continuous(rv.points, rv.owner, rv.offsets, 10.0, 5.0)) == 0
    assert speeds_ok(rv)
    assert not res.unresolved
    # and, the resolver's default, nothing asks more than PX4 flies: the pushes, the passes over
    # and under, and the routes round an outline alike
    _, over = traffic_over_limits(rv.points, rv.offsets, rv.max_speed, reference=tr.points)
    assert not over.any(), np.flatnonzero(over)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_what_is_left_in_a_zone_is_always_reported(seed):
    """Cluttered airspace (up to 15 zones in 1 km square, 20 plans): some stays in a zone may be
    left, but never silently: each (plan, zone) left has its unresolved report."""
    rng = np.random.default_rng(seed)
    zones, tr = random_case(seed, int(rng.integers(8, 16)), 20, width=1000.0)
    res, rv, left = resolve(tr, zones)
    left_pairs = {(rv.ids[p], left.index.zones[z].id) for p, z in zip(left.infringements.plan.tolist(),
                                                                     left.infringements.zone.tolist())}
    reported = {(u.plan, u.zone) for u in res.unresolved if u.zone}
    assert left_pairs == reported
    assert speeds_ok(rv)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_route_geometry_matches_shapely(seed):
    """The numpy hull walk the detours use gives shapely's convex hull of the obstacle and a
    point outside it, its inside test shapely's, and its chord depth is > 0 exactly where a
    chord of a way round cuts the obstacle."""
    import shapely

    from utm4d.deconfliction import zones as zr

    rng = np.random.default_rng(seed)
    cx, cy = rng.uniform(-100, 100, 2)
    poly = shapely.convex_hull(shapely.multipoints(rng.normal((cx, cy), rng.uniform(5, 80), (12, 2))))
    if rng.random() < 0.5:
        poly = shapely.buffer(poly, rng.uniform(1, 30), quad_segs=4)
    ring = zr._ccw_ring(poly)
    pts = rng.uniform(-300, 300, (40, 2))
    inside = shapely.intersects_xy(poly, pts[:, 0], pts[:, 1])
    near = np.abs(shapely.distance(shapely.get_exterior_ring(poly), shapely.points(pts))) < 1e-6
    assert np.array_equal(zr._inside(ring, pts)[~near], inside[~near])
    for p in pts[~inside & ~near][:10]:
        got = zr._with_point(ring, p)
        want = shapely.convex_hull(shapely.multipoints(np.vstack([ring[:-1], p])))
        assert got is not None and np.array_equal(got[0], p) and np.array_equal(got[-1], p)
        assert shapely.equals(shapely.polygons(got), want), (got, want)
    assert zr._with_point(ring, ring[:-1].mean(axis=0)) is None  # inside: not on the hull
    # a way round from one side to the other, its waypoints on the hull of the obstacle (the
    # chords cut it) or of the obstacle grown by 60 m (they do not): the depth says which
    a, b = np.array([cx - 400.0, cy]), np.array([cx + 400.0, cy])
    window = np.column_stack([np.linspace(a, b, 9), np.zeros(9), np.arange(9.0)])
    seen = set()
    for side in (0, 1):
        for grown in (0.0, 60.0):
            xy = zr._along_hull(zr._ccw_ring(shapely.buffer(poly, grown)) if grown else ring, window, side)
            if xy is None:
                continue
            path = np.vstack([a, xy, b])
            cuts = bool(shapely.intersects(shapely.buffer(poly, -1e-6), shapely.linestrings(path)))
            depth = zr._chord_depth(ring, path, side)
            assert (depth > 1e-6) == cuts, (side, grown, depth)
            seen.add(cuts)
            mid = xy[len(xy) // 2, 1]  # the way round goes by the side asked
            assert (mid > poly.centroid.y) == (side == 0), (side, mid, poly.centroid.y)
    assert seen == {False, True}


def test_a_route_round_a_zone_is_checked_against_px4_when_the_resolver_is():
    """The routes round an outline keep the resolver's dynamics: a kink within max_speed that asks
    5 m/s^2 sideways (over MPC_ACC_HOR's 3) is refused under PX4's limits, taken under max_speed only."""
    from utm4d.deconfliction import PX4_DYNAMICS

    wp = resample(np.array([[0.0, 0, 50, 0.0], [500.0, 0, 50, 50.0]]), 5.0)  # 10 m/s east, 11 waypoints
    tr = Traffic.from_arrays(["a"], [0], [20.0], [wp])
    stage = ZoneStage(ZoneIndex.from_zones([enu_zone("Z", ORIGIN, circle=(1000.0, 1000.0, 50.0))], ORIGIN),
                      np.full(1, np.nan), 10.0)
    new = tr.points[4:7, :3].copy()
    new[1, 1] += 62.5  # 12.5 m/s sideways for 5 s and back: 5 m/s^2 at the kink, within 20 m/s
    limit = 20.0 * (1 + SPEED_TOLERANCE)
    for dynamics, ok in ((None, True), (PX4_DYNAMICS, False)):
        stage.dynamics = dynamics
        assert stage._flyable(tr.points, new, 4, 6, 0, 10, limit) is ok
    assert stage._flyable(tr.points, tr.points[4:7, :3], 4, 6, 0, 10, limit)  # as filed: fine
