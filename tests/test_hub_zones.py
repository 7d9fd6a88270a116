"""UAS geographical zones in the hub: a zone published mid-flight revises the drones that cross it
(outside the freeze window), a plan starting inside one is refused, a drone reported inside one
raises an alert, PUT / GET /zones, the watched file."""

from __future__ import annotations

import json
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from hubsim import FakeConn, authority, register
from utm4d import messages as m
from utm4d.hub import DroneSnapshot, Hub, HubConfig, monitoring_cycle
from utm4d.hub.api import create_app
from utm4d.hub.state import Sample
from utm4d.hub.zones import HubZones
from utm4d.plans import Origin, Plan, position_at, resample
from utm4d.zones import ZoneIndex, detect_zones
from utm4d.zones.load import Period
from utm4d.zones.synthetic import enu_zone

ROOT = Path(__file__).resolve().parents[1]
ORIGIN = Origin(lat=37.41, lon=-6.0, alt=0.0)
CFG = dict(safety_distance=10.0, tau=5.0, horizon=80.0, margin=2.0)


def east(drone_id: str = "lo", t0: float = 0.0, priority: int = 0) -> Plan:
    """East along y = 0 at 10 m/s from x = -300 (hub time = plan time + t0)."""
    wp = resample(np.array([[-300.0, 0.0, 30.0, 0.0], [300.0, 0.0, 30.0, 60.0]]), 5.0)
    wp[:, 3] += t0
    return Plan(drone_id, priority, 20.0, wp, ORIGIN)


def square(ident: str = "NEW", half: float = 40.0, periods=None):
    kw = {} if periods is None else {"periods": periods}
    return enu_zone(ident, ORIGIN, ring=[(-half, -half), (half, -half), (half, half), (-half, half)], upper=120.0, **kw)


def infringements(wp: np.ndarray, zones, t_ref: float = 0.0) -> list:
    idx = ZoneIndex.from_zones(zones, ORIGIN)
    return detect_zones(wp, np.zeros(wp.shape[0], dtype=np.int64), np.array([0, wp.shape[0]]),
                        np.array([t_ref]), idx).records(type("T", (), {"ids": ["x"]}))[0]


def test_cycle_revises_a_drone_through_a_zone_and_keeps_the_freeze_window():
    cfg = HubConfig(**CFG)
    plan = east()
    zones = [square()]
    snaps = [DroneSnapshot("lo", 0, 20.0, plan.waypoints, 0.0, None, True)]
    res = monitoring_cycle(snaps, 5.0, cfg, (ZoneIndex.from_zones(zones, ORIGIN), 0.0))
    assert list(res.revised) == [0] and res.zone_infringements == [] and res.zone_unresolved == []
    new = res.revised[0]
    assert infringements(new, zones) == []
    # out of the zone grown by delta + margin (12 m), and unchanged within the freeze window
    t = np.arange(new[0, 3], new[-1, 3], 0.01)
    p = position_at(new, t)
    inside = (np.abs(p[:, 0]) < 40 + 12 - 0.05) & (np.abs(p[:, 1]) < 40 + 12 - 0.05)
    assert not inside.any()
    due = t < 5.0 + cfg.freeze_s
    np.testing.assert_allclose(p[due], position_at(plan.waypoints, t[due]), atol=1e-9)
    speed = np.linalg.norm(np.diff(new[:, :3], axis=0), axis=1) / np.diff(new[:, 3])
    assert speed.max() <= 20.0 * 1.05
    # without zones: nothing to do for one drone
    assert monitoring_cycle(snaps, 5.0, cfg).revised == {}


def test_a_zone_that_applies_later_or_ended_is_ignored():
    cfg = HubConfig(**CFG)
    t_ref = 1_800_000_000.0
    snaps = [DroneSnapshot("lo", 0, 20.0, east().waypoints, 0.0, None, True)]
    for period in (Period(t_ref + 100, t_ref + 200), Period(t_ref - 100, t_ref + 20)):
        res = monitoring_cycle(snaps, 0.0, cfg, (ZoneIndex.from_zones([square(periods=[period])], ORIGIN), t_ref))
        assert res.revised == {}, period


def test_stuck_in_the_freeze_window_is_reported():
    cfg = HubConfig(**CFG)
    snaps = [DroneSnapshot("lo", 0, 20.0, east().waypoints, 0.0, None, True)]
    # the drone reaches the zone at t = 26 s; at t = 22 s it is within the 10 s freeze window
    res = monitoring_cycle(snaps, 22.0, cfg, (ZoneIndex.from_zones([square()], ORIGIN), 0.0))
    assert [(k, z) for k, z, _, _ in res.zone_infringements] == [(0, "NEW")]
    assert [(k, z) for k, z, _ in res.zone_unresolved] == [(0, "NEW")]


