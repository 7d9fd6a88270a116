"""UAS geographical zone files (the edges): EUROCAE ED-269 JSON and plain GeoJSON, as pydantic models.

ED-269 (the format authorities publish U-space geo-zones in; read the same way as InterUSS's
``uas_standards.eurocae_ed269`` and Flight Blender's geo-fence import)::

    {"title": ..., "description": ..., "features": [
      {"identifier": "LSZ001", "name": ..., "restriction": "PROHIBITED" | "REQ_AUTHORISATION" |
       "CONDITIONAL" | "NO_RESTRICTION", "message": ...,
       "applicability": [{"permanent": "YES" | "NO", "startDateTime": ISO, "endDateTime": ISO,
                          "schedule": [{"day": ["MON", ..., "SUN" | "ANY"],
                                        "startTime": "HH:MM[:SS[.ff]]Z", "endTime": ...}]}],
       "geometry": [{"uomDimensions": "M" | "FT", "lowerLimit": n, "lowerVerticalReference":
                     "AGL" | "AMSL" | "WGS84", "upperLimit": n, "upperVerticalReference": ...,
                     "horizontalProjection": {"type": "Polygon", "coordinates": [[[lon, lat], ...]]}
                                           | {"type": "Circle", "center": [lon, lat], "radius": r}}],
       ...}]}

Every other ED-269 field (country, type, reason, zoneAuthority, uSpaceClass, extendedProperties,
...) is accepted and ignored. Plain GeoJSON: a ``FeatureCollection`` of ``Polygon`` /
``MultiPolygon`` features whose properties give ``lower_m`` and ``upper_m`` (metres above the
plans' origin altitude) and optionally ``id``/``name``, ``restriction`` (default PROHIBITED),
``start``/``end`` (ISO times; absent: always).
"""

from __future__ import annotations

import re
from datetime import datetime
from typing import Annotated, Any, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

RESTRICTIONS = ("PROHIBITED", "REQ_AUTHORISATION", "CONDITIONAL", "NO_RESTRICTION")
DAYS = ("MON", "TUE", "WED", "THU", "FRI", "SAT", "SUN")
FEET = 0.3048  # m
_TIME = re.compile(r"^(\d{2}):(\d{2})(?::(\d{2})(?:\.(\d+))?)?(Z|[+-]\d{2}:?\d{2})$")

Restriction = Literal["PROHIBITED", "REQ_AUTHORISATION", "CONDITIONAL", "NO_RESTRICTION"]
Day = Literal["MON", "TUE", "WED", "THU", "FRI", "SAT", "SUN", "ANY"]
VerticalReference = Literal["AGL", "AMSL", "WGS84"]


def parse_time_of_day(text: str) -> tuple[float, float]:
    """ED-269 time of day ``HH:MM[:SS[.ff]]`` + ``Z`` or ``+HH:MM``: (seconds after local midnight,
    the zone's UTC offset in seconds)."""
    m = _TIME.match(text.strip()) if isinstance(text, str) else None
    if m is None:
        raise ValueError(f"expected HH:MM[:SS]Z or HH:MM[:SS]+HH:MM, got {text!r}")
    h, mi, s = int(m[1]), int(m[2]), int(m[3] or 0)
    frac = float(f"0.{m[4]}") if m[4] else 0.0
    if h > 24 or mi > 59 or s > 59 or (h == 24 and (mi or s or frac)):
        raise ValueError(f"not a time of day: {text!r}")
    tz = m[5]
    offset = 0.0
    if tz != "Z":
        digits = tz[1:].replace(":", "")
        offset = (int(digits[:2]) * 3600 + int(digits[2:]) * 60) * (1 if tz[0] == "+" else -1)
    return h * 3600 + mi * 60 + s + frac, float(offset)


class _Lenient(BaseModel):
    """ED-269 objects carry many optional fields utm4d does not use: accepted and ignored."""

    model_config = ConfigDict(extra="ignore")


def _lon_lat(v: Any) -> list[float]:
    if not (isinstance(v, (list, tuple)) and len(v) in (2, 3)):
        raise ValueError("expected [lon, lat]")
    if any(isinstance(c, bool) or not isinstance(c, (int, float)) for c in v):
        raise ValueError("expected numbers [lon, lat]")
    lon, lat = float(v[0]), float(v[1])
    if not (-180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0):
        raise ValueError(f"[lon, lat] out of range: [{lon:g}, {lat:g}]")
    return [lon, lat]


def _ring(v: Any) -> list[list[float]]:
    """A linear ring of [lon, lat] points, closed (the closing point is added if missing)."""
    if not isinstance(v, list):
        raise ValueError("expected a list of [lon, lat] points")
    pts = [_lon_lat(p) for p in v]
    if pts and pts[0] != pts[-1]:
        pts.append(pts[0])
    if len({tuple(p) for p in pts}) < 3:
        raise ValueError(f"a ring needs at least 3 distinct points, got {len({tuple(p) for p in pts})}")
    return pts


