"""Structured traffic (issue 26): the way operators fly, not random legs.

Three generators, each seeded and deterministic, each returning flat :class:`~utm4d.plans.Traffic`
arrays (ENU m, s) with waypoints every ``tau`` s:

- :func:`corridor_traffic`: drones on straight corridors that all cross at the centre (4 lines
  at 0, 45, 90 and 135 degrees), half flying each way, at one cruise altitude, cruise speeds drawn
  in a range (8-12 m/s by default), departures uniform over a window;
- :func:`depot_traffic`: deliveries from one pad, one every ~``interval`` s: each climbs out of the
  pad, cruises to a customer, lands, takes off again and lands back on the pad;
- :func:`mixed_speed_traffic`: random straight legs, like the density battery, but each drone at
  its own cruise speed (2-18 m/s by default), in a 4 km box by default.

The depot also returns its :class:`Pad` (where take-offs and landings share one point).
"""

from __future__ import annotations

import numpy as np

from .deconfliction.pads import Pad
from .kinematics import HEADROOM, PX4_MPC_Z_VEL_MAX_DN, PX4_MPC_Z_VEL_MAX_UP
from .plans import Traffic

CORRIDOR_HEADINGS = (0.0, 45.0, 90.0, 135.0)  # deg (from east, counter-clockwise)


def _ids(prefix: str, n: int) -> list[str]:
    width = len(str(max(n - 1, 0)))
    return [f"{prefix}{i:0{width}d}" for i in range(n)]


def _traffic(ids: list[str], max_speed: np.ndarray, plans: list[np.ndarray], priority: np.ndarray | None = None) -> Traffic:
    n = len(plans)
    counts = np.array([p.shape[0] for p in plans], dtype=np.int64)
    offsets = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    return Traffic(
        ids=ids,
        priority=np.zeros(n, dtype=np.int64) if priority is None else priority,
        max_speed=np.asarray(max_speed, dtype=float),
        points=np.ascontiguousarray(np.concatenate(plans) if plans else np.empty((0, 4))),
        owner=np.repeat(np.arange(n, dtype=np.int64), counts),
        offsets=offsets,
    )


def _sample(knots: np.ndarray, tau: float) -> np.ndarray:
    """A polyline with times (k, 4) sampled every ``tau`` s from its first time, last knot kept."""
    t = knots[:, 3]
    ts = np.arange(t[0], t[-1] - 1e-9, tau)
    ts = np.append(ts, t[-1])
    out = np.empty((ts.shape[0], 4))
    for a in range(3):
        out[:, a] = np.interp(ts, t, knots[:, a])
    out[:, 3] = ts
    return out


def corridor_traffic(n: int, seed: int = 0, *, half_length: float = 2500.0, altitude: float = 60.0,
                     speeds: tuple[float, float] = (8.0, 12.0), max_speed: float = 15.0,
                     window: float = 300.0, tau: float = 5.0,
                     headings: tuple[float, ...] = CORRIDOR_HEADINGS) -> Traffic:
    """``n`` drones on corridors crossing at the origin (see the module docstring): each flies one
    whole corridor (2 x ``half_length`` m) one way at its cruise speed (uniform in ``speeds``), at
    ``altitude`` m, departing uniformly in [0, ``window``) s."""
    if n < 0 or not (half_length > 0 and 0 < speeds[0] <= speeds[1] <= max_speed and window >= 0 and tau > 0):
        raise ValueError("corridor_traffic: needs n >= 0, half_length > 0, 0 < speeds <= max_speed, tau > 0")
    rng = np.random.default_rng(seed)
    line = rng.integers(0, len(headings), n)
    way = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)  # half each way
    rng.shuffle(way)
    speed = rng.uniform(speeds[0], speeds[1], n)
    t0 = np.sort(rng.uniform(0.0, window, n)) if window > 0 else np.zeros(n)
    rng.shuffle(t0)
    plans = []
    for i in range(n):
        h = np.radians(headings[int(line[i])])
        d = way[i] * np.array([np.cos(h), np.sin(h)])
        a, b = -half_length * d, half_length * d
        dur = 2 * half_length / speed[i]
        knots = np.array([[a[0], a[1], altitude, t0[i]], [b[0], b[1], altitude, t0[i] + dur]])
        plans.append(_sample(knots, tau))
    return _traffic(_ids("cor", n), np.full(n, max_speed), plans)


