"""4D plans: file format, validation, resampling to tau, and the flat arrays the numeric cores use.

A plan is an ordered list of 4D waypoints (x, y, z in a local ENU frame, metres; t in seconds) with
a priority (larger wins) and the drone's max speed (m/s). Files are YAML (or the same structure as
JSON): one plan per file, or a scenario with a top-level ``plans:`` list and optional ``params:``.
"""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
from dataclasses import dataclass, field, replace
from datetime import datetime
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

try:  # libyaml's C loader is ~10x faster on large scenario files
    from yaml import CSafeDumper as _Dumper
    from yaml import CSafeLoader as _Loader
except ImportError:  # pragma: no cover - pure-Python fallback
    from yaml import SafeDumper as _Dumper  # type: ignore[assignment]
    from yaml import SafeLoader as _Loader  # type: ignore[assignment]

ID_PATTERN = re.compile(r"^[A-Za-z0-9_.-]+$")
SPEED_TOLERANCE = 1e-6  # relative slack on max_speed for rounding in files
PLAN_SUFFIXES = (".yaml", ".yml", ".json")


class PlanError(ValueError):
    """Bad plan input: the message is one line naming file, plan id, field and index."""

    def __init__(self, file: str | os.PathLike | None, plan: str | None, field: str, message: str):
        self.file = str(file) if file is not None else "<input>"
        self.plan = plan
        self.field = field
        self.detail = message
        where = f"{self.file}: " + (f"plan {plan}: " if plan is not None else "")
        super().__init__(f"{where}{field}: {message}")


# ----------------------------------------------------------------------------------------------
# File models (edges)


class Origin(BaseModel):
    """Geodetic origin of the plan's local ENU frame (WGS-84 degrees, metres above the ellipsoid)."""

    model_config = ConfigDict(extra="forbid")
    lat: float = Field(ge=-90, le=90)
    lon: float = Field(ge=-180, le=180)
    alt: float = 0.0


class Params(BaseModel):
    """Scenario-wide monitoring parameters; command-line options override them."""

    model_config = ConfigDict(extra="forbid")
    delta: float | None = Field(default=None, gt=0, description="safety distance, m")
    tau: float | None = Field(default=None, gt=0, description="inter-waypoint period, s")
    cell: float | list[float] | None = Field(default=None, description="cell size, m")
    horizon: float | None = Field(default=None, gt=0, description="time horizon, s")
    margin: float | None = Field(default=None, ge=0, description="tracking margin, m")


class PlanModel(BaseModel):
    """One plan as written in a file. Waypoints are validated by :func:`_waypoint_array`."""

    model_config = ConfigDict(extra="forbid")
    id: str
    priority: int = 0
    max_speed: float = Field(gt=0, allow_inf_nan=False)
    origin: Origin | None = None
    start: datetime | None = None
    waypoints: list[Any]

    @field_validator("id")
    @classmethod
    def _id_ok(cls, v: str) -> str:
        if not ID_PATTERN.match(v):
            raise ValueError("must match [A-Za-z0-9_.-]+")
        return v


# ----------------------------------------------------------------------------------------------
# In-memory plan (plain arrays)


@dataclass
class Plan:
    """A validated plan. ``waypoints`` is (n, 4) float64: x, y, z (ENU m), t (s), t increasing."""

    id: str
    priority: int
    max_speed: float
    waypoints: np.ndarray
    origin: Origin | None = None
    start: datetime | None = None
    source: str | None = None

    @property
    def positions(self) -> np.ndarray:
        return self.waypoints[:, :3]

    @property
    def times(self) -> np.ndarray:
        return self.waypoints[:, 3]

    def with_waypoints(self, waypoints: np.ndarray) -> "Plan":
        return replace(self, waypoints=np.asarray(waypoints, dtype=float))

    def to_dict(self) -> dict[str, Any]:
        """The file form of this plan (mapping waypoints, floats rounded to micrometres/us)."""
        d: dict[str, Any] = {"id": self.id, "priority": int(self.priority), "max_speed": float(self.max_speed)}
        if self.origin is not None:
            d["origin"] = self.origin.model_dump()
        if self.start is not None:
            d["start"] = self.start.isoformat().replace("+00:00", "Z")
        d["waypoints"] = [
            {"x": _r(x), "y": _r(y), "z": _r(z), "t": _r(t)} for x, y, z, t in self.waypoints.tolist()
        ]
        return d


