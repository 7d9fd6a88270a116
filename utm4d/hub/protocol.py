"""The drone protocol's hub side, whatever carries it (:mod:`utm4d.messages` in, replies out).

The WebSocket link (:mod:`utm4d.hub.link`) and the fast-time simulation's in-memory link
(:mod:`utm4d.simulation.hub_loop`) hand the same parsed messages to these two functions, so that a
simulated drone is registered, ranked, refused and revised by exactly the code a real one meets.
A connection is anything with ``peer`` (str), ``drone_id``, ``closed`` (an ``asyncio.Event``) and
``send(message) -> bool``.
"""

from __future__ import annotations

import logging
from typing import Any

from .. import messages as m
from ..plans import PlanError
from .service import Hub
from .state import Drone

log = logging.getLogger("utm4d.hub")


async def register(hub: Hub, msg: m.Register, conn: Any) -> tuple[m.Accepted | m.Rejected | None, Drone | None]:
    """A connection's first message: (the reply, the registered drone). The reply is
    :class:`m.Rejected` (and no drone) when the token, the plan or the authority refuse it, None
    when the registration is not yet recorded where the monitoring sees it (the drone retries:
    close the link with 1013), else :class:`m.Accepted`."""
    reason = hub.authenticate(msg, conn.peer)
    plan = granted = None
    if reason is None:
        try:
            plan = msg.plan.to_plan(msg.id)
        except PlanError as e:
            reason = f"bad plan: {e}"
        else:
            admitted = hub.admit(msg, plan)
            if isinstance(admitted, str):
                reason = admitted
            else:
                granted = admitted
        if reason is not None:
            log.warning("drone link %s: register as %s rejected: %s", conn.peer, msg.id, reason)
    if reason is not None or plan is None or granted is None:
        return m.Rejected(reason=reason or "rejected"), None
    conn.drone_id = msg.id
    d = hub.register(msg, plan, conn, granted)
    # write-ahead: an accepted plan is in the journal (unless the journal is failing: then the
    # drone is accepted all the same, counted and shown on /health; see docs/reliability.md);
    # a cluster gateway answers only once the shared state holds it, else asks for a retry
    if not await hub.confirm_registration(d):
        return None, d
    accepted = m.Accepted(
        id=d.id, revision=msg.revision, safety_distance=hub.config.safety_distance,
        tau=hub.config.tau, telemetry_period=hub.config.telemetry_period, hub_time=hub.clock.time(),
        priority=d.priority, max_speed=d.max_speed,
        overridden=[m.Override(**{k: o[k] for k in ("field", "declared", "applied", "why")}) for o in d.overridden],
    )
    return accepted, d


def receive(hub: Hub, conn: Any, drone_id: str, msg: Any) -> bool:
    """One message after the registration (telemetry, ack, ...), answered on ``conn`` when it is
    refused. False: the connection is superseded (a newer registration of the drone) or its drone
    forgotten, and should close."""
    d = hub.drones.get(drone_id)
    if d is None or d.conn is not conn:
        return False
    if isinstance(msg, m.Telemetry):
        if msg.id is not None and msg.id != drone_id:
            hub.bad_messages += 1
            log.warning("drone link %s (%s): telemetry for %r refused", conn.peer, drone_id, msg.id)
            conn.send(m.Error(code="forbidden", message="telemetry only for the registered drone", ref="telemetry"))
            return True
        err = hub.telemetry(d, msg)
        if err is not None:
            hub.bad_messages += 1
            log.warning("drone link %s (%s): telemetry refused: %s", conn.peer, drone_id, err.message)
            conn.send(err)
    elif isinstance(msg, m.Ack):
        err = hub.ack(d, msg)
        if err is not None:
            hub.bad_messages += 1
            log.warning("drone link %s (%s): %s", conn.peer, drone_id, err.message)
            conn.send(err)
    elif isinstance(msg, m.Register):
        hub.bad_messages += 1
        log.warning("drone link %s (%s): register on a registered link refused", conn.peer, drone_id)
        conn.send(m.Error(code="state", message="already registered on this link", ref="register"))
    elif isinstance(msg, m.Error):
        log.warning("drone link %s (%s): drone reports %s: %s", conn.peer, drone_id, msg.code, msg.message)
    return True
