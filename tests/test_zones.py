"""UAS geographical zones: ED-269 / GeoJSON loading, ENU prisms, schedules, exact detection."""

from __future__ import annotations

import copy
import json
import math
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pymap3d
import pytest
import shapely

from utm4d.plans import Traffic, resample
from utm4d.zones import (
    ZoneError,
    ZoneIndex,
    active_windows,
    detect_zones,
    load_zones,
    merge_events,
    zone_pieces,
    zones_from_document,
)
from utm4d.zones.synthetic import enu_zone, random_zones

DATA = Path(__file__).parent / "data" / "zones"
ED269 = DATA / "formats.ed269.json"
ORIGIN = (40.0, -3.0, 100.0)  # the test files' origin, alt ellipsoidal


def epoch(text: str) -> float:
    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


def enu(lon: float, lat: float, h: float = ORIGIN[2]) -> np.ndarray:
    return np.array(pymap3d.geodetic2enu(lat, lon, h, *ORIGIN))


@pytest.fixture(scope="module")
def zones():
    return {z.id: z for z in load_zones([ED269])}


@pytest.fixture(scope="module")
def index(zones):
    return ZoneIndex.from_zones(list(zones.values()), ORIGIN, geoid_height=50.0)


def vol_of(index: ZoneIndex, ident: str) -> np.ndarray:
    k = [z.id for z in index.zones].index(ident)
    return np.flatnonzero(index.vol_zone == k)


# -- loading ------------------------------------------------------------------------------------


def test_every_feature_loads_with_its_restriction(zones):
    assert [(i, z.restriction) for i, z in zones.items()] == [
        ("T-RING", "PROHIBITED"), ("T-HOLE", "PROHIBITED"), ("T-CIRC-FT", "PROHIBITED"),
        ("T-AMSL", "REQ_AUTHORISATION"), ("T-COND", "CONDITIONAL"), ("T-FREE", "NO_RESTRICTION"),
        ("T-SCHED", "PROHIBITED"), ("T-EXPIRED", "PROHIBITED"), ("T-TWO", "PROHIBITED"),
    ]
    assert len(zones["T-TWO"].volumes) == 2
    assert zones["T-RING"].always and not zones["T-SCHED"].always and not zones["T-EXPIRED"].always


def test_bare_unclosed_ring_is_closed_and_a_hole_is_kept(index):
    ring = index.polys[vol_of(index, "T-RING")[0]]
    assert shapely.get_num_interior_rings(ring) == 0
    corners = np.array([enu(lon, lat)[:2] for lon in (-3.0005, -2.9995) for lat in (39.9995, 40.0005)])
    assert ring.bounds == pytest.approx((*corners.min(axis=0), *corners.max(axis=0)), abs=1e-6)
    hole = index.polys[vol_of(index, "T-HOLE")[0]]
    assert shapely.get_num_interior_rings(hole) == 1
    c = enu(-3.009, 40.01)  # centre of the hole: not in the zone
    assert not shapely.contains_xy(hole, c[0], c[1])
    e = enu(-3.0098, 40.01)  # between the outer ring and the hole
    assert shapely.contains_xy(hole, e[0], e[1])


def test_feet_apply_to_limits_and_radius(index):
    v = vol_of(index, "T-CIRC-FT")[0]
    assert index.circle[v]
    assert index.radius[v] == pytest.approx(500 * 0.3048)
    c = enu(-2.99, 40.0)
    assert index.center[v] == pytest.approx(c[:2], abs=1e-6)
    # AGL over flat terrain at the origin's altitude, in ENU z at the centre (the Earth's curvature
    # lowers the ground 0.06 m at 850 m)
    assert index.z_lo[v] == pytest.approx(100 * 0.3048 + c[2], abs=1e-4)
    assert index.z_hi[v] == pytest.approx(400 * 0.3048 + c[2], abs=1e-4)


