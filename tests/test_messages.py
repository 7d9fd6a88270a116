"""The drone link protocol: parsing, validation and the error codes the hub answers with."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from utm4d import messages as m
from utm4d.plans import PlanError, plan_from_dict

WP = [[0.0, 0.0, 10.0, 0.0], [10.0, 0.0, 10.0, 5.0], [20.0, 0.0, 10.0, 10.0]]


def register(**kw):
    d = {"v": 1, "type": "register", "id": "uav0", "token": "secret-token", "epoch": 1.7e9,
         "plan": {"priority": 1, "max_speed": 4.0, "waypoints": WP}}
    d.update(kw)
    return d


def test_round_trip_every_message():
    msgs = [
        m.Register(id="uav0", token="t0k3n-xyz", epoch=1.7e9, plan=m.PlanBody(max_speed=4.0, waypoints=WP)),
        m.Telemetry(time=1.7e9, position=[1, 2, 3], velocity=[0, 0, 0], schedule_offset=-0.2, revision=3),
        m.Ack(revision=2),
        m.Error(code="schema", message="x"),
    ]
    for msg in msgs:
        assert m.parse_drone_message(m.dump(msg)) == msg
    reason = m.RevisionReason(
        conflicts=[m.ConflictRef(conflict_id=1, other="uav1", t=15.0, time=1.7e9 + 15, distance=3.2, other_priority=1)],
        safety_distance=10.0, margin=1.5, detected_at=1.7e9,
    )
    hub_msgs = [
        m.Accepted(id="uav0", revision=0, safety_distance=10.0, tau=5.0, telemetry_period=0.5, hub_time=1.7e9),
        m.Rejected(reason="unknown drone id or bad token"),
        m.PlanRevision(id="uav0", revision=1, waypoints=WP, reason=reason, issued_at=1.7e9),
    ]
    for msg in hub_msgs:
        back = m.parse_hub_message(m.dump(msg))
        assert back == msg
        assert json.loads(m.dump(msg))["v"] == m.PROTOCOL_VERSION


def test_register_plan_validated_by_plans_module():
    msg = m.parse_drone_message(json.dumps(register()))
    assert isinstance(msg, m.Register)
    plan = msg.plan.to_plan(msg.id)
    assert plan.id == "uav0" and plan.priority == 1
    np.testing.assert_array_equal(plan.waypoints, np.array(WP))
    bad = register(plan={"max_speed": 4.0, "waypoints": [WP[0], WP[2], WP[1]]})
    with pytest.raises(PlanError, match=r"plan uav0: waypoints\[2\]\.t"):
        m.parse_drone_message(json.dumps(bad)).plan.to_plan("uav0")
    too_fast = register(plan={"max_speed": 1.0, "waypoints": WP})
    with pytest.raises(PlanError, match=r"max_speed"):
        m.parse_drone_message(json.dumps(too_fast)).plan.to_plan("uav0")


def test_plan_body_from_plan_round_trip():
    plan = plan_from_dict({"id": "a", "priority": 2, "max_speed": 3.0, "waypoints": WP,
                           "origin": {"lat": 37.41, "lon": -6.0, "alt": 5.0}})
    body = m.PlanBody.from_plan(plan)
    again = body.to_plan("a")
    assert again.priority == 2 and again.origin == plan.origin
    np.testing.assert_array_equal(again.waypoints, plan.waypoints)


@pytest.mark.parametrize(
    "text, code",
    [
        ("{not json", "malformed"),
        ("[1, 2]", "schema"),
        ('"register"', "schema"),
        (json.dumps({"v": 2, "type": "ack", "revision": 1}), "version"),
        (json.dumps({"v": 1, "type": "launch_missiles"}), "schema"),
        (json.dumps({"v": 1, "type": "ack"}), "schema"),  # missing revision
        (json.dumps({"v": 1, "type": "ack", "revision": -1}), "schema"),
        (json.dumps({"v": 1, "type": "ack", "revision": 1, "extra": 0}), "schema"),
        (json.dumps({"type": "telemetry", "time": 1, "position": [0, 0], "velocity": [0, 0, 0]}), "schema"),
        ('{"v": 1, "type": "telemetry", "time": 1, "position": [NaN, 0, 0], "velocity": [0, 0, 0]}', "schema"),
        ('{"v": 1, "type": "telemetry", "time": Infinity, "position": [0, 0, 0], "velocity": [0, 0, 0]}', "schema"),
        (json.dumps(register(id="bad id!")), "schema"),
        (json.dumps(register(token="")), "schema"),
        (json.dumps(register(plan={"max_speed": 4.0, "waypoints": [WP[0]]})), "schema"),
        (json.dumps(register(plan={"max_speed": 4.0, "waypoints": [[0, 0, 0]] * 3})), "schema"),
        (json.dumps(register(plan={"max_speed": -1.0, "waypoints": WP})), "schema"),
        ("x" * (m.MAX_MESSAGE_BYTES + 1), "malformed"),
    ],
)
def test_bad_drone_messages_get_an_error_code(text, code):
    with pytest.raises(m.ProtocolError) as ei:
        m.parse_drone_message(text)
    assert ei.value.code == code
    err = ei.value.to_error()
    assert err.code == code and "\n" not in err.message


def test_error_names_the_field():
    with pytest.raises(m.ProtocolError, match=r"telemetry\.position"):
        m.parse_drone_message(json.dumps({"v": 1, "type": "telemetry", "time": 1, "position": [0], "velocity": [0, 0, 0]}))


def test_hub_messages_are_not_drone_messages():
    acc = m.Accepted(id="a", revision=0, safety_distance=1, tau=1, telemetry_period=0.5, hub_time=0)
    with pytest.raises(m.ProtocolError):
        m.parse_drone_message(m.dump(acc))
    with pytest.raises(m.ProtocolError):
        m.parse_hub_message(json.dumps(register()))


@settings(max_examples=200, deadline=None)
@given(st.one_of(st.binary(max_size=200), st.text(max_size=200),
                 st.recursive(st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=10),
                              lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=5),
                              max_leaves=20).map(lambda o: json.dumps(o, allow_nan=True))))
def test_parser_only_raises_protocol_error(data):
    for parse in (m.parse_drone_message, m.parse_hub_message):
        try:
            parse(data)
        except m.ProtocolError:
            pass
