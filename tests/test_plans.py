"""Plan files: loading, validation errors, resampling, flat traffic arrays, atomic writing."""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from utm4d.plans import MIN_LAST_STEP, PlanError, Traffic, load_plans, position_at, resample, write_plans

ROOT = Path(__file__).resolve().parents[1]


def plan(id="a", wps=None, **kw):
    d = {"id": id, "priority": 0, "max_speed": 4.0}
    d["waypoints"] = wps if wps is not None else [[0, 0, 10, 0], [10, 0, 10, 5]]
    d.update(kw)
    return d


def write(tmp_path, name, doc):
    p = tmp_path / name
    p.write_text(json.dumps(doc) if name.endswith(".json") else yaml.safe_dump(doc))
    return p


def test_shipped_single_plan_is_the_papers():
    sc = load_plans([ROOT / "flightplans" / "single.yaml"])
    (p,) = sc.plans
    length = np.linalg.norm(np.diff(p.positions, axis=0), axis=1).sum()
    assert length == pytest.approx(100.0)
    assert p.times[-1] == 37.5 and p.max_speed == 4.0
    assert p.origin is not None and p.origin.lat == pytest.approx(37.41)


def test_mapping_and_list_waypoints_are_equivalent(tmp_path):
    a = write(tmp_path, "a.yaml", plan("a", [{"x": 0, "y": 1, "z": 2, "t": 0}, {"x": 3, "y": 4, "z": 5, "t": 6}]))
    b = write(tmp_path, "b.yaml", plan("b", [[0, 1, 2, 0], [3, 4, 5, 6]]))
    pa, pb = load_plans([a, b]).plans
    np.testing.assert_array_equal(pa.waypoints, pb.waypoints)
    assert pa.waypoints.dtype == np.float64


def test_scenario_json_and_directory(tmp_path):
    d = tmp_path / "plans"
    d.mkdir()
    write(d, "s.json", {"plans": [plan("a"), plan("b")], "params": {"delta": 10, "tau": 5}})
    write(d, "c.yml", plan("c"))
    sc = load_plans([d])
    assert [p.id for p in sc.plans] == ["c", "a", "b"]
    assert sc.params.delta == 10 and sc.params.tau == 5


def test_start_and_origin_parsed(tmp_path):
    p = write(tmp_path, "p.yaml", plan(start="2026-12-13T10:00:00Z", origin={"lat": 1, "lon": 2, "alt": 3}))
    (pl,) = load_plans([p]).plans
    assert pl.start.year == 2026 and pl.start.utcoffset().total_seconds() == 0
    assert pl.origin.alt == 3


BAD = [
    (plan(wps=[[0, 0, 0, 0]]), "waypoints", "at least 2"),
    (plan(wps=[[0, 0, 0, 0], [1, 0, 0, 0]]), "waypoints[1].t", "not after"),
    (plan(wps=[[0, 0, 0, 0], [1, 0, 0, 5], [2, 0, 0, 4]]), "waypoints[2].t", "not after"),
    (plan(wps=[[0, 0, 0, 0], [float("nan"), 0, 0, 5]]), "waypoints[1].x", "not finite"),
    (plan(wps=[[0, 0, 0, 0], [1, 0, float("inf"), 5]]), "waypoints[1].z", "not finite"),
    (plan(wps=[[0, 0, 0, 0], [100, 0, 0, 5]]), "waypoints[1]", "max_speed"),
    (plan(wps=[{"x": 0, "y": 0, "z": 0, "t": 0}, {"x": 1, "y": 0, "z": 0, "t": 5, "w": 1}]), "waypoints[1]", "unknown key"),
    (plan(wps=[[0, 0, 0, 0], [1, 0, 0]]), "waypoints[1]", "expected"),
    (plan(wps=[[0, 0, 0, 0], [1, "x", 0, 3]]), "waypoints[1].y", "not a number"),
    (plan(colour="red"), "colour", "unknown key"),
    (plan(id="a b"), "id", "A-Za-z0-9"),
    (plan(max_speed=-1), "max_speed", "greater than 0"),
]


@pytest.mark.parametrize("doc,field,words", BAD)
def test_bad_plan_is_one_line_naming_file_plan_field(tmp_path, doc, field, words):
    path = write(tmp_path, "bad.yaml", {"plans": [plan("ok"), doc]})
    with pytest.raises(PlanError) as e:
        load_plans([path])
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: plan ")
    assert f": {field}: " in msg and words in msg
    assert e.value.field == field


def test_duplicate_ids_across_files(tmp_path):
    a = write(tmp_path, "a.yaml", plan("dup"))
    b = write(tmp_path, "b.yaml", plan("dup"))
    with pytest.raises(PlanError, match=r"b.yaml: plan dup: id: duplicate id \(first in .*a.yaml\)"):
        load_plans([a, b])