def test_amsl_uses_the_geoid_height_and_wgs84_the_ellipsoid(zones, index):
    v = vol_of(index, "T-AMSL")[0]
    ground = enu(-2.98, 40.0)[2]
    # origin 100 m above the ellipsoid; mean sea level 50 m above it: 150 m AMSL = 100 m up
    assert index.z_lo[v] == pytest.approx(150 + 50 - 100 + ground, abs=1e-4)
    assert index.z_hi[v] == pytest.approx(300 - 100 + ground, abs=1e-4)
    no_geoid = ZoneIndex.from_zones([zones["T-AMSL"]], ORIGIN)
    assert no_geoid.z_lo[0] == pytest.approx(index.z_lo[v] - 50, abs=1e-4)


def test_open_upper_limit_is_unlimited(index):
    assert np.isposinf(index.z_hi[vol_of(index, "T-COND")[0]])


def test_plain_geojson():
    zs = load_zones([DATA / "plain.geojson"])
    assert [(z.id, z.restriction, len(z.volumes)) for z in zs] == [
        ("G-SQUARE", "PROHIBITED", 1), ("G-MULTI", "REQ_AUTHORISATION", 2)]
    assert zs[0].always and not zs[1].always
    idx = ZoneIndex.from_zones(zs, ORIGIN)
    assert idx.z_hi[0] == pytest.approx(80.0, abs=1e-3)
    assert idx.z_lo[1] == pytest.approx(20.0, abs=0.1)  # 850 m east: the ground is 0.06 m lower
    w_off, w = idx.windows(epoch("2026-12-15T00:00:00Z"), epoch("2026-12-16T00:00:00Z"))
    assert w[w_off[1]:w_off[2]].tolist() == [[epoch("2026-12-15T09:00:00Z"), epoch("2026-12-15T11:00:00Z")]]


def test_schedule_windows_local_time_and_past_midnight(zones):
    w = active_windows(zones["T-SCHED"].periods, epoch("2026-12-14T00:00:00Z"), epoch("2026-12-22T00:00:00Z"))
    # Saturday 19 and Sunday 20 December, 17:00 to 01:00 next day at UTC+01:00
    assert w.tolist() == [[epoch("2026-12-19T16:00:00Z"), epoch("2026-12-20T00:00:00Z")],
                          [epoch("2026-12-20T16:00:00Z"), epoch("2026-12-21T00:00:00Z")]]
    # clipped to the applicability period: nothing after 1 January 2027
    assert active_windows(zones["T-SCHED"].periods, epoch("2027-01-02T00:00:00Z"), epoch("2027-01-10T00:00:00Z")).size == 0


def test_expired_zone_has_no_window_after_it_ended(zones):
    p = zones["T-EXPIRED"].periods
    assert active_windows(p, epoch("2026-12-15T00:00:00Z"), epoch("2026-12-16T00:00:00Z")).size == 0
    assert active_windows(p, epoch("2026-12-14T00:00:00Z"), epoch("2026-12-15T00:00:00Z")).tolist() == [
        [epoch("2026-12-14T08:00:00Z"), epoch("2026-12-14T12:00:00Z")]]


def _doc():
    return json.loads(ED269.read_text())