def _r(v: float) -> float:
    return float(round(v, 6))


@dataclass
class Scenario:
    plans: list[Plan]
    params: Params = field(default_factory=Params)


# ----------------------------------------------------------------------------------------------
# Loading and validation


def _waypoint_array(raw: list[Any], file: str, plan: str) -> np.ndarray:
    """Waypoints as (n, 4) float64 from ``[x, y, z, t]`` lists or ``{x, y, z, t}`` mappings."""
    arr = None
    if raw and isinstance(raw[0], (list, tuple)):
        try:
            cand = np.array(raw)
        except ValueError:  # ragged
            cand = None
        if cand is not None and cand.ndim == 2 and cand.shape[1] == 4 and cand.dtype.kind in "iuf":
            arr = cand.astype(np.float64)
    if arr is None:
        out = np.empty((len(raw), 4))
        for i, w in enumerate(raw):
            if isinstance(w, dict):
                keys = set(w)
                if keys != {"x", "y", "z", "t"}:
                    extra = sorted(keys - {"x", "y", "z", "t"})
                    missing = sorted({"x", "y", "z", "t"} - keys)
                    what = f"unknown key {extra[0]!r}" if extra else f"missing key {missing[0]!r}"
                    raise PlanError(file, plan, f"waypoints[{i}]", what)
                vals = [w["x"], w["y"], w["z"], w["t"]]
            elif isinstance(w, (list, tuple)):
                if len(w) != 4:
                    raise PlanError(file, plan, f"waypoints[{i}]", f"expected [x, y, z, t], got {len(w)} values")
                vals = list(w)
            else:
                raise PlanError(file, plan, f"waypoints[{i}]", "expected {x, y, z, t} or [x, y, z, t]")
            for k, v in zip("xyzt", vals):
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise PlanError(file, plan, f"waypoints[{i}].{k}", f"not a number: {v!r}")
            out[i] = vals
        arr = out
    return arr


def validate_waypoints(wp: np.ndarray, max_speed: float, file: str, plan: str) -> None:
    """Reject fewer than 2 waypoints, non-finite values, non-increasing times, too-fast segments."""
    if wp.shape[0] < 2:
        raise PlanError(file, plan, "waypoints", f"needs at least 2 waypoints, got {wp.shape[0]}")
    bad = ~np.isfinite(wp)
    if bad.any():
        i, k = map(int, np.argwhere(bad)[0])
        raise PlanError(file, plan, f"waypoints[{i}].{'xyzt'[k]}", f"not finite: {wp[i, k]}")
    dt = np.diff(wp[:, 3])
    if (dt <= 0).any():
        i = int(np.argmax(dt <= 0)) + 1
        raise PlanError(
            file, plan, f"waypoints[{i}].t", f"time {wp[i, 3]:g} s not after previous {wp[i - 1, 3]:g} s"
        )
    speed = np.linalg.norm(np.diff(wp[:, :3], axis=0), axis=1) / dt
    too_fast = speed > max_speed * (1 + SPEED_TOLERANCE)
    if too_fast.any():
        i = int(np.argmax(too_fast)) + 1
        raise PlanError(
            file,
            plan,
            f"waypoints[{i}]",
            f"segment from waypoint {i - 1} needs {speed[i - 1]:.3f} m/s > max_speed {max_speed:g} m/s",
        )


def _pydantic_error(e: ValidationError, file: str, plan: str | None, prefix: str = "") -> PlanError:
    err = e.errors()[0]
    loc = list(err["loc"])
    parts: list[str] = []
    for p in loc:
        if isinstance(p, int):
            parts[-1 if parts else 0 :] = [f"{parts[-1]}[{p}]" if parts else f"[{p}]"]
        else:
            parts.append(str(p))
    name = prefix + ".".join(parts) if parts else (prefix.rstrip(".") or "plan")
    msg = err["msg"]
    if err["type"] == "extra_forbidden":
        msg = "unknown key"
    elif err["type"] == "missing":
        msg = "missing"
    return PlanError(file, plan, name, msg)


