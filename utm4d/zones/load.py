"""Loading zone files: ED-269 JSON or GeoJSON in, :class:`Zone` records (geodetic) out.

Bad input raises :class:`ZoneError`, one line naming the file, the feature (index and identifier)
and the field, e.g. ``zones.json: feature 2 (LSZ001): geometry[0].horizontalProjection.radius:
Input should be greater than 0``. It is a :class:`~utm4d.plans.PlanError`, so every command
reports it as bad input (exit code 2).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Sequence

import shapely
from pydantic import ValidationError

from ..plans import PlanError
from .model import (
    DAYS,
    FEET,
    ED269Feature,
    ED269File,
    GeoJSONFeature,
    GeoJSONFile,
    parse_time_of_day,
)

ZONE_SUFFIXES = (".json", ".geojson")


class ZoneError(PlanError):
    """Bad zone input: one line naming file, feature and field (a PlanError: exit code 2)."""

    def __init__(self, file: str | os.PathLike | None, feature: str | None, field: str, message: str):
        self.file = str(file) if file is not None else "<input>"
        self.plan = None
        self.feature = feature
        self.field = field
        self.detail = message
        where = f"{self.file}: " + (f"{feature}: " if feature else "")
        ValueError.__init__(self, f"{where}{field}: {message}")


@dataclass(frozen=True)
class Volume:
    """One airspace volume of a zone, geodetic: a polygon (``rings`` of (lon, lat), exterior first)
    or a circle (``center`` (lon, lat), ``radius`` m), between ``lower`` and ``upper`` (m, -inf /
    inf when open) measured from ``lower_ref`` / ``upper_ref`` (AGL, AMSL or WGS84)."""

    rings: tuple[tuple[tuple[float, float], ...], ...] | None
    center: tuple[float, float] | None
    radius: float | None
    lower: float
    lower_ref: str
    upper: float
    upper_ref: str


@dataclass(frozen=True)
class DailyWindow:
    """Active on ``days`` (0 = Monday) from ``start_s`` to ``end_s`` seconds after local midnight
    (``end_s`` <= ``start_s``: past midnight), local time = UTC + ``offset_s``."""

    days: frozenset[int]
    start_s: float
    end_s: float
    offset_s: float


@dataclass(frozen=True)
class Period:
    """Active from ``start`` to ``end`` (UTC epoch s, -inf / inf when open), within ``schedule``
    when it is not empty."""

    start: float
    end: float
    schedule: tuple[DailyWindow, ...] = ()


@dataclass(frozen=True)
class Zone:
    """One UAS geographical zone (an ED-269 feature or a GeoJSON feature)."""

    id: str
    restriction: str
    volumes: tuple[Volume, ...]
    periods: tuple[Period, ...]
    name: str | None = None
    message: str | None = None
    source: str = "<input>"

    @property
    def always(self) -> bool:
        """Active at every time (what a plan without a start time can be checked against)."""
        return any(math.isinf(p.start) and math.isinf(p.end) and not p.schedule for p in self.periods)


def _epoch(d: datetime | None, default: float) -> float:
    if d is None:
        return default
    if d.tzinfo is None:  # a time without zone is UTC (as ED-269's examples write them, with Z)
        d = d.replace(tzinfo=timezone.utc)
    return d.timestamp()


def _field(loc: Sequence[Any]) -> str:
    parts: list[str] = []
    for p in loc:
        if isinstance(p, int):
            if parts:
                parts[-1] += f"[{p}]"
            else:
                parts.append(f"[{p}]")
        elif p in ("Polygon", "Circle"):  # the discriminator's tag, not a field
            continue
        else:
            parts.append(str(p))
    return ".".join(parts)


def _validation_error(e: ValidationError, file: str, feature: str | None, prefix: str = "") -> ZoneError:
    err = e.errors()[0]
    name = _field([*([prefix] if prefix else []), *err["loc"]]) or prefix or "feature"
    msg = str(err["msg"])
    if err["type"] == "missing":
        msg = "missing"
    elif err["type"] in ("union_tag_invalid", "union_tag_not_found"):
        msg = "type must be Polygon or Circle"
    elif msg.startswith("Value error, "):
        msg = msg[len("Value error, "):]
    return ZoneError(file, feature, name, msg)


def _label(index: int, raw: Any, key: str) -> str:
    ident = raw.get(key) if isinstance(raw, dict) else None
    if key == "properties":  # GeoJSON: the feature's id, else its properties' id or name
        props = ident if isinstance(ident, dict) else {}
        ident = raw.get("id") if isinstance(raw, dict) and raw.get("id") is not None else (
            props.get("id") or props.get("name"))
    return f"feature {index}" + (f" ({ident})" if isinstance(ident, (str, int)) and ident != "" else "")


def _check_polygon(rings: list[list[list[float]]], file: str, label: str, field: str) -> None:
    poly = shapely.Polygon(rings[0], rings[1:])
    if not poly.is_valid:
        raise ZoneError(file, label, field, f"invalid polygon: {shapely.is_valid_reason(poly)}")


def _validated(model: Any, raw: Any, index: int, file: str, key: str) -> tuple[Any, str]:
    """(the feature validated by ``model``, its label for messages) or ZoneError."""
    label = _label(index, raw, key)
    if not isinstance(raw, dict):
        raise ZoneError(file, label, "feature", "expected an object")
    try:
        return model.model_validate(raw), label
    except ValidationError as e:
        raise _validation_error(e, file, label) from None


def _ed269_zone(raw: Any, index: int, file: str) -> Zone:
    f, label = _validated(ED269Feature, raw, index, file, "identifier")
    volumes = []
    for g, vol in enumerate(f.geometry):
        unit = FEET if vol.uomDimensions == "FT" else 1.0
        lower = -math.inf if vol.lowerLimit is None else vol.lowerLimit * unit
        upper = math.inf if vol.upperLimit is None else vol.upperLimit * unit
        if vol.lowerVerticalReference == vol.upperVerticalReference and not upper > lower:
            raise ZoneError(file, label, f"geometry[{g}].upperLimit",
                            f"must be above lowerLimit ({vol.upperLimit:g} <= {vol.lowerLimit:g})")
        hp = vol.horizontalProjection
        if hp.type == "Polygon":
            _check_polygon(hp.coordinates, file, label, f"geometry[{g}].horizontalProjection.coordinates")
            rings = tuple(tuple((p[0], p[1]) for p in r) for r in hp.coordinates)
            volumes.append(Volume(rings, None, None, lower, vol.lowerVerticalReference, upper,
                                  vol.upperVerticalReference))
        else:
            volumes.append(Volume(None, (hp.center[0], hp.center[1]), hp.radius * unit, lower,
                                  vol.lowerVerticalReference, upper, vol.upperVerticalReference))
    periods = []
    for a in f.applicability:
        windows = []
        for s in a.schedule or ():
            (t0, off), (t1, _) = parse_time_of_day(s.startTime), parse_time_of_day(s.endTime)
            days = frozenset(range(7)) if "ANY" in s.day else frozenset(DAYS.index(d) for d in s.day)
            windows.append(DailyWindow(days, t0, t1, off))
        periods.append(Period(_epoch(a.startDateTime, -math.inf), _epoch(a.endDateTime, math.inf), tuple(windows)))
    return Zone(f.identifier, f.restriction, tuple(volumes), tuple(periods), f.name, f.message, file)


def _geojson_zone(raw: Any, index: int, file: str) -> list[Zone]:
    f, label = _validated(GeoJSONFeature, raw, index, file, "properties")
    p = f.properties
    polys = [f.geometry.coordinates] if f.geometry.type == "Polygon" else f.geometry.coordinates
    volumes = []
    for k, rings in enumerate(polys):
        where = "geometry.coordinates" + (f"[{k}]" if f.geometry.type == "MultiPolygon" else "")
        _check_polygon(rings, file, label, where)
        volumes.append(Volume(tuple(tuple((q[0], q[1]) for q in r) for r in rings), None, None,
                              p.lower_m, "AGL", p.upper_m, "AGL"))
    ident = p.id or (str(f.id) if f.id is not None else None) or p.name or f"zone{index}"
    period = Period(_epoch(p.start, -math.inf), _epoch(p.end, math.inf))
    return [Zone(ident, p.restriction, tuple(volumes), (period,), p.name, p.message, file)]


def zones_from_document(doc: Any, file: str = "<input>") -> list[Zone]:
    """Zones of one parsed document: ED-269 (``features`` with ``geometry`` lists) or a GeoJSON
    ``FeatureCollection``. Raises :class:`ZoneError`."""
    if not isinstance(doc, dict):
        raise ZoneError(file, None, "document", "expected an ED-269 object or a GeoJSON FeatureCollection")
    if doc.get("type") == "FeatureCollection":
        try:
            fc = GeoJSONFile.model_validate(doc)
        except ValidationError as e:
            raise _validation_error(e, file, None) from None
        return [z for i, raw in enumerate(fc.features) for z in _geojson_zone(raw, i, file)]
    if "type" in doc:
        raise ZoneError(file, None, "type", f"expected FeatureCollection (GeoJSON) or no type (ED-269), got {doc['type']!r}")
    try:
        ed = ED269File.model_validate(doc)
    except ValidationError as e:
        raise _validation_error(e, file, None) from None
    return [_ed269_zone(raw, i, file) for i, raw in enumerate(ed.features)]


def _read(path: Path) -> Any:
    try:
        text = path.read_bytes()
    except OSError as e:
        raise ZoneError(path, None, "file", e.strerror or str(e)) from None
    try:
        return json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ZoneError(path, None, "syntax", " ".join(str(e).split())) from None


def load_zones(paths: Iterable[str | os.PathLike]) -> list[Zone]:
    """Zones of every file (ED-269 JSON or GeoJSON; a directory: its .json / .geojson files), in
    file order. Raises :class:`ZoneError` (nothing is half-loaded)."""
    zones: list[Zone] = []
    for p in map(Path, paths):
        if p.is_dir():
            files = sorted(q for q in p.iterdir() if q.suffix in ZONE_SUFFIXES and q.is_file())
            if not files:
                raise ZoneError(p, None, "directory", "holds no .json or .geojson zone files")
        elif p.exists():
            files = [p]
        else:
            raise ZoneError(p, None, "file", "no such file or directory")
        for f in files:
            zones.extend(zones_from_document(_read(f), str(f)))
    return zones
