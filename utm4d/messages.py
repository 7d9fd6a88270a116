"""The drone link protocol (paper Fig. 4, UAV <-> UTM): versioned JSON messages as pydantic v2 models.

One WebSocket per drone at ``/ws/drone``; every message is one JSON object with ``v`` (protocol
version, :data:`PROTOCOL_VERSION`) and ``type``. Frames: positions and velocities are local ENU
(metres, m/s) in the frame of the drone's own plan (its ``origin``); wall-clock instants are UNIX
seconds (``time``, ``epoch``); waypoint times ``t`` are plan seconds, i.e. ``epoch + t`` is the
wall-clock instant of a waypoint. See ``docs/protocol.md``.

drone -> hub: ``register``, ``telemetry``, ``ack``, ``error``
hub -> drone: ``accepted``, ``rejected``, ``plan_revision``, ``error``
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from .plans import ID_PATTERN, Origin, Plan, plan_from_dict

PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 1 << 20  # 1 MiB: a 10 000-waypoint plan is ~0.5 MB of JSON
MAX_WAYPOINTS = 10_000
# Absurd-value bounds (issue 6): anything outside is refused with a `schema` error before it reaches
# the hub's state. ENU coordinates and plan times beyond these are nonsense for a U-space flight.
MAX_COORD = 1.0e6  # m from the plan's origin (1000 km)
MAX_PLAN_TIME = 1.0e6  # s of plan time (~11.6 days)
MAX_SPEED = 300.0  # m/s, for max_speed and each velocity component

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Coord = Annotated[float, Field(allow_inf_nan=False, ge=-MAX_COORD, le=MAX_COORD)]
Speed = Annotated[float, Field(allow_inf_nan=False, ge=-MAX_SPEED, le=MAX_SPEED)]
Vec3 = Annotated[list[Coord], Field(min_length=3, max_length=3)]
Velocity = Annotated[list[Speed], Field(min_length=3, max_length=3)]
Waypoint = Annotated[list[Coord], Field(min_length=4, max_length=4)]  # MAX_PLAN_TIME == MAX_COORD
UnixTime = Annotated[float, Field(allow_inf_nan=False, ge=0.0, le=1.0e10)]  # s
DroneId = Annotated[str, Field(min_length=1, max_length=64, pattern=ID_PATTERN.pattern)]
Revision = Annotated[int, Field(ge=0, le=2**53)]


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    v: Literal[1] = PROTOCOL_VERSION


class PlanBody(BaseModel):
    """A plan as carried on the link: the file form with waypoints as ``[x, y, z, t]`` lists."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    priority: int = Field(default=0, ge=-(2**31), le=2**31 - 1)
    max_speed: FiniteFloat = Field(gt=0, le=MAX_SPEED)
    origin: Origin | None = None
    waypoints: Annotated[list[Waypoint], Field(min_length=2, max_length=MAX_WAYPOINTS)]

    def to_plan(self, drone_id: str) -> Plan:
        """Validated :class:`Plan` (times increasing, speeds feasible). Raises :class:`PlanError`."""
        d: dict[str, Any] = {
            "id": drone_id,
            "priority": self.priority,
            "max_speed": self.max_speed,
            "waypoints": self.waypoints,
        }
        if self.origin is not None:
            d["origin"] = self.origin.model_dump()
        return plan_from_dict(d, file="<register>")

    @classmethod
    def from_plan(cls, plan: Plan) -> "PlanBody":
        return cls(
            priority=int(plan.priority),
            max_speed=float(plan.max_speed),
            origin=plan.origin,
            waypoints=np.asarray(plan.waypoints, dtype=float).tolist(),
        )


# ---------------------------------------------------------------------------------------------
# drone -> hub


class Register(_Msg):
    """First message on a connection. ``epoch``: UNIX time (s) of plan time t = 0.

    ``revision`` is the plan revision the drone flies (0 = its original plan); on a reconnect it
    sends its current plan and revision so the hub can carry on from there.
    """

    type: Literal["register"] = "register"
    id: DroneId
    token: Annotated[str, Field(min_length=1, max_length=256)]
    epoch: UnixTime
    plan: PlanBody
    revision: Revision = 0


class Telemetry(_Msg):
    """A state sample, sent at >= 2 Hz. ``schedule_offset`` s: > 0 = behind schedule (late)."""

    type: Literal["telemetry"] = "telemetry"
    time: UnixTime  # UNIX s of the sample
    position: Vec3  # ENU m, plan frame
    velocity: Velocity  # ENU m/s
    schedule_offset: Annotated[float, Field(allow_inf_nan=False, ge=-MAX_PLAN_TIME, le=MAX_PLAN_TIME)] = 0.0  # s
    revision: Revision = 0  # plan revision in use
    id: DroneId | None = None  # optional; if given it must be the registered id
    # False: on the ground (or not yet in the airspace). Before its plan starts such a drone is
    # predicted on its plan only (not where it waits), and the hub may hold it there (start later)
    in_air: bool = True


class Ack(_Msg):
    """Reply to a ``plan_revision``: ``accepted`` false with ``detail`` if the drone refused it."""

    type: Literal["ack"] = "ack"
    revision: Revision
    accepted: bool = True
    detail: Annotated[str, Field(max_length=500)] = ""