def plan_from_dict(d: Any, file: str = "<input>", index: int | None = None) -> Plan:
    """Validate one plan mapping and return it as arrays. Raises :class:`PlanError`."""
    label = f"plans[{index}]" if index is not None else None
    if not isinstance(d, dict):
        raise PlanError(file, None, label or "plan", "expected a mapping")
    pid = d.get("id") if isinstance(d.get("id"), str) else None
    who = pid or label
    try:
        m = PlanModel.model_validate(d)
    except ValidationError as e:
        raise _pydantic_error(e, file, who) from None
    wp = _waypoint_array(m.waypoints, file, m.id)
    validate_waypoints(wp, m.max_speed, file, m.id)
    return Plan(m.id, m.priority, m.max_speed, wp, m.origin, m.start, source=file)


def _read_document(path: Path) -> Any:
    try:
        text = path.read_bytes()
    except OSError as e:
        raise PlanError(path, None, "file", e.strerror or str(e)) from None
    try:
        if path.suffix == ".json":
            return json.loads(text)
        return yaml.load(text, Loader=_Loader)
    except (yaml.YAMLError, json.JSONDecodeError, UnicodeDecodeError) as e:
        line = " ".join(str(e).split())
        raise PlanError(path, None, "syntax", line) from None


def _expand(paths: Iterable[str | os.PathLike]) -> list[Path]:
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix in PLAN_SUFFIXES and q.is_file())
            if not found:
                raise PlanError(p, None, "directory", "holds no .yaml, .yml or .json plan files")
            files.extend(found)
        elif p.exists():
            files.append(p)
        else:
            raise PlanError(p, None, "file", "no such file or directory")
    return files


def load_document(doc: Any, file: str) -> Scenario:
    """Plans and params from one parsed document (a plan mapping or a scenario with ``plans:``)."""
    if isinstance(doc, dict) and "plans" in doc:
        extra = sorted(set(doc) - {"plans", "params"})
        if extra:
            raise PlanError(file, None, extra[0], "unknown key")
        raw_plans = doc["plans"]
        if not isinstance(raw_plans, list):
            raise PlanError(file, None, "plans", "expected a list")
        try:
            params = Params.model_validate(doc.get("params") or {})
        except ValidationError as e:
            raise _pydantic_error(e, file, None, "params.") from None
        return Scenario([plan_from_dict(d, file, i) for i, d in enumerate(raw_plans)], params)
    return Scenario([plan_from_dict(doc, file)])


def load_plans(paths: Sequence[str | os.PathLike]) -> Scenario:
    """Load plan files, scenario files and directories of them; ids must be unique across all."""
    plans: list[Plan] = []
    params: dict[str, Any] = {}
    seen: dict[str, str] = {}
    for path in _expand(paths):
        sc = load_document(_read_document(path), str(path))
        for k, v in sc.params.model_dump(exclude_none=True).items():
            params.setdefault(k, v)
        for i, p in enumerate(sc.plans):
            if p.id in seen:
                raise PlanError(path, p.id, "id", f"duplicate id (first in {seen[p.id]})")
            seen[p.id] = str(path)
            plans.append(p)
    if not plans:
        raise PlanError(None, None, "plans", "no plans given")
    return Scenario(plans, Params(**params))


# ----------------------------------------------------------------------------------------------
# Resampling


MIN_LAST_STEP = 0.25  # fraction of tau: the shortest step a resampled or spliced plan keeps


def resample(waypoints: np.ndarray, tau: float) -> np.ndarray:
    """Resample a plan to equal spacing ``tau`` seconds by linear interpolation.

    Keeps the plan's own phase: samples at t0, t0 + tau, ... and always keeps the final waypoint,
    so the last step differs: it lies in [MIN_LAST_STEP, 1 + MIN_LAST_STEP) x tau. (A remainder of
    milliseconds would leave two samples so close in time that no resolution could move one
    without the other beyond max_speed; the hub splices revisions with the same gap.)
    A plan already spaced by tau is returned unchanged.
    """
    t = waypoints[:, 3]
    t0, t1 = float(t[0]), float(t[-1])
    n = int(math.floor((t1 - t0) / tau + 1e-9))
    grid = t0 + tau * np.arange(n + 1)
    remainder = t1 - grid[-1]
    if remainder > 1e-9 * max(1.0, abs(t1)) and (n == 0 or remainder >= MIN_LAST_STEP * tau):
        grid = np.append(grid, t1)
    else:
        grid[-1] = t1
    if grid.shape[0] == t.shape[0] and np.allclose(grid, t, rtol=0, atol=1e-9):
        return waypoints.copy()
    out = np.empty((grid.shape[0], 4))
    for k in range(3):
        out[:, k] = np.interp(grid, t, waypoints[:, k])
    out[:, 3] = grid
    return out


