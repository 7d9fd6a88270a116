"""Zones in the plans' local ENU frame, indexed: prisms (a horizontal shape x [z_lo, z_hi]).

Conversion (pymap3d): polygon vertices and circle centres go to ENU east/north at the origin's
altitude; a circle keeps its radius (m; the tangent-plane distortion is far below a millimetre
within 50 km). Vertical limits become ENU z at the volume's centre:

* ``WGS84``: height above the ellipsoid;
* ``AMSL``: height above mean sea level, + ``geoid_height`` (the geoid's height above the
  ellipsoid at the origin, m; 0 by default: no geoid model is shipped, so pass it when zones use
  AMSL and the plans' origin altitude is ellipsoidal);
* ``AGL``: above flat terrain at the origin's altitude (utm4d has no terrain model).

Each volume is a shapely polygon: the exact polygon, or for a circle a circumscribed 64-gon (the
exact circle is used by detection; the polygon bounds the index and the resolver's detours).
Polygons go in a shapely STRtree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Sequence

import numpy as np
import pymap3d
import shapely

from .load import Zone
from .model import RESTRICTIONS
from .schedule import DAY, active_windows

CIRCLE_SIDES = 64  # sides of the polygon circumscribing a circle
BUFFER_QUAD_SEGS = 16  # segments per quarter circle of a buffered outline's rounded corners
PROHIBITED = RESTRICTIONS.index("PROHIBITED")
NOTICES = (RESTRICTIONS.index("REQ_AUTHORISATION"), RESTRICTIONS.index("CONDITIONAL"))


def _origin(origin: Any) -> tuple[float, float, float]:
    if origin is None:
        raise ValueError("zones need the plans' geodetic origin")
    if hasattr(origin, "lat"):
        return float(origin.lat), float(origin.lon), float(getattr(origin, "alt", 0.0))
    lat, lon, alt = origin
    return float(lat), float(lon), float(alt)


def circumscribed(cx: np.ndarray, cy: np.ndarray, r: np.ndarray, sides: int = CIRCLE_SIDES) -> np.ndarray:
    """(V,) shapely polygons with ``sides`` sides whose edges touch the circles from outside."""
    ang = np.linspace(0.0, 2 * np.pi, sides + 1)
    rr = (np.asarray(r) / math.cos(math.pi / sides))[:, None]
    c, s = np.cos(ang), np.sin(ang)
    c[-1], s[-1] = c[0], s[0]  # closed exactly
    x = np.asarray(cx)[:, None] + rr * c
    y = np.asarray(cy)[:, None] + rr * s
    return shapely.polygons(np.stack([x, y], axis=-1))


@dataclass
class ZoneIndex:
    """Zones as flat arrays over their volumes (V) and zones (Z). ENU metres."""

    zones: list[Zone]
    vol_zone: np.ndarray  # (V,) zone of each volume
    circle: np.ndarray  # (V,) bool: exact shape is the circle (center, radius)
    center: np.ndarray  # (V, 2) circle centre (polygons: centroid)
    radius: np.ndarray  # (V,) circle radius (polygons: 0)
    polys: np.ndarray  # (V,) shapely polygons (circles: circumscribed)
    z_lo: np.ndarray  # (V,)
    z_hi: np.ndarray  # (V,)
    buffer: float = 0.0  # m this index was grown by, from the zones as published
    restriction: np.ndarray = field(init=False)  # (Z,) index into RESTRICTIONS
    always: np.ndarray = field(init=False)  # (Z,) bool
    bounds: np.ndarray = field(init=False)  # (V, 4) xmin, ymin, xmax, ymax
    tree: shapely.STRtree = field(init=False)

    def __post_init__(self) -> None:
        self.restriction = np.array([RESTRICTIONS.index(z.restriction) for z in self.zones], dtype=np.int64)
        self.always = np.array([z.always for z in self.zones], dtype=bool)
        self.bounds = shapely.bounds(self.polys).reshape(-1, 4) if self.polys.size else np.empty((0, 4))
        c = self.circle
        if c.any():  # exact bounds of circles
            self.bounds[c] = np.column_stack([self.center[c] - self.radius[c, None], self.center[c] + self.radius[c, None]])
        shapely.prepare(self.polys)
        self.tree = shapely.STRtree(self.polys)
        self.tree.query(shapely.box(0.0, 0.0, 0.0, 0.0))  # built now, not on the first query
        self._windows: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}

    @property
    def n_volumes(self) -> int:
        return int(self.vol_zone.shape[0])

    @property
    def n_zones(self) -> int:
        return len(self.zones)

    @classmethod
    def from_zones(cls, zones: Sequence[Zone], origin: Any, geoid_height: float = 0.0) -> "ZoneIndex":
        """Convert ``zones`` to the ENU frame of ``origin`` (lat, lon deg, alt m above the ellipsoid)."""
        lat0, lon0, h0 = _origin(origin)
        vols = [(k, v) for k, z in enumerate(zones) for v in z.volumes]
        n = len(vols)
        vol_zone = np.array([k for k, _ in vols], dtype=np.int64)
        circle = np.array([v.rings is None for _, v in vols], dtype=bool)
        # horizontal: every vertex and centre in one pymap3d call
        pts = [np.asarray(v.center, dtype=float)[None] if v.rings is None else
               np.concatenate([np.asarray(r, dtype=float) for r in v.rings]) for _, v in vols]
        counts = np.array([p.shape[0] for p in pts], dtype=np.int64)
        lonlat = np.concatenate(pts) if pts else np.empty((0, 2))
        e, nn, _ = pymap3d.geodetic2enu(lonlat[:, 1], lonlat[:, 0], np.full(lonlat.shape[0], h0), lat0, lon0, h0)
        en = np.column_stack([np.atleast_1d(e), np.atleast_1d(nn)])
        first = np.cumsum(counts) - counts
        center = np.zeros((n, 2))
        radius = np.zeros(n)
        polys = np.empty(n, dtype=object)
        for i, (_, v) in enumerate(vols):
            if v.rings is None:
                center[i] = en[first[i]]
                radius[i] = v.radius
            else:
                at, rings = first[i], []
                for r in v.rings:
                    rings.append(en[at: at + len(r)])
                    at += len(r)
                polys[i] = shapely.Polygon(rings[0], rings[1:])
                c = polys[i].centroid
                center[i] = (c.x, c.y)
        if circle.any():
            polys[circle] = circumscribed(center[circle, 0], center[circle, 1], radius[circle])
        # vertical: each limit to an ellipsoidal height, then ENU z at the volume's centre
        lo = np.array([_height(v.lower, v.lower_ref, h0, geoid_height) for _, v in vols], dtype=float)
        hi = np.array([_height(v.upper, v.upper_ref, h0, geoid_height) for _, v in vols], dtype=float)
        if n:
            lat_c, lon_c, _ = pymap3d.enu2geodetic(center[:, 0], center[:, 1], np.zeros(n), lat0, lon0, h0)
            lat_c, lon_c = np.atleast_1d(lat_c), np.atleast_1d(lon_c)
            z_lo, z_hi = (_enu_up(h, lat_c, lon_c, lat0, lon0, h0) for h in (lo, hi))
        else:
            z_lo = z_hi = np.empty(0)
        return cls(list(zones), vol_zone, circle, center, radius, polys, z_lo, z_hi)

    def buffered(self, distance: float) -> "ZoneIndex":
        """The same zones grown by ``distance`` m all round (outline, floor and ceiling). Rounded
        corners are polygons whose edges lie outside the true offset curve."""
        d = float(distance)
        if d < 0:
            raise ValueError("buffer distance must be >= 0")
        if d == 0:
            return self
        polys = self.polys.copy()
        p = ~self.circle
        if p.any():
            grow = d / math.cos(math.pi / (4 * BUFFER_QUAD_SEGS))
            polys[p] = shapely.buffer(self.polys[p], grow, quad_segs=BUFFER_QUAD_SEGS)
        radius = np.where(self.circle, self.radius + d, 0.0)
        if self.circle.any():
            c = self.circle
            polys[c] = circumscribed(self.center[c, 0], self.center[c, 1], radius[c])
        return replace(self, polys=polys, radius=radius, z_lo=self.z_lo - d, z_hi=self.z_hi + d,
                       buffer=self.buffer + d)

    def select(self, keep: np.ndarray) -> "ZoneIndex":
        """The zones where ``keep`` (Z,) bool is True (e.g. the prohibited ones)."""
        keep = np.asarray(keep, dtype=bool)
        new_id = np.cumsum(keep) - 1
        v = keep[self.vol_zone]
        return replace(self, zones=[z for z, k in zip(self.zones, keep) if k], vol_zone=new_id[self.vol_zone[v]],
                       circle=self.circle[v], center=self.center[v], radius=self.radius[v],
                       polys=self.polys[v], z_lo=self.z_lo[v], z_hi=self.z_hi[v])

    def windows(self, t_lo: float, t_hi: float) -> tuple[np.ndarray, np.ndarray]:
        """Active windows of every zone covering [t_lo, t_hi] (UTC epoch s): ``offsets`` (Z+1,)
        and ``w`` (W, 2), zone k's windows at w[offsets[k]:offsets[k+1]]. Always-active zones
        get one window spanning the range. Cached per whole-day range."""
        key = (math.floor(t_lo / DAY), math.floor(t_hi / DAY) + 1)
        got = self._windows.get(key)
        if got is None:
            lo, hi = key[0] * DAY, key[1] * DAY
            parts = [np.array([[lo, hi]]) if z.always else active_windows(z.periods, lo, hi) for z in self.zones]
            counts = np.array([p.shape[0] for p in parts], dtype=np.int64)
            offsets = np.zeros(len(parts) + 1, dtype=np.int64)
            np.cumsum(counts, out=offsets[1:])
            got = (offsets, np.concatenate(parts) if parts else np.empty((0, 2)))
            self._windows[key] = got
        return got


def _height(v: float, ref: str, h0: float, geoid_height: float) -> float:
    """A vertical limit (m) as a height above the WGS-84 ellipsoid."""
    if math.isinf(v):
        return v
    if ref == "AGL":
        return h0 + v
    if ref == "AMSL":
        return v + geoid_height
    return v


def _enu_up(h: np.ndarray, lat: np.ndarray, lon: np.ndarray, lat0: float, lon0: float, h0: float) -> np.ndarray:
    """ENU z (m) of ellipsoidal heights ``h`` at (lat, lon); infinities kept."""
    out = h.copy()
    fin = np.isfinite(h)
    if fin.any():
        _, _, u = pymap3d.geodetic2enu(lat[fin], lon[fin], h[fin], lat0, lon0, h0)
        out[fin] = np.atleast_1d(u)
    return out


def common_origin(plans: Sequence[Any], fallback: Any = None) -> tuple[float, float, float]:
    """The geodetic origin (lat, lon, alt) of the plans' shared ENU frame, for placing zones in it:
    each plan's ``origin``, else ``fallback``; all must agree. ValueError when there is none or
    two differ."""
    found: tuple[float, float, float] | None = None
    first = None
    for p in plans:
        o = getattr(p, "origin", None) or fallback
        if o is None:
            continue
        o = _origin(o)
        if found is None:
            found, first = o, p
        elif max(abs(o[0] - found[0]), abs(o[1] - found[1])) > 1e-9 or abs(o[2] - found[2]) > 1e-6:
            raise ValueError(f"plans {first.id} and {p.id} have different origins: zones need one ENU frame")
    if found is None:
        raise ValueError("zones need the plans' geodetic origin: give the plans an origin "
                         "(origin: {lat, lon, alt}) or pass --origin LAT,LON[,ALT]")
    return found
