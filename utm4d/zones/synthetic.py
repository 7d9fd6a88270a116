"""Zones made in the local ENU frame (random ones for the benchmark and the property tests).

The zones are returned as geodetic :class:`~.load.Zone` records (like a loaded file), so what
uses them goes through the same ENU conversion as real ED-269 data.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
import pymap3d

from .index import _origin
from .load import Period, Volume, Zone

ALWAYS = (Period(-math.inf, math.inf),)


def enu_zone(ident: str, origin: Any, *, ring: Sequence[Sequence[float]] | None = None,
             circle: tuple[float, float, float] | None = None, lower: float = 0.0, upper: float = 120.0,
             restriction: str = "PROHIBITED", periods: Sequence[Period] = ALWAYS) -> Zone:
    """One zone from an ENU ``ring`` [(x, y), ...] (m) or ``circle`` (cx, cy, r) m, from ENU z
    ``lower`` to ``upper`` m at its centre (heights above the ellipsoid, WGS84: the synthetic
    scenarios are flat ENU boxes, while the ground 50 km from the origin is 196 m below that plane)."""
    lat0, lon0, h0 = _origin(origin)
    if (ring is None) == (circle is None):
        raise ValueError("give a ring or a circle")
    if ring is not None:
        xy = np.asarray(ring, dtype=float)
        centre = xy[:-1].mean(axis=0) if np.array_equal(xy[0], xy[-1]) else xy.mean(axis=0)
    else:
        centre = np.asarray(circle[:2], dtype=float)
    heights = []
    for z in (lower, upper):
        if np.isfinite(z):
            _, _, h = pymap3d.enu2geodetic(float(centre[0]), float(centre[1]), float(z), lat0, lon0, h0)
            heights.append(float(h))
        else:
            heights.append(float(z))
    if ring is not None:
        lat, lon, _ = pymap3d.enu2geodetic(xy[:, 0], xy[:, 1], np.zeros(xy.shape[0]), lat0, lon0, h0)
        pts = tuple(zip(np.atleast_1d(lon).tolist(), np.atleast_1d(lat).tolist()))
        if pts[0] != pts[-1]:
            pts = pts + (pts[0],)
        vol = Volume((pts,), None, None, heights[0], "WGS84", heights[1], "WGS84")
    else:
        cx, cy, r = circle
        lat, lon, _ = pymap3d.enu2geodetic(cx, cy, 0.0, lat0, lon0, h0)
        vol = Volume(None, (float(lon), float(lat)), float(r), heights[0], "WGS84", heights[1], "WGS84")
    return Zone(ident, restriction, (vol,), tuple(periods))


def random_zones(n: int, width: float, origin: Any, rng: np.random.Generator | int | None = 0,
                 radius: tuple[float, float] = (50.0, 400.0), height: tuple[float, float] = (50.0, 150.0),
                 restriction: str = "PROHIBITED") -> list[Zone]:
    """``n`` zones in the box [0, width]^2 m: half circles, half star-shaped polygons (4-8 vertices
    at jittered angles, so they are simple), from the ground up to a random ceiling."""
    rng = np.random.default_rng(rng)
    out = []
    for k in range(n):
        cx, cy = rng.uniform(0.0, width, 2)
        r = float(rng.uniform(*radius))
        top = float(rng.uniform(*height))
        if k % 2:
            out.append(enu_zone(f"z{k}", origin, circle=(float(cx), float(cy), r), upper=top, restriction=restriction))
        else:
            m = int(rng.integers(4, 9))
            ang = (np.arange(m) + rng.uniform(0.0, 0.8, m)) * 2 * np.pi / m
            rr = r * rng.uniform(0.5, 1.0, m)
            ring = np.column_stack([cx + rr * np.cos(ang), cy + rr * np.sin(ang)])
            out.append(enu_zone(f"z{k}", origin, ring=ring, upper=top, restriction=restriction))
    return out