async def test_zone_published_mid_flight_revises_the_drone(tmp_path):
    """Through the API as an operator would: PUT /zones with an ED-269 document while a drone flies
    towards the area; the next cycle sends it a revision that keeps out of it."""
    hub = Hub(HubConfig(**CFG), authority())
    plan = east()
    conn = FakeConn("lo")
    d = register(hub, plan, time.time() + 5.0, conn)  # plan t = 0 in 5 s: it reaches x = -40 at t = 26 s
    await hub.cycle()
    assert [msg for msg in conn.sent if isinstance(msg, m.PlanRevision)] == []
    doc = json.loads((ROOT / "flightplans" / "zones" / "zones.ed269.json").read_text())
    doc["features"] = [f for f in doc["features"] if f["identifier"] == "EX-POLY"]  # 120 m square at the origin
    transport = httpx.ASGITransport(app=create_app(hub))
    async with httpx.AsyncClient(transport=transport, base_url="http://hub") as client:
        bad = json.loads(json.dumps(doc))
        bad["features"][0]["geometry"][0]["horizontalProjection"]["type"] = "Hexagon"
        r = await client.put("/zones", json=bad)
        assert r.status_code == 422 and "feature 0 (EX-POLY): geometry[0].horizontalProjection" in r.json()["detail"]
        assert hub.zones.zones == []
        r = await client.put("/zones", json=doc)
        assert r.status_code == 200 and r.json()["prohibited"] == 1
        await hub.cycle()
        revs = [msg for msg in conn.sent if isinstance(msg, m.PlanRevision)]
        assert len(revs) == 1
        new = np.asarray(revs[0].waypoints, float)
        assert infringements(new, [z for z in hub.zones.zones], d.epoch) == []
        view = (await client.get("/zones")).json()
        assert view["count"] == 1 and view["volumes"][0]["zone"] == "EX-POLY" and view["volumes"][0]["active"]
        xs = [p[0] for p in view["volumes"][0]["outline"]]
        assert min(xs) == pytest.approx(-60.0, abs=1.0) and max(xs) == pytest.approx(60.0, abs=1.0)


def test_a_plan_taking_off_inside_a_zone_is_refused():
    hub = Hub(HubConfig(**CFG), authority())
    hub.zones.replace([square(half=400.0)], "test")
    plan = east("lo")
    msg = m.Register(id="lo", token="token-of-lo-0123456789", epoch=time.time() + 30, plan=m.PlanBody.from_plan(plan))
    why = hub.admit(msg, plan)
    assert isinstance(why, str) and "waypoints[0]: inside prohibited zone NEW" in why
    hub.zones.replace([square(half=40.0)], "test")  # only crossed: accepted, revised by the cycle
    assert not isinstance(hub.admit(msg, plan), str)


def test_a_drone_reported_inside_a_zone_raises_an_alert():
    hub = Hub(HubConfig(**CFG), authority())
    plan = east()
    d = register(hub, plan, time.time(), FakeConn("lo"))
    hub.origin = ORIGIN
    hub.zones.replace([square()], "test")
    now = hub.now()
    d.sample = Sample(time=now, position=np.array([0.0, 0.0, 30.0]), velocity=np.zeros(3), schedule_offset=0.0, revision=0)
    hub._update_status(now)
    alerts = [e for e in hub.events if e["kind"] == "entered_prohibited_zone"]
    assert len(alerts) == 1 and alerts[0]["zones"] == ["NEW"]
    hub.live.tick(publish=False)  # the live page shows it among its events
    shown = [json.loads(f) for f in hub.view_bus.backlog]
    assert [(f["kind"], f["drones"], f["data"]["zones"]) for f in shown if "zone" in f["kind"]] == [
        ("entered_prohibited_zone", ["lo"], ["NEW"])]
    hub._update_status(now)  # once per entry
    assert len([e for e in hub.events if e["kind"] == "entered_prohibited_zone"]) == 1
    d.sample = Sample(time=now, position=np.array([100.0, 0.0, 30.0]), velocity=np.zeros(3), schedule_offset=0.0, revision=0)
    hub._update_status(now)
    assert hub.events[-1]["kind"] == "left_prohibited_zone"


def test_watched_file_replaces_the_zones(tmp_path):
    doc = json.loads((ROOT / "flightplans" / "zones" / "zones.ed269.json").read_text())
    f = tmp_path / "zones.json"
    f.write_text(json.dumps(doc))
    hz = HubZones([f])
    assert len(hz.zones) == 6 and hz.version == 1
    assert not hz.reload_if_changed()
    doc["features"] = doc["features"][:2]
    f.write_text(json.dumps(doc))
    import os

    os.utime(f, (time.time() + 5, time.time() + 5))
    assert hz.reload_if_changed() and len(hz.zones) == 2 and hz.version == 2
    f.write_text("{not json")
    os.utime(f, (time.time() + 10, time.time() + 10))
    assert not hz.reload_if_changed() and len(hz.zones) == 2  # a broken edit keeps the zones in force
