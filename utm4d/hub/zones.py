"""UAS geographical zones in the hub (issue 16): the published set and where it comes from.

Zones are loaded at start (``serve --zones FILE``), replaced at run time by ``PUT /zones`` (an
ED-269 or GeoJSON document; the read token guards it like every route) or by editing a watched
file (its modification time is checked every cycle; a file that no longer loads is logged and the
zones in force are kept). They are indexed in the hub frame once it is known (the origin of the
first plan that has one), then used by every monitoring cycle (:func:`~utm4d.hub.cycle.monitoring_cycle`),
by the conformance check (a drone reported inside an active prohibited zone raises an alert) and
by the live page (``GET /zones``: outlines in the hub frame).
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import shapely

from ..zones import PROHIBITED, Zone, ZoneError, ZoneIndex, load_zones, zone_pieces
from ..zones.index import _origin

log = logging.getLogger("utm4d.hub")


class HubZones:
    """The zones in force: ``zones`` (geodetic records), ``version`` (bumped on every change),
    ``source`` (where they came from)."""

    def __init__(self, files: Sequence[str | Path] = ()):
        self.files = [Path(f) for f in files]
        self.zones: list[Zone] = load_zones(self.files) if self.files else []
        self.version = 1 if self.zones else 0
        self.source = ", ".join(map(str, self.files)) if self.files else None
        self._mtimes = self._stat()
        self._cache: tuple[Any, ZoneIndex] | None = None

    def _stat(self) -> dict[Path, float | None]:
        out: dict[Path, float | None] = {}
        for f in self.files:
            try:
                out[f] = f.stat().st_mtime
            except OSError:
                out[f] = None
        return out

    def replace(self, zones: list[Zone], source: str) -> None:
        self.zones, self.source = list(zones), source
        self.version += 1
        self._cache = None
        n = sum(1 for z in zones if z.restriction == "PROHIBITED")
        log.info("zones: %d in force (%d prohibited) from %s, version %d", len(zones), n, source, self.version)

    def reload_if_changed(self) -> bool:
        """Re-read the watched files if one changed; True when the zones changed. A file that no
        longer loads is reported and the zones in force are kept."""
        if not self.files:
            return False
        now = self._stat()
        if now == self._mtimes:
            return False
        self._mtimes = now
        try:
            zones = load_zones(self.files)
        except ZoneError as e:
            log.error("zones: %s; keeping the %d zones in force", e, len(self.zones))
            return False
        self.replace(zones, ", ".join(map(str, self.files)) + " (changed)")
        return True

    def index(self, origin: Any) -> ZoneIndex | None:
        """The zones in the hub frame of ``origin`` (None while there is no origin or no zone)."""
        if origin is None or not self.zones:
            return None
        key = (self.version, _origin(origin))
        if self._cache is None or self._cache[0] != key:
            self._cache = (key, ZoneIndex.from_zones(self.zones, origin))
        return self._cache[1]

    def containing_all(self, index: ZoneIndex, positions: Sequence[np.ndarray], times_unix: Sequence[float]
                       ) -> list[list[str]]:
        """Per position (hub frame, m) at its UNIX time: the ids of the active prohibited zones it
        is inside (each point a 1 ms hover, in one detection)."""
        n = len(positions)
        p = np.asarray(positions, dtype=float).reshape(n, 3)
        pts = np.zeros((2 * n, 4))
        pts[:, :3] = np.repeat(p, 2, axis=0)
        pts[1::2, 3] = 1e-3
        hits = zone_pieces(pts, np.repeat(np.arange(n), 2), np.arange(n + 1) * 2, np.asarray(times_unix, dtype=float),
                           index, zones=index.restriction == PROHIBITED)
        out: list[set[str]] = [set() for _ in range(n)]
        for k, z in zip(hits.plan.tolist(), hits.zone.tolist()):
            out[k].add(index.zones[z].id)
        return [sorted(s) for s in out]

    def view(self, origin: Any, now_unix: float | None = None) -> dict[str, Any]:
        """The zones for the live page: per volume its outline in the hub frame (m), floor and
        ceiling (ENU z, m; null when open), restriction and whether its zone applies now."""
        index = self.index(origin)
        out: dict[str, Any] = {"version": self.version, "source": self.source, "count": len(self.zones), "volumes": []}
        if index is None:
            return out
        now_unix = time.time() if now_unix is None else now_unix
        offs, w = index.windows(now_unix - 1.0, now_unix + 1.0)
        active = [bool(((w[offs[k]:offs[k + 1], 0] <= now_unix) & (w[offs[k]:offs[k + 1], 1] > now_unix)).any())
                  for k in range(index.n_zones)]
        for v in range(index.n_volumes):
            k = int(index.vol_zone[v])
            z = index.zones[k]
            ring = shapely.get_coordinates(shapely.get_exterior_ring(index.polys[v]))
            out["volumes"].append({
                "zone": z.id, "name": z.name, "restriction": z.restriction, "active": active[k],
                "outline": np.round(ring, 2).tolist(),
                "z_lo": None if math.isinf(index.z_lo[v]) else float(index.z_lo[v]),
                "z_hi": None if math.isinf(index.z_hi[v]) else float(index.z_hi[v]),
            })
        return out