class Error(_Msg):
    """Either direction: something in a received message was wrong. ``ref``: its type, if known."""

    type: Literal["error"] = "error"
    code: Literal[
        "malformed", "schema", "version", "unauthorized", "forbidden", "bad_plan", "state", "rate_limited", "internal"
    ]
    message: Annotated[str, Field(max_length=1000)]
    ref: str | None = None


# ---------------------------------------------------------------------------------------------
# hub -> drone


class Override(BaseModel):
    """A declared value the hub replaced with the authority's (``field``: priority or max_speed)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    field: Literal["priority", "max_speed"]
    declared: float
    applied: float
    why: Annotated[str, Field(max_length=200)] = ""


class Accepted(_Msg):
    """Registration accepted: the plan is cleared for flight. ``revision``: the revision the hub now
    holds for this drone; ``priority`` / ``max_speed`` (m/s): what the hub flies it at (the
    authority's, see :mod:`utm4d.hub.auth`), ``overridden``: what it changed from the declaration."""

    type: Literal["accepted"] = "accepted"
    id: DroneId
    revision: Revision
    safety_distance: FiniteFloat  # m
    tau: FiniteFloat  # s
    telemetry_period: FiniteFloat  # s, send telemetry at least this often
    hub_time: FiniteFloat  # UNIX s
    priority: int | None = None
    max_speed: FiniteFloat | None = None
    overridden: list[Override] = []


class Rejected(_Msg):
    """Registration refused; the hub closes the socket after sending it."""

    type: Literal["rejected"] = "rejected"
    reason: str


class ConflictRef(BaseModel):
    """One conflict behind a revision: with whom, when (plan time of this drone, s), how close."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    conflict_id: int
    other: DroneId
    t: FiniteFloat  # s, plan time of this drone at the conflicting waypoint
    time: FiniteFloat  # UNIX s
    distance: FiniteFloat  # m, estimated separation before resolution
    other_priority: int


class RevisionReason(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    conflicts: list[ConflictRef]
    safety_distance: FiniteFloat  # m
    margin: FiniteFloat  # m, tracking margin added to the safety distance
    detected_at: FiniteFloat  # UNIX s of the monitoring cycle


class PlanRevision(_Msg):
    """A new plan for this drone: the whole plan (plan time), replacing the one flown."""

    type: Literal["plan_revision"] = "plan_revision"
    id: DroneId
    revision: Revision
    waypoints: Annotated[list[Waypoint], Field(min_length=2, max_length=MAX_WAYPOINTS)]
    reason: RevisionReason
    issued_at: FiniteFloat  # UNIX s


DroneMessage = Annotated[Union[Register, Telemetry, Ack, Error], Field(discriminator="type")]
HubMessage = Annotated[Union[Accepted, Rejected, PlanRevision, Error], Field(discriminator="type")]
_drone_adapter: TypeAdapter[Any] = TypeAdapter(DroneMessage)
_hub_adapter: TypeAdapter[Any] = TypeAdapter(HubMessage)


class ProtocolError(ValueError):
    """A message that cannot be accepted; ``code`` is the :class:`Error` code to answer with."""

    def __init__(self, code: str, message: str, ref: str | None = None):
        super().__init__(message)
        self.code = code
        self.ref = ref

    def to_error(self) -> Error:
        return Error(code=self.code, message=str(self)[:1000], ref=self.ref)  # type: ignore[arg-type]


def _parse(text: str | bytes, adapter: TypeAdapter[Any]) -> Any:
    if len(text) > MAX_MESSAGE_BYTES:
        raise ProtocolError("malformed", f"message of {len(text)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:  # the fast path (pydantic-core parses the JSON itself); any doubt takes the careful one
        return adapter.validate_json(text)
    except ValueError:
        pass
    try:
        raw = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ProtocolError("malformed", f"not JSON: {e.msg if hasattr(e, 'msg') else e}") from None
    if not isinstance(raw, dict):
        raise ProtocolError("schema", "expected a JSON object")
    kind = raw.get("type") if isinstance(raw.get("type"), str) else None
    if "v" in raw and raw["v"] != PROTOCOL_VERSION:
        raise ProtocolError("version", f"protocol version {raw['v']!r} not supported (want {PROTOCOL_VERSION})", kind)
    try:
        return adapter.validate_python(raw)
    except ValidationError as e:
        err = e.errors()[0]
        loc = ".".join(str(p) for p in err["loc"])
        raise ProtocolError("schema", f"{loc or 'message'}: {err['msg']}", kind) from None


def parse_drone_message(text: str | bytes) -> Register | Telemetry | Ack | Error:
    """Parse one drone -> hub frame. Raises :class:`ProtocolError` (never anything else)."""
    return _parse(text, _drone_adapter)


def parse_hub_message(text: str | bytes) -> Accepted | Rejected | PlanRevision | Error:
    """Parse one hub -> drone frame. Raises :class:`ProtocolError` (never anything else)."""
    return _parse(text, _hub_adapter)


def dump(msg: BaseModel) -> str:
    """The JSON text of a message (compact)."""
    return msg.model_dump_json()