@pytest.mark.parametrize("mutate, field, message", [
    (lambda d: d["features"][2].pop("restriction"), "feature 2 (T-CIRC-FT): restriction", "missing"),
    (lambda d: d["features"][0].update(restriction="FORBIDDEN"), "feature 0 (T-RING): restriction", "PROHIBITED"),
    (lambda d: d["features"][2]["geometry"][0]["horizontalProjection"].update(radius=0),
     "feature 2 (T-CIRC-FT): geometry[0].horizontalProjection.radius", "greater than 0"),
    (lambda d: d["features"][2]["geometry"][0]["horizontalProjection"].update(type="Ellipse"),
     "feature 2 (T-CIRC-FT): geometry[0].horizontalProjection", "Polygon or Circle"),
    (lambda d: d["features"][0]["geometry"][0]["horizontalProjection"].update(coordinates=[[-3, 40], [-3.1, 40]]),
     "feature 0 (T-RING): geometry[0].horizontalProjection.coordinates", "at least 3 distinct points"),
    (lambda d: d["features"][0]["geometry"][0]["horizontalProjection"].update(
        coordinates=[[-3.0, 40.0], [-2.99, 40.01], [-2.99, 40.0], [-3.0, 40.01]]),
     "feature 0 (T-RING): geometry[0].horizontalProjection.coordinates", "Self-intersection"),
    (lambda d: d["features"][0]["geometry"][0]["horizontalProjection"].update(coordinates=[[-3, 95], [-3.1, 40], [-3, 41]]),
     "feature 0 (T-RING): geometry[0].horizontalProjection.coordinates", "out of range"),
    (lambda d: d["features"][0]["geometry"][0].update(uomDimensions="KM"),
     "feature 0 (T-RING): geometry[0].uomDimensions", "'M' or 'FT'"),
    (lambda d: d["features"][0]["geometry"][0].update(upperLimit=-5),
     "feature 0 (T-RING): geometry[0].upperLimit", "above lowerLimit"),
    (lambda d: d["features"][6]["applicability"][0]["schedule"][0].update(startTime="25:00Z"),
     "feature 6 (T-SCHED): applicability[0].schedule[0].startTime", "not a time of day"),
    (lambda d: d["features"][7]["applicability"][0].update(endDateTime="2026-12-13T00:00:00Z"),
     "feature 7 (T-EXPIRED): applicability[0]", "endDateTime must be after"),
    (lambda d: d["features"][1].update(geometry=[]), "feature 1 (T-HOLE): geometry", "at least 1"),
    (lambda d: d.pop("features"), "features", "missing"),
])
def test_malformed_file_is_one_line_naming_feature_and_field(tmp_path, mutate, field, message):
    doc = _doc()
    mutate(doc)
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(doc))
    with pytest.raises(ZoneError) as e:
        load_zones([f])
    text = str(e.value)
    assert "\n" not in text
    assert text.startswith(f"{f}: {field}: "), text
    assert message in text


def test_syntax_error_and_missing_file(tmp_path):
    f = tmp_path / "broken.json"
    f.write_text('{"features": [')
    with pytest.raises(ZoneError, match=r"broken.json: syntax: "):
        load_zones([f])
    with pytest.raises(ZoneError, match="no such file"):
        load_zones([tmp_path / "none.json"])


def test_geojson_without_limits():
    doc = json.loads((DATA / "plain.geojson").read_text())
    del doc["features"][0]["properties"]["upper_m"]
    with pytest.raises(ZoneError, match=r"^<input>: feature 0 \(G-SQUARE\): properties.upper_m: missing$"):
        zones_from_document(doc)


# -- detection ----------------------------------------------------------------------------------


def traffic_of(*plans: np.ndarray, tau: float = 5.0) -> Traffic:
    wps = [resample(np.asarray(p, dtype=float), tau) for p in plans]
    return Traffic.from_arrays([f"p{k}" for k in range(len(wps))], [0] * len(wps), [30.0] * len(wps), wps)


def detect(tr: Traffic, index: ZoneIndex, starts=None):
    starts = np.full(tr.n_plans, np.nan) if starts is None else np.asarray(starts, dtype=float)
    return detect_zones(tr.points, tr.owner, tr.offsets, starts, index)


def test_crossing_a_square_exact_entry_and_exit():
    square = ZoneIndex.from_zones([enu_zone("sq", ORIGIN, ring=[(-50, -50), (50, -50), (50, 50), (-50, 50)])], ORIGIN)
    tr = traffic_of([[-200, 10, 30, 0], [200, 10, 30, 40]])  # 10 m/s
    got = detect(tr, square).records(tr)[0]
    assert len(got) == 1
    assert got[0]["zone"] == "sq"
    assert got[0]["t_enter"] == pytest.approx(15.0, abs=1e-3) and got[0]["t_exit"] == pytest.approx(25.0, abs=1e-3)