def position_at(waypoints: np.ndarray, times: np.ndarray | float) -> np.ndarray:
    """Linear interpolation of a plan's ENU position at the given times (clamped to the plan)."""
    t = waypoints[:, 3]
    times = np.asarray(times, dtype=float)
    return np.stack([np.interp(times, t, waypoints[:, k]) for k in range(3)], axis=-1)


# ----------------------------------------------------------------------------------------------
# Flat arrays for the numeric cores


@dataclass
class Traffic:
    """All plans stacked: ``points`` (N, 4) x, y, z, t; ``owner`` (N,) plan index; ``offsets`` (P+1,)."""

    ids: list[str]
    priority: np.ndarray
    max_speed: np.ndarray
    points: np.ndarray
    owner: np.ndarray
    offsets: np.ndarray

    @classmethod
    def from_plans(cls, plans: Sequence[Plan], tau: float | None = None) -> "Traffic":
        """Stack plans (resampled to ``tau`` first when given)."""
        wps = [resample(p.waypoints, tau) if tau else p.waypoints for p in plans]
        return cls.from_arrays(
            [p.id for p in plans], [p.priority for p in plans], [p.max_speed for p in plans], wps
        )

    @classmethod
    def from_arrays(cls, ids, priority, max_speed, waypoints: Sequence[np.ndarray]) -> "Traffic":
        counts = np.fromiter((w.shape[0] for w in waypoints), dtype=np.int64, count=len(waypoints))
        offsets = np.zeros(len(waypoints) + 1, dtype=np.int64)
        np.cumsum(counts, out=offsets[1:])
        points = np.concatenate(waypoints, axis=0) if waypoints else np.empty((0, 4))
        owner = np.repeat(np.arange(len(waypoints), dtype=np.int64), counts)
        return cls(
            list(ids),
            np.asarray(priority, dtype=np.int64),
            np.asarray(max_speed, dtype=np.float64),
            np.ascontiguousarray(points, dtype=np.float64),
            owner,
            offsets,
        )

    @property
    def n_plans(self) -> int:
        return len(self.ids)

    def plan_points(self, k: int) -> np.ndarray:
        return self.points[self.offsets[k] : self.offsets[k + 1]]

    def local_index(self, i: np.ndarray) -> np.ndarray:
        """Index of global waypoint rows ``i`` within their own plan."""
        return np.asarray(i) - self.offsets[self.owner[i]]

    def with_points(self, points: np.ndarray) -> "Traffic":
        return replace(self, points=np.ascontiguousarray(points, dtype=np.float64))


# ----------------------------------------------------------------------------------------------
# Writing


def dump_yaml(data: Any) -> str:
    return yaml.dump(data, Dumper=_Dumper, sort_keys=False, default_flow_style=None, width=120)


def write_plans(plans: Sequence[Plan], out_dir: str | os.PathLike) -> list[Path]:
    """Write ``OUT_DIR/<id>.yaml`` for every plan, atomically: all files or none are replaced.

    Each file is written to a temporary name in ``out_dir`` first and renamed only when all are
    written, so a failure leaves no half-written plan behind.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    staged: list[tuple[Path, Path]] = []
    try:
        for p in plans:
            fd, tmp = tempfile.mkstemp(prefix=f".{p.id}.", suffix=".tmp", dir=out)
            with os.fdopen(fd, "w") as f:
                f.write(dump_yaml(p.to_dict()))
            staged.append((Path(tmp), out / f"{p.id}.yaml"))
    except BaseException:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
        raise
    for tmp, dest in staged:
        os.replace(tmp, dest)
    return [dest for _, dest in staged]
