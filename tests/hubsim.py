"""Shared test helpers for the hub tests: simulated drones on a HubClient, subprocess clean-up."""

from __future__ import annotations

import asyncio
import subprocess
import time
from contextlib import asynccontextmanager

import numpy as np

from utm4d.hub import Authority, TokenStore
from utm4d.hub_client import HubClient
from utm4d.loadtest import interrupt
from utm4d.plans import Plan, plan_from_dict, position_at


TOKENS = {"hi": "token-of-hi-0123456789", "lo": "token-of-lo-0123456789", "x": "token-of-x-0123456789"}
PRIORITY = {"hi": 1, "lo": 0, "x": 1}  # what the authority grants (the tokens file's mapping form)


def authority(tokens: dict[str, str] = TOKENS) -> TokenStore:
    """The tests' tokens file in memory: each drone's token and the priority the authority grants."""
    return TokenStore(tokens={k: Authority(v, priority=PRIORITY.get(k)) for k, v in tokens.items()})


@asynccontextmanager
async def accepted_pair(hi_url: str, lo_url: str, hi_plan: Plan, lo_plan: Plan, lead_s: float = 1.5, **lo_options):
    """Drones "hi" and "lo" (the tests' tokens) linked to the hub URLs given, one plan epoch
    ``lead_s`` s ahead, both accepted: yields (hi client, lo client, hi SimDrone, lo SimDrone)."""
    epoch = time.time() + lead_s
    hi = HubClient(hi_url, hi_plan, TOKENS["hi"], epoch=epoch)
    lo = HubClient(lo_url, lo_plan, TOKENS["lo"], epoch=epoch, **lo_options)
    async with hi, lo:
        await hi.wait_accepted(10)
        await lo.wait_accepted(10)
        yield hi, lo, SimDrone(hi), SimDrone(lo)


class FakeConn:
    """A drone link without a socket, for in-process hub tests: records what the hub sends."""

    def __init__(self, name: str = "test"):
        self.peer, self.drone_id, self.sent = name, name, []
        self.closed = asyncio.Event()

    def send(self, msg) -> bool:
        self.sent.append(msg)
        return True


def register(hub, plan: Plan, epoch: float, conn: FakeConn, revision: int = 0):
    """Register ``plan`` on ``hub`` in-process, at its own priority and max speed (no authority)."""
    from utm4d import messages as m
    from utm4d.hub import Grant

    msg = m.Register(id=plan.id, token="t" * 16, epoch=epoch, plan=m.PlanBody.from_plan(plan), revision=revision)
    return hub.register(msg, plan, conn, Grant(int(plan.priority), float(plan.max_speed)))


class SimDrone:
    """Flies the client's current plan (perfect tracking, optionally late by `lag` s and displaced
    by `offset` m); logs (UNIX s, x, y, z). `silent` stops the telemetry but not the flight."""

    def __init__(self, client: HubClient, lag: float = 0.0, offset=(0.0, 0.0, 0.0)):
        self.client = client
        self.lag = lag
        self.offset = np.asarray(offset, float)
        self.silent = False
        self.log: list[tuple[float, float, float, float]] = []

    async def fly(self, until_t: float) -> None:
        c = self.client
        while True:
            now = time.time()
            t = now - c.epoch
            p = position_at(c.plan.waypoints, t - self.lag) + self.offset
            if not self.silent:
                c.update(t, p, [0.0, 0.0, 0.0], schedule_offset=self.lag)
            self.log.append((now, *p))
            if t > until_t:
                return
            await asyncio.sleep(0.05)


def flown_min_distance(a: SimDrone, b: SimDrone) -> float:
    """Smallest distance (m) between two simulated flights at the same instants: ``b``'s track
    interpolated at ``a``'s sample times where both flew (their loops need not tick together)."""
    la, lb = np.array(a.log), np.array(b.log)
    t = la[:, 0]
    both = (t >= lb[0, 0]) & (t <= lb[-1, 0])
    pb = np.stack([np.interp(t[both], lb[:, 0], lb[:, k]) for k in (1, 2, 3)], axis=1)
    return float(np.linalg.norm(la[both, 1:] - pb, axis=1).min())


def converging(drone_id: str, priority: int, point, bearing_deg: float, cross_t: float, speed: float = 5.0) -> Plan:
    """A straight line through ``point`` at plan time ``cross_t``, arriving from ``bearing_deg`` (deg
    from east, counter-clockwise), at ``speed`` m/s, 20 m up, 10 s beyond the point."""
    u = np.array([np.cos(np.radians(bearing_deg)), np.sin(np.radians(bearing_deg))])
    p = np.asarray(point, float)
    t = np.arange(0.0, cross_t + 10.0 + 1e-9, 1.0)
    xy = p[None, :] + u[None, :] * speed * (cross_t - t)[:, None]
    wp = np.column_stack([xy, np.full(t.shape, 20.0), t])
    return plan_from_dict({"id": drone_id, "priority": priority, "max_speed": 12.0, "waypoints": wp.tolist()})


def stop_processes(procs: list[subprocess.Popen]) -> None:
    """SIGINT every process still running, then kill what does not exit within 20 s."""
    for p in procs:
        interrupt(p)


def crossing_pair() -> tuple[Plan, Plan]:
    """Two drones at 4 m/s, 10 m up: ``hi`` (priority 1) flies east along y = 0 for 24 s; ``lo``
    (priority 0) flies parallel at y = 12 but dips to 2 m from hi at t = 16 s."""
    origin = {"lat": 37.41, "lon": -6.0, "alt": 0.0}
    hi = plan_from_dict({"id": "hi", "priority": 1, "max_speed": 4.0, "origin": origin,
                         "waypoints": [[10.0 * k, 0.0, 10.0, 4.0 * k] for k in range(7)]})
    lo = plan_from_dict({"id": "lo", "priority": 0, "max_speed": 4.0, "origin": origin,
                         "waypoints": [[0, 12, 10, 0], [30, 12, 10, 12], [40, 2, 10, 16], [50, 12, 10, 20],
                                       [60, 12, 10, 24]]})
    return hi, lo