def test_between_samples_only_and_over_the_ceiling():
    """A corner clipped between two waypoints far outside is found; a segment above the ceiling is not."""
    circle = ZoneIndex.from_zones([enu_zone("c", ORIGIN, circle=(0.0, 0.0, 30.0), upper=60.0)], ORIGIN)
    tr = traffic_of([[-100, 20, 30, 0], [100, 20, 30, 5]], [[-100, 20, 61, 0], [100, 20, 61, 5]], tau=5.0)
    assert tr.points.shape[0] == 4  # one segment each, both ends 100 m from the circle
    inf, _ = detect(tr, circle).records(tr)
    assert [r["plan"] for r in inf] == ["p0"]
    half = math.sqrt(30 ** 2 - 20 ** 2)
    assert inf[0]["t_enter"] == pytest.approx((100 - half) / 40, abs=1e-9)
    # a climb through the floor of a raised zone: inside from the floor on
    raised = ZoneIndex.from_zones([enu_zone("r", ORIGIN, circle=(0.0, 0.0, 30.0), lower=40.0, upper=60.0)], ORIGIN)
    climb = traffic_of([[0, 0, 0, 0], [0, 0, 100, 10]], tau=10.0)
    (r,), _ = detect(climb, raised).records(climb)
    assert (r["t_enter"], r["t_exit"]) == pytest.approx((4.0, 6.0), abs=1e-9)


def test_tangent_is_no_infringement_and_hover_inside_is():
    circle = ZoneIndex.from_zones([enu_zone("c", ORIGIN, circle=(0.0, 0.0, 30.0))], ORIGIN)
    tr = traffic_of([[-100, 30, 30, 0], [100, 30, 30, 20]], [[0, 0, 30, 0], [0, 0, 30, 20]])
    inf, _ = detect(tr, circle).records(tr)
    assert [(r["plan"], r["t_enter"], r["t_exit"]) for r in inf] == [("p1", 0.0, 20.0)]


def test_concave_polygon_entered_twice_by_one_segment():
    u = [(-60, -10), (60, -10), (60, 40), (20, 40), (20, 0), (-20, 0), (-20, 40), (-60, 40)]
    idx = ZoneIndex.from_zones([enu_zone("u", ORIGIN, ring=u)], ORIGIN)
    tr = traffic_of([[-100, 20, 30, 0], [100, 20, 30, 20]], tau=20.0)
    inf, _ = detect(tr, idx).records(tr)
    assert [(round(r["t_enter"], 6), round(r["t_exit"], 6)) for r in inf] == [(4.0, 8.0), (12.0, 16.0)]


def test_file_zones_by_restriction_time_and_start(index):
    start = epoch("2026-12-15T10:00:00Z")  # a Tuesday

    def line(lon: float, lat: float, z: float = 30.0) -> np.ndarray:
        c = enu(lon, lat)
        return np.array([[c[0] - 400, c[1], z, 0.0], [c[0] + 400, c[1], z, 80.0]])

    tr = traffic_of(line(-3.0, 40.0), line(-2.99, 40.0, 50.0), line(-2.98, 40.0, 150.0), line(-2.97, 40.0),
                    line(-2.96, 40.0), line(-3.0, 39.99), line(-3.0, 40.01), line(-3.0, 40.01), line(-3.02, 40.0, 80.0))
    starts = [start] * 7 + [epoch("2026-12-14T11:59:20Z"), start]
    d = detect(tr, index, starts)
    inf, notices = d.records(tr)
    assert sorted((r["plan"], r["zone"]) for r in inf) == [
        ("p0", "T-RING"), ("p1", "T-CIRC-FT"), ("p7", "T-EXPIRED"), ("p8", "T-TWO")]
    assert sorted((r["plan"], r["zone"], r["restriction"]) for r in notices) == [
        ("p2", "T-AMSL", "REQ_AUTHORISATION"), ("p3", "T-COND", "CONDITIONAL")]
    # p8 at 80 m passes through both volumes of the wedding cake: one event, r 300 m
    (ev,) = [r for r in inf if r["plan"] == "p8"]
    assert ev["t_exit"] - ev["t_enter"] == pytest.approx(600 / 10, abs=0.05)
    # the zone ended at 12:00Z, 40 s after that start: only its last 10 s (inside from t = 30 s)
    (exp,) = [r for r in inf if r["plan"] == "p7"]
    assert (exp["t_enter"], exp["t_exit"]) == pytest.approx((30.0, 40.0), abs=1e-3)
    # plans without a start: only the zones that always apply
    no_start = detect(tr, index)
    assert sorted((r["plan"], r["zone"]) for r in no_start.records(tr)[0]) == [
        ("p0", "T-RING"), ("p1", "T-CIRC-FT"), ("p8", "T-TWO")]
    assert no_start.unchecked.tolist() == list(range(9))