def depot_traffic(n: int, seed: int = 0, *, interval: float = 6.0, altitude: float = 60.0,
                  cruise: float = 10.0, max_speed: float = 15.0, climb: float = 2.5, descent: float = 1.5,
                  reach: tuple[float, float] = (800.0, 2500.0), drop_time: float = 20.0,
                  tau: float = 5.0, pad: Pad | None = None) -> tuple[Traffic, Pad]:
    """``n`` deliveries from one pad (see the module docstring), departures ``interval`` s apart on
    average (jittered by +-25 %): climb at ``climb`` m/s to ``altitude``, cruise at ``cruise`` m/s
    to a customer ``reach`` m away at a uniform bearing, descend at ``descent`` m/s, wait
    ``drop_time`` s on the ground, and fly back the same way onto the pad."""
    if n < 0 or not (interval > 0 and 0 < cruise <= max_speed and climb > 0 and descent > 0 and tau > 0):
        raise ValueError("depot_traffic: needs n >= 0 and positive interval, cruise <= max_speed, rates, tau")
    pad = pad or Pad("depot", 0.0, 0.0, 0.0)
    rng = np.random.default_rng(seed)
    t_dep = np.arange(n) * interval + rng.uniform(-0.25, 0.25, n) * interval
    t_dep -= t_dep.min() if n else 0.0
    bearing = rng.uniform(0.0, 2 * np.pi, n)
    dist = rng.uniform(reach[0], reach[1], n)
    plans = []
    up, down = altitude / climb, altitude / descent
    for i in range(n):
        c = np.array([pad.x + dist[i] * np.cos(bearing[i]), pad.y + dist[i] * np.sin(bearing[i])])
        leg = dist[i] / cruise
        t = t_dep[i]
        pts = [(pad.x, pad.y, pad.z, t)]
        for (x0, y0), (x1, y1) in (((pad.x, pad.y), c), (c, (pad.x, pad.y))):
            t += up
            pts.append((x0, y0, pad.z + altitude, t))
            t += leg
            pts.append((x1, y1, pad.z + altitude, t))
            t += down
            pts.append((x1, y1, pad.z, t))
            if (x1, y1) is c:
                t += drop_time
                pts.append((x1, y1, pad.z, t))
        plans.append(_sample(np.array(pts, dtype=float), tau))
    return _traffic(_ids("dlv", n), np.full(n, max_speed), plans), pad


def mixed_speed_traffic(n: int, seed: int = 0, *, width: float = 4000.0, height: float = 200.0,
                        speeds: tuple[float, float] = (2.0, 18.0), max_speed: float = 20.0,
                        horizon: float = 100.0, tau: float = 5.0, climb_fraction: float = 0.3) -> Traffic:
    """``n`` random straight legs in a ``width`` x ``width`` x ``height`` m box over ``horizon`` s,
    each at its own cruise speed (uniform in ``speeds``), random phases in [0, tau), a
    ``climb_fraction`` of them climbing or descending (at most half their speed vertically, and
    within :data:`~utm4d.kinematics.HEADROOM` of PX4's climb and descent rates: plans a drone can
    fly, as an operator would file them)."""
    if n < 0 or not (width > 0 and height >= 0 and 0 < speeds[0] <= speeds[1] <= max_speed and horizon > 0 and tau > 0):
        raise ValueError("mixed_speed_traffic: needs n >= 0, width > 0, 0 < speeds <= max_speed, horizon, tau > 0")
    rng = np.random.default_rng(seed)
    k = int(np.floor(horizon / tau + 1e-9)) + 1
    speed = rng.uniform(speeds[0], speeds[1], n)
    length = speed * tau * (k - 1)
    z0 = rng.uniform(0.0, height, n)
    z1 = np.where(rng.uniform(0.0, 1.0, n) < climb_fraction, rng.uniform(0.0, height, n), z0)
    duration = tau * (k - 1)
    dz = np.clip(z1 - z0, -np.minimum(0.5 * length, HEADROOM * PX4_MPC_Z_VEL_MAX_DN * duration),
                 np.minimum(0.5 * length, HEADROOM * PX4_MPC_Z_VEL_MAX_UP * duration))
    lh = np.sqrt(length ** 2 - dz ** 2)
    heading = rng.uniform(0.0, 2 * np.pi, n)
    disp = np.stack([lh * np.cos(heading), lh * np.sin(heading), dz], axis=1)
    lo = np.maximum(0.0, -disp[:, :2])
    hi = np.maximum(lo, width - np.maximum(0.0, disp[:, :2]))
    start = lo + rng.uniform(0.0, 1.0, (n, 2)) * (hi - lo)
    frac = np.linspace(0.0, 1.0, k)
    wps = np.empty((n, k, 4))
    wps[:, :, :2] = start[:, None, :] + frac[None, :, None] * disp[:, None, :2]
    wps[:, :, 2] = z0[:, None] + frac[None, :] * dz[:, None]
    wps[:, :, 3] = rng.uniform(0.0, tau, n)[:, None] + tau * np.arange(k)[None, :]
    return Traffic(
        ids=_ids("mix", n),
        priority=np.zeros(n, dtype=np.int64),
        max_speed=np.full(n, max_speed),
        points=np.ascontiguousarray(wps.reshape(n * k, 4)),
        owner=np.repeat(np.arange(n, dtype=np.int64), k),
        offsets=np.arange(n + 1, dtype=np.int64) * k,
    )