def test_missing_file_and_syntax_error(tmp_path):
    with pytest.raises(PlanError, match="no such file"):
        load_plans([tmp_path / "nope.yaml"])
    bad = tmp_path / "x.yaml"
    bad.write_text("id: [unclosed\n")
    with pytest.raises(PlanError, match="x.yaml: syntax: "):
        load_plans([bad])


def test_resample_keeps_phase_and_final_waypoint():
    wp = np.array([[0, 0, 0, 1.5], [10, 0, 0, 4.0], [10, 20, 0, 13.0]])
    r = resample(wp, 5.0)
    np.testing.assert_allclose(r[:, 3], [1.5, 6.5, 11.5, 13.0])
    np.testing.assert_allclose(r[0], wp[0])
    np.testing.assert_allclose(r[-1], wp[-1])
    np.testing.assert_allclose(r[1, :3], [10, 20 * 2.5 / 9, 0])


def test_resample_merges_a_sliver_of_a_final_step():
    # 30.0048 s at tau 5: not a 4.8 ms last step (it made a two-plan crossing unresolvable)
    wp = np.array([[0, 0, 20, 0.0], [0, 300, 20, 30.0048]])
    r = resample(wp, 5.0)
    np.testing.assert_allclose(r[:, 3], [0, 5, 10, 15, 20, 25, 30.0048])
    np.testing.assert_allclose(r[:, :3], position_at(wp, r[:, 3]))
    assert resample(np.array([[0, 0, 0, 0.0], [1, 0, 0, 1.0]]), 5.0).shape[0] == 2  # short plans keep both ends


def test_resample_identity_when_already_spaced():
    wp = np.array([[0, 0, 0, 2.0], [1, 0, 0, 7.0], [2, 0, 0, 12.0]])
    np.testing.assert_array_equal(resample(wp, 5.0), wp)


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.floats(0.1, 20), min_size=1, max_size=8),
    st.floats(-100, 100),
    st.floats(0.5, 10),
)
def test_resample_lies_on_the_plan(gaps, t0, tau):
    t = t0 + np.concatenate([[0], np.cumsum(gaps)])
    rng = np.random.default_rng(len(gaps))
    wp = np.column_stack([rng.normal(size=(t.size, 3)) * 10, t])
    r = resample(wp, tau)
    assert r[0, 3] == pytest.approx(t[0]) and r[-1, 3] == pytest.approx(t[-1])
    steps = np.diff(r[:, 3])
    assert np.all(steps > 0)
    np.testing.assert_allclose(steps[:-1], tau, rtol=1e-9, atol=1e-9)
    if steps.size > 1:  # the final remainder: never a sliver, at most tau + MIN_LAST_STEP tau
        assert MIN_LAST_STEP * tau - 1e-9 <= steps[-1] < (1 + MIN_LAST_STEP) * tau + 1e-9
    else:
        assert steps[-1] <= (1 + MIN_LAST_STEP) * tau + 1e-9
    np.testing.assert_allclose(r[:, :3], position_at(wp, r[:, 3]), atol=1e-9)


def test_traffic_arrays(tmp_path):
    a = write(tmp_path, "a.yaml", plan("a", [[0, 0, 0, 0], [10, 0, 0, 10]], priority=2))
    b = write(tmp_path, "b.yaml", plan("b", [[0, 0, 0, 0], [10, 0, 0, 5], [20, 0, 0, 10]]))
    tr = Traffic.from_plans(load_plans([a, b]).plans, tau=5.0)
    assert tr.ids == ["a", "b"]
    np.testing.assert_array_equal(tr.offsets, [0, 3, 6])
    np.testing.assert_array_equal(tr.owner, [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(tr.priority, [2, 0])
    np.testing.assert_array_equal(tr.local_index(np.array([4, 2])), [1, 2])
    np.testing.assert_allclose(tr.plan_points(0)[1], [5, 0, 0, 5])


def test_write_plans_round_trip(tmp_path):
    src = write(tmp_path, "a.yaml", plan("a", start="2026-12-13T10:00:00Z", origin={"lat": 1, "lon": 2, "alt": 0}))
    (p,) = load_plans([src]).plans
    out = tmp_path / "out"
    (dest,) = write_plans([p], out)
    assert dest == out / "a.yaml"
    (q,) = load_plans([dest]).plans
    np.testing.assert_allclose(q.waypoints, p.waypoints)
    assert (q.start, q.origin, q.priority, q.max_speed) == (p.start, p.origin, p.priority, p.max_speed)
    assert sorted(f.name for f in out.iterdir()) == ["a.yaml"]  # no temporary files left


def test_large_scenario_loads_fast_path(tmp_path):
    rng = np.random.default_rng(0)
    plans = [
        plan(f"u{i}", np.column_stack([rng.uniform(0, 1, (21, 3)), np.arange(21) * 5.0]).tolist())
        for i in range(2000)
    ]
    path = write(tmp_path, "big.json", {"plans": plans})
    sc = load_plans([path])
    assert len(sc.plans) == 2000 and sc.plans[-1].waypoints.shape == (21, 4)