def _oracle(tr: Traffic, index: ZoneIndex, starts: np.ndarray, dt: float) -> dict[tuple[int, int], float]:
    """Seconds each plan spends inside each zone while it applies, by dense sampling."""
    out: dict[tuple[int, int], float] = {}
    lo_t = float(np.nanmin(starts)) + tr.points[:, 3].min() - 10
    hi_t = float(np.nanmax(starts)) + tr.points[:, 3].max() + 10
    offs, w = index.windows(lo_t, hi_t)
    for p in range(tr.n_plans):
        wp = tr.plan_points(p)
        t = np.arange(wp[0, 3], wp[-1, 3], dt) + dt / 2
        xyz = np.stack([np.interp(t, wp[:, 3], wp[:, k]) for k in range(3)], axis=1)
        for v in range(index.n_volumes):
            z = int(index.vol_zone[v])
            if index.circle[v]:
                inside = np.hypot(xyz[:, 0] - index.center[v, 0], xyz[:, 1] - index.center[v, 1]) < index.radius[v]
            else:
                inside = shapely.contains_xy(index.polys[v], xyz[:, 0], xyz[:, 1])
            inside &= (xyz[:, 2] > index.z_lo[v]) & (xyz[:, 2] < index.z_hi[v])
            if not index.always[z]:
                ta = t + starts[p]
                act = np.zeros(t.shape, dtype=bool)
                for a, b in w[offs[z]:offs[z + 1]]:
                    act |= (ta >= a) & (ta < b)
                inside &= act
            key = (p, z)
            out[key] = out.get(key, np.zeros(t.shape, dtype=bool)) | inside
    return {k: float(v.sum() * dt) for k, v in out.items() if v.any()}


@pytest.mark.parametrize("seed", range(4))
def test_detection_equals_dense_sampling(seed):
    rng = np.random.default_rng(seed)
    width = 2000.0
    zones = random_zones(30, width, ORIGIN, rng, radius=(40.0, 250.0), height=(40.0, 120.0))
    # a third of the zones apply only in a window of the morning
    t0 = epoch("2026-12-15T10:00:00Z")
    from utm4d.zones import Period

    for k in range(0, 30, 3):
        a = t0 + float(rng.uniform(-30, 60))
        zones[k] = type(zones[k])(zones[k].id, zones[k].restriction, zones[k].volumes, (Period(a, a + float(rng.uniform(5, 40))),))
    idx = ZoneIndex.from_zones(zones, ORIGIN)
    plans = []
    for _ in range(25):
        a, b = rng.uniform(0, width, 2), rng.uniform(0, width, 2)
        za, zb = rng.uniform(0, 150, 2)
        dur = float(np.linalg.norm(b - a) / rng.uniform(5, 15)) + 1
        mid = (a + b) / 2 + rng.normal(0, 100, 2)
        plans.append([[a[0], a[1], za, 0], [mid[0], mid[1], (za + zb) / 2, dur / 2], [b[0], b[1], zb, dur]])
    tr = traffic_of(*plans)
    starts = t0 + rng.uniform(-20, 20, tr.n_plans)
    starts[::7] = np.nan  # no start: the permanent zones only
    pieces = merge_events(zone_pieces(tr.points, tr.owner, tr.offsets, starts, idx))
    got: dict[tuple[int, int], float] = {}
    for p, z, a, b in zip(pieces.plan.tolist(), pieces.zone.tolist(), pieces.t_enter.tolist(), pieces.t_exit.tolist()):
        got[(p, z)] = got.get((p, z), 0.0) + (b - a)
    with_start = np.isfinite(starts)
    oracle = _oracle(tr, idx, np.where(with_start, starts, 0.0), dt=0.01)
    oracle = {k: v for k, v in oracle.items() if with_start[k[0]] or idx.always[k[1]]}
    assert got.keys() == {k for k, v in oracle.items() if v > 0.02} | {k for k in got if oracle.get(k, 0) > 0}
    for k, v in oracle.items():
        assert got.get(k, 0.0) == pytest.approx(v, abs=0.03 + 1e-3 * v), k