def _rings(v: Any) -> list[list[list[float]]]:
    """Polygon coordinates: a list of rings (exterior first, then holes, as in GeoJSON), or one
    bare ring of [lon, lat] points."""
    if not isinstance(v, list) or not v:
        raise ValueError("expected [[[lon, lat], ...]] (rings) or [[lon, lat], ...]")
    if isinstance(v[0], list) and v[0] and isinstance(v[0][0], (int, float)):
        return [_ring(v)]
    return [_ring(r) for r in v]


class DailyPeriod(_Lenient):
    """One daily activation (ED-269 ``DailyPeriod``): on ``day`` from ``startTime`` to ``endTime``
    (an end at or before the start runs past midnight)."""

    day: list[Day] = Field(min_length=1)
    startTime: str
    endTime: str

    @field_validator("startTime", "endTime")
    @classmethod
    def _time_ok(cls, v: str) -> str:
        parse_time_of_day(v)
        return v


class Applicability(_Lenient):
    """ED-269 ``ApplicableTimePeriod``: [startDateTime, endDateTime) (open ends when absent),
    restricted to the daily ``schedule`` when one is given."""

    permanent: Literal["YES", "NO"]
    startDateTime: datetime | None = None
    endDateTime: datetime | None = None
    schedule: list[DailyPeriod] | None = None

    @model_validator(mode="after")
    def _order(self) -> "Applicability":
        if self.startDateTime and self.endDateTime and not self.endDateTime > self.startDateTime:
            raise ValueError("endDateTime must be after startDateTime")
        return self


class PolygonProjection(_Lenient):
    type: Literal["Polygon"]
    coordinates: list[Any]

    @field_validator("coordinates")
    @classmethod
    def _rings_ok(cls, v: Any) -> Any:
        return _rings(v)


class CircleProjection(_Lenient):
    type: Literal["Circle"]
    center: list[Any]
    radius: float = Field(gt=0, allow_inf_nan=False)

    @field_validator("center")
    @classmethod
    def _center_ok(cls, v: Any) -> Any:
        return _lon_lat(v)


Projection = Annotated[Union[PolygonProjection, CircleProjection], Field(discriminator="type")]


class AirspaceVolume(_Lenient):
    """ED-269 ``UASZoneAirspaceVolume``. ``uomDimensions`` applies to the limits and a circle's
    radius; a missing lower limit is the surface, a missing upper limit unlimited."""

    uomDimensions: Literal["M", "FT"]
    lowerLimit: float | None = Field(default=None, allow_inf_nan=False)
    lowerVerticalReference: VerticalReference
    upperLimit: float | None = Field(default=None, allow_inf_nan=False)
    upperVerticalReference: VerticalReference
    horizontalProjection: Projection


class ED269Feature(_Lenient):
    identifier: str = Field(min_length=1)
    name: str | None = None
    restriction: Restriction
    message: str | None = None
    applicability: list[Applicability] = Field(min_length=1)
    geometry: list[AirspaceVolume] = Field(min_length=1)


class ED269File(_Lenient):
    title: str | None = None
    description: str | None = None
    features: list[dict[str, Any]]  # validated one by one, so errors name the feature


class GeoJSONGeometry(BaseModel):
    model_config = ConfigDict(extra="ignore")
    type: Literal["Polygon", "MultiPolygon"]
    coordinates: list[Any]

    @model_validator(mode="after")
    def _rings_ok(self) -> "GeoJSONGeometry":
        if self.type == "Polygon":
            self.coordinates = _rings(self.coordinates)
        else:
            if not self.coordinates:
                raise ValueError("a MultiPolygon needs at least one polygon")
            self.coordinates = [_rings(p) for p in self.coordinates]
        return self


class GeoJSONProperties(BaseModel):
    """``lower_m``/``upper_m``: metres above the plans' origin altitude (flat terrain, like ED-269 AGL)."""

    model_config = ConfigDict(extra="ignore")
    id: str | None = None
    name: str | None = None
    restriction: Restriction = "PROHIBITED"
    message: str | None = None
    lower_m: float = Field(allow_inf_nan=False)
    upper_m: float = Field(allow_inf_nan=False)
    start: datetime | None = None
    end: datetime | None = None

    @model_validator(mode="after")
    def _order(self) -> "GeoJSONProperties":
        if not self.upper_m > self.lower_m:
            raise ValueError(f"upper_m ({self.upper_m:g}) must be above lower_m ({self.lower_m:g})")
        if self.start and self.end and not self.end > self.start:
            raise ValueError("end must be after start")
        return self


class GeoJSONFeature(BaseModel):
    model_config = ConfigDict(extra="ignore")
    type: Literal["Feature"]
    id: str | int | None = None
    properties: GeoJSONProperties
    geometry: GeoJSONGeometry


class GeoJSONFile(BaseModel):
    model_config = ConfigDict(extra="ignore")
    type: Literal["FeatureCollection"]
    features: list[dict[str, Any]]
