"""Random straight-line scenarios at the paper's parameters (section 4.1), fully vectorised.

The scalability analysis uses N UAVs in a W x W x H box (5000 x 5000 x 200 m), each flying a straight
line at half its max speed (10 m/s of v_max = 20 m/s), sampled every tau = 5 s over the horizon T
(T / tau + 1 waypoints). The generator builds the flat :class:`~utm4d.plans.Traffic` arrays directly
with numpy (no per-UAV Python objects), so 10^5 UAVs take a few tens of milliseconds.

Geometry: the start and end altitudes are uniform in [0, H] (or, with ``climb_fraction`` < 1, only
that share of the UAVs climbs or descends and the others fly level at their start altitude); the
heading is uniform; the horizontal leg takes the rest of the path length v * T. Where that leg fits in the box along an axis, the start
is drawn uniformly among the positions that keep the whole line inside. Where it cannot fit (long
horizons: 10 km at T = 1000 s in a 5 km box) the line is reflected at the walls (billiard motion),
so the UAV stays inside at constant path speed; waypoints then lie on a polyline whose chords are
never faster than ``speed``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .plans import Origin, Plan, Traffic, atomic_write, dump_yaml

# The paper's section 4.1 parameters.
PAPER_WIDTH = 5000.0  # m, square side of the airspace
PAPER_HEIGHT = 200.0  # m
PAPER_SAFETY_DISTANCE = 50.0  # m (delta)
PAPER_TAU = 5.0  # s
PAPER_HORIZON = 100.0  # s
PAPER_MAX_SPEED = 20.0  # m/s
PAPER_SPEED = 10.0  # m/s, half of max_speed (section 3.1.2 feasibility rule)
PAPER_CELL = 100.0  # m
# Scale battery density: the paper's densest battery-1 point, 100 UAVs per 5 km x 5 km (4 per km^2),
# so the box grows 5 km -> 15.8 km -> 50 km -> 158 km for N = 100, 1000, 10 000, 100 000.
SCALE_DENSITY = 100.0 / (PAPER_WIDTH * PAPER_WIDTH)  # UAVs per m^2


@dataclass(frozen=True)
class ScenarioSpec:
    """Parameters of one random straight-line scenario (metres, seconds, m/s)."""

    n_uavs: int
    width: float = PAPER_WIDTH
    height: float = PAPER_HEIGHT
    horizon: float = PAPER_HORIZON
    tau: float = PAPER_TAU
    speed: float = PAPER_SPEED
    max_speed: float = PAPER_MAX_SPEED
    random_phase: bool = False  # first waypoint at a uniform offset in [0, tau) instead of 0
    priorities: int = 1  # priorities drawn uniformly from range(priorities); 1 = all equal (paper)
    climb_fraction: float = 1.0  # share of UAVs whose start and end altitudes differ (1: all, paper)


def width_for_density(n_uavs: int, density: float = SCALE_DENSITY) -> float:
    """Square side (m) holding ``n_uavs`` at ``density`` UAVs / m^2 (5 km for 100 at the default)."""
    return float(np.sqrt(n_uavs / density))


def _fold(s: np.ndarray, length: float) -> np.ndarray:
    """Reflect unbounded coordinates ``s`` into [0, length] (billiard at both walls)."""
    m = np.mod(s, 2.0 * length)
    return np.where(m > length, 2.0 * length - m, m)


def straight_lines(spec: ScenarioSpec, rng: np.random.Generator | int | None = 0) -> np.ndarray:
    """Waypoints of ``spec.n_uavs`` random straight lines as an (n_uavs, K, 4) array x, y, z, t.

    K = floor(horizon / tau) + 1. All UAVs share the time grid unless ``random_phase``.
    """
    rng = np.random.default_rng(rng)
    n = int(spec.n_uavs)
    if n < 0:
        raise ValueError("n_uavs must be >= 0")
    if spec.speed > spec.max_speed:
        raise ValueError("speed must not exceed max_speed")
    k = int(np.floor(spec.horizon / spec.tau + 1e-9)) + 1
    w, h = float(spec.width), float(spec.height)
    length = spec.speed * spec.tau * (k - 1)  # path length over the sampled horizon, m

    z0 = rng.uniform(0.0, h, n)
    z1 = rng.uniform(0.0, h, n)
    if spec.climb_fraction < 1.0:
        level = rng.uniform(0.0, 1.0, n) >= spec.climb_fraction
        z1 = np.where(level, z0, z1)
    dz = np.clip(z1 - z0, -length, length)
    heading = rng.uniform(0.0, 2.0 * np.pi, n)
    lh = np.sqrt(np.maximum(length * length - dz * dz, 0.0))
    disp = np.stack([lh * np.cos(heading), lh * np.sin(heading), dz], axis=1)  # (n, 3) m

    # Start: uniform among positions keeping the line inside where it fits, else anywhere (folded).
    lo = np.maximum(0.0, -disp[:, :2])
    hi = w - np.maximum(0.0, disp[:, :2])
    fits = hi >= lo
    u = rng.uniform(0.0, 1.0, (n, 2))
    start_xy = np.where(fits, lo + u * (hi - lo), u * w)

    frac = np.linspace(0.0, 1.0, k)  # (K,)
    out = np.empty((n, k, 4))
    for a in (0, 1):
        np.multiply(frac[None, :], disp[:, a : a + 1], out=out[:, :, a])
        out[:, :, a] += start_xy[:, a : a + 1]
        folded = ~fits[:, a]
        if folded.any():  # only lines that cannot fit are reflected
            out[folded, :, a] = _fold(out[folded, :, a], w)
    out[:, :, 2] = z0[:, None] + frac[None, :] * dz[:, None]
    phase = rng.uniform(0.0, spec.tau, n) if spec.random_phase else np.zeros(n)
    out[:, :, 3] = phase[:, None] + spec.tau * np.arange(k)[None, :]
    return out


def random_traffic(spec: ScenarioSpec, rng: np.random.Generator | int | None = 0) -> Traffic:
    """A random scenario as flat :class:`Traffic` arrays, built without per-UAV Python objects."""
    rng = np.random.default_rng(rng)
    wps = straight_lines(spec, rng)
    n, k = wps.shape[:2]
    if spec.priorities > 1:
        priority = rng.integers(0, spec.priorities, n, dtype=np.int64)
    else:
        priority = np.zeros(n, dtype=np.int64)
    width = len(str(max(n - 1, 0)))
    ids = [f"uav{i:0{width}d}" for i in range(n)]
    return Traffic(
        ids=ids,
        priority=priority,
        max_speed=np.full(n, float(spec.max_speed)),
        points=np.ascontiguousarray(wps.reshape(n * k, 4)),
        owner=np.repeat(np.arange(n, dtype=np.int64), k),
        offsets=np.arange(n + 1, dtype=np.int64) * k,
    )


def traffic_plans(traffic: Traffic) -> list[Plan]:
    """The traffic as :class:`Plan` objects (for writing files or feeding the hub; not for 10^5 UAVs)."""
    return [
        Plan(
            id=traffic.ids[p],
            priority=int(traffic.priority[p]),
            max_speed=float(traffic.max_speed[p]),
            waypoints=traffic.plan_points(p).copy(),
        )
        for p in range(traffic.n_plans)
    ]


def scenario_document(traffic: Traffic, params: dict[str, Any] | None = None,
                      pads: list[Any] | None = None) -> dict[str, Any]:
    """The scenario file form: ``{"params": ..., "pads": [...], "plans": [...]}`` with ``[x, y, z, t]``
    waypoints; ``pads``: :class:`~utm4d.deconfliction.pads.Pad` (name, x, y, z, radius, capacity)."""
    pts = np.round(traffic.points, 6).tolist()
    plans = []
    for p in range(traffic.n_plans):
        a, b = int(traffic.offsets[p]), int(traffic.offsets[p + 1])
        plans.append(
            {
                "id": traffic.ids[p],
                "priority": int(traffic.priority[p]),
                "max_speed": float(traffic.max_speed[p]),
                "waypoints": pts[a:b],
            }
        )
    doc: dict[str, Any] = {}
    if params:
        doc["params"] = dict(params)
    if pads:
        doc["pads"] = [{"name": p.name, "x": float(p.x), "y": float(p.y), "z": float(p.z),
                        "radius": float(p.radius), "capacity": int(p.capacity)} for p in pads]
    doc["plans"] = plans
    return doc


def write_scenario(
    traffic: Traffic, path: str | os.PathLike, params: dict[str, Any] | None = None,
    pads: list[Any] | None = None,
) -> Path:
    """Write a scenario file (JSON if ``path`` ends in .json, else YAML), atomically.

    ``params`` may hold ``delta``, ``tau``, ``cell``, ``horizon`` (the scenario ``params:`` block).
    The file is written to a temporary name beside ``path`` and renamed, so nothing is half-written.
    """
    path = Path(path)
    doc = scenario_document(traffic, params, pads)
    text = json.dumps(doc, separators=(",", ":")) if path.suffix == ".json" else dump_yaml(doc)
    atomic_write({path: text})
    return path


# ----------------------------------------------------------------------------------------------
# The ring (issue 25): drones converging on one point at the same instant

RING_ORIGIN = {"lat": 37.4100, "lon": -6.0000, "alt": 0.0}  # the in-flight tests' origin


def ring_plans(n: int = 8, radius: float = 60.0, cruise: float = 4.0, max_speed: float = 5.0,
               altitude: float = 10.0, t_centre: float = 15.0, tau: float = PAPER_TAU) -> list[Plan]:
    """``n`` drones evenly spaced on a circle of ``radius`` m (ENU, centre at the origin), each
    flying straight through the centre to the opposite point at ``cruise`` m/s and ``altitude`` m,
    all passing the centre at ``t_centre`` s: the hardest meeting a hub can be given (every pair in
    conflict at one point and instant). Waypoints every ``tau`` s; drone k (id ``ringK``) has
    priority k (ring7 goes straight, ring0 gives way to all)."""
    if n < 2 or not (radius > 0 and cruise > 0 and max_speed >= cruise and tau > 0):
        raise ValueError("ring_plans: needs n >= 2, radius > 0 and 0 < cruise <= max_speed")
    duration = 2.0 * radius / cruise
    ts = np.arange(0.0, duration + 1e-9, tau)
    if duration - ts[-1] > 1e-9:
        ts = np.append(ts, duration)
    frac = ts / duration
    plans = []
    for k in range(n):
        a = 2.0 * np.pi * k / n
        p0 = np.array([radius * np.cos(a), radius * np.sin(a)])
        xy = p0[None, :] * (1.0 - 2.0 * frac[:, None])
        wp = np.column_stack([np.round(xy, 6), np.full(ts.shape, altitude), ts + t_centre - radius / cruise])
        plans.append(Plan(id=f"ring{k}", priority=k, max_speed=float(max_speed), waypoints=wp,
                          origin=Origin(**RING_ORIGIN)))
    return plans
