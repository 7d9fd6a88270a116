"""4D plans: file format, validation, resampling to tau, and the flat arrays the numeric cores use.

A plan is an ordered list of 4D waypoints (x, y, z in a local ENU frame, metres; t in seconds) with
a priority (larger wins) and the drone's max speed (m/s). Files are YAML (or the same structure as
JSON): one plan per file, or a scenario with a top-level ``plans:`` list and optional ``params:``.
"""

from __future__ import annotations

import difflib
import json
import math
import os
import re
import tempfile
import unicodedata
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

# Size limits, checked before anything is allocated (a plan spanning 1e12 s at tau 5 s would need
# terabytes). Monitoring takes about 300 bytes per resampled waypoint (the scale battery: 2.1 M
# waypoints, 625 MiB peak), so the traffic limit keeps a detect or resolve near 3 GiB.
MAX_PLAN_WAYPOINTS = 1_000_000  # resampled waypoints of one plan (58 days at tau 5 s)
MAX_TRAFFIC_WAYPOINTS = 10_000_000  # resampled waypoints of all plans together
MAX_DENSE_POINTS = 5_000_000  # points of a follower's reference curve (500 km at 0.1 m spacing)
MAX_FLIGHT_STEPS = 2_000_000  # follower steps of one flight (27.8 h at 20 Hz)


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
    delta: float | None = Field(default=None, gt=0, allow_inf_nan=False, description="safety distance, m")
    tau: float | None = Field(default=None, gt=0, allow_inf_nan=False, description="inter-waypoint period, s")
    cell: float | list[float] | None = Field(default=None, description="cell size, m")
    horizon: float | None = Field(default=None, gt=0, allow_inf_nan=False, description="time horizon, s")
    margin: float | None = Field(default=None, ge=0, allow_inf_nan=False, description="tracking margin, m")


class PadModel(BaseModel):
    """A shared take-off and landing pad as written in a scenario's ``pads:`` (ENU m)."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1)
    x: float = Field(allow_inf_nan=False)
    y: float = Field(allow_inf_nan=False)
    z: float = Field(default=0.0, allow_inf_nan=False)
    radius: float = Field(default=10.0, gt=0, allow_inf_nan=False, description="m")
    capacity: int = Field(default=1, ge=1, description="drones in the pad's column at once")


class PadList(BaseModel):
    pads: list[PadModel]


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
    return float(round(v, 6)) + 0.0  # + 0.0: no "-0.0" in files


@dataclass
class Scenario:
    plans: list[Plan]
    params: Params = field(default_factory=Params)
    pads: list[PadModel] = field(default_factory=list)  # declared shared pads (issue 26)


# ----------------------------------------------------------------------------------------------
# Loading and validation

PLAN_KEYS = ("id", "priority", "max_speed", "origin", "start", "waypoints")
SCENARIO_KEYS = ("plans", "params", "pads")
ORIGIN_KEYS = ("lat", "lon", "alt")
WAYPOINT_KEYS = ("x", "y", "z", "t")
_EXAMPLES = {  # what to write, for "missing" messages
    "id": "id: uav0",
    "max_speed": "max_speed: 4.0 (m/s)",
    "waypoints": "waypoints: [[x, y, z, t], ...] (ENU m, s)",
}
_PLAN_SHAPE = "a plan (id, max_speed, waypoints) or a scenario (plans: [...])"


def _did_you_mean(key: Any, known: Sequence[str]) -> str:
    """`` ; did you mean 'max_speed'?`` for a misspelt key, else the list of keys allowed."""
    close = difflib.get_close_matches(str(key).lower(), known, n=1, cutoff=0.6)
    if close:
        return f"; did you mean {close[0]!r}?"
    return f" (allowed: {', '.join(known)})"


def _check_keys(d: dict, known: Sequence[str], file: str, plan: str | None, prefix: str = "",
                suggest_from: Sequence[str] | None = None) -> None:
    """Refuse unknown keys before validation, so a misspelt ``max_sped`` is named as such (not as a
    missing ``max_speed``), with the closest allowed key as the suggestion."""
    for k in d:
        if k not in known:
            raise PlanError(file, plan, f"{prefix}{k}", "unknown key" + _did_you_mean(k, suggest_from or known))


def _number_hint(v: Any) -> str:
    """Why a value is not a number, and what to write instead."""
    if isinstance(v, str):
        try:
            x = float(v)
        except ValueError:
            return f"not a number: {v!r}"
        if re.fullmatch(r"\s*[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+\s*", v) and math.isfinite(x):
            return (f"not a number: {v!r} is text in YAML 1.1 (an exponent needs a dot and a sign): "
                    f"write {x:g} or {_yaml11_float(x)}")
        return f"not a number: {v!r} (quoted text): write it without quotes"
    return f"not a number: {v!r}"


def _yaml11_float(x: float) -> str:
    """``100.0`` -> ``1.0e+2``: scientific notation that YAML 1.1 (PyYAML) reads as a float."""
    m, e = f"{x:e}".split("e")
    m = m.rstrip("0")
    m = m + "0" if m.endswith(".") else m
    return f"{m}e{int(e):+d}"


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
                if keys != set(WAYPOINT_KEYS):
                    extra = sorted(map(str, keys - set(WAYPOINT_KEYS)))
                    missing = sorted(set(WAYPOINT_KEYS) - keys)
                    what = (f"unknown key {extra[0]!r}" + _did_you_mean(extra[0], WAYPOINT_KEYS) if extra
                            else f"missing key {missing[0]!r} (a waypoint is {{x, y, z, t}})")
                    raise PlanError(file, plan, f"waypoints[{i}]", what)
                vals = [w["x"], w["y"], w["z"], w["t"]]
            elif isinstance(w, (list, tuple)):
                if len(w) != 4:
                    raise PlanError(file, plan, f"waypoints[{i}]", f"expected [x, y, z, t], got {len(w)} values")
                vals = list(w)
            else:
                raise PlanError(file, plan, f"waypoints[{i}]", f"expected {{x, y, z, t}} or [x, y, z, t], got {w!r}")
            for k, v in zip("xyzt", vals):
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise PlanError(file, plan, f"waypoints[{i}].{k}", _number_hint(v))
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
    msg = err["msg"].removeprefix("Value error, ")
    if err["type"] == "extra_forbidden":
        msg = "unknown key"
    elif err["type"] == "missing":
        example = _EXAMPLES.get(str(loc[-1])) if loc else None
        msg = "missing" + (f": write {example}" if example else "")
    elif "input" in err and not isinstance(err["input"], (dict, list)):
        msg = f"{msg}, got {err['input']!r}"
    return PlanError(file, plan, name, msg)


def _check_id(d: dict, file: str, label: str | None) -> str:
    """The plan's id if it is valid; a clear error (what to write instead) if not."""
    if "id" not in d:
        raise PlanError(file, label, "id", f"missing: write {_EXAMPLES['id']}")
    pid = d["id"]
    if not isinstance(pid, str):
        raise PlanError(file, label, "id", f"expected text such as uav7, got {pid!r} (quote it: id: '{pid}')")
    if not ID_PATTERN.match(pid):
        ascii_ = unicodedata.normalize("NFKD", pid).encode("ascii", "ignore").decode()
        fixed = re.sub(r"[^A-Za-z0-9_.-]+", "_", ascii_).strip("_")
        hint = f"; e.g. {fixed!r}" if fixed else ""
        raise PlanError(file, label, "id", f"{pid!r} is not a valid id: use only ASCII letters, digits, '_', '.' "
                        f"and '-' ([A-Za-z0-9_.-]+{hint})")
    return pid


def plan_from_dict(d: Any, file: str = "<input>", index: int | None = None) -> Plan:
    """Validate one plan mapping and return it as arrays. Raises :class:`PlanError`."""
    label = f"plans[{index}]" if index is not None else None
    if not isinstance(d, dict):
        raise PlanError(file, None, label or "plan", f"expected a mapping (id, max_speed, waypoints), got {d!r:.60}")
    who = d["id"] if isinstance(d.get("id"), str) and ID_PATTERN.match(d["id"]) else label
    _check_keys(d, PLAN_KEYS, file, who)
    pid = _check_id(d, file, label)
    if isinstance(d.get("origin"), dict):
        _check_keys(d["origin"], ORIGIN_KEYS, file, pid, "origin.")
    try:
        m = PlanModel.model_validate(d)
    except ValidationError as e:
        raise _pydantic_error(e, file, pid) from None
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
    if doc is None:
        raise PlanError(file, None, "file", f"empty: write {_PLAN_SHAPE}")
    if isinstance(doc, list):
        raise PlanError(file, None, "file", "a list at the top level: put `plans:` above it (a scenario), "
                        f"or write {_PLAN_SHAPE}")
    if not isinstance(doc, dict):
        raise PlanError(file, None, "file", f"expected {_PLAN_SHAPE}, got {doc!r:.60}")
    if "plans" in doc:
        _check_keys(doc, SCENARIO_KEYS, file, None)
        raw_plans = doc["plans"]
        if not isinstance(raw_plans, list):
            raise PlanError(file, None, "plans", f"expected a list of plans (- id: ..., max_speed: ..., "
                            f"waypoints: ...), got {raw_plans!r:.60}")
        if not raw_plans:
            raise PlanError(file, None, "plans", "empty list: a scenario needs at least one plan "
                            "(- id: ..., max_speed: ..., waypoints: ...)")
        params_doc = doc.get("params") or {}
        if isinstance(params_doc, dict):
            _check_keys(params_doc, tuple(Params.model_fields), file, None, "params.")
        try:
            params = Params.model_validate(params_doc)
        except ValidationError as e:
            raise _pydantic_error(e, file, None, "params.") from None
        try:
            pads = PadList.model_validate({"pads": doc.get("pads") or []}).pads
        except ValidationError as e:
            raise _pydantic_error(e, file, None) from None
        names = [p.name for p in pads]
        dup = next((n for i, n in enumerate(names) if n in names[:i]), None)
        if dup is not None:
            raise PlanError(file, None, f"pads[{names.index(dup, names.index(dup) + 1)}].name", f"duplicate pad name {dup!r}")
        return Scenario([plan_from_dict(d, file, i) for i, d in enumerate(raw_plans)], params, pads)
    # one plan: a scenario's keys are suggested too (`plan:` -> `plans:`), `params` needs `plans`
    if "params" in doc:
        raise PlanError(file, None, "plans", "missing: a file with params: lists its plans under plans: [...]")
    _check_keys(doc, PLAN_KEYS, file, doc.get("id") if isinstance(doc.get("id"), str) else None,
                suggest_from=PLAN_KEYS + SCENARIO_KEYS)
    return Scenario([plan_from_dict(doc, file)])


def load_plans(paths: Sequence[str | os.PathLike]) -> Scenario:
    """Load plan files, scenario files and directories of them; ids must be unique across all."""
    plans: list[Plan] = []
    params: dict[str, Any] = {}
    seen: dict[str, str] = {}
    pads: list[PadModel] = []
    pad_names: dict[str, str] = {}
    for path in _expand(paths):
        sc = load_document(_read_document(path), str(path))
        for i, pad in enumerate(sc.pads):
            if pad.name in pad_names:
                raise PlanError(path, None, f"pads[{i}].name", f"duplicate pad name {pad.name!r} "
                                f"(first in {pad_names[pad.name]})")
            pad_names[pad.name] = str(path)
            pads.append(pad)
        for k, v in sc.params.model_dump(exclude_none=True).items():
            params.setdefault(k, v)
        for i, p in enumerate(sc.plans):
            if p.id in seen:
                raise PlanError(path, p.id, "id", f"duplicate id (first in {seen[p.id]}): all plans given "
                                "at once (files, scenarios, directories) are one airspace and need unique ids")
            seen[p.id] = str(path)
            plans.append(p)
    if not plans:
        raise PlanError(None, None, "plans", "no plans given")
    return Scenario(plans, Params(**params), pads)


# ----------------------------------------------------------------------------------------------
# Resampling


MIN_LAST_STEP = 0.25  # fraction of tau: the shortest step a resampled or spliced plan keeps


def resampled_count(t0: float, t1: float, tau: float) -> float:
    """How many waypoints resampling [t0, t1] (s) to ``tau`` (s) makes, without making them
    (a float: ``inf`` for a span no array could hold). ValueError for a tau that is not positive and finite."""
    if not (math.isfinite(tau) and tau > 0):
        raise ValueError(f"tau must be a positive, finite number of seconds, got {tau}")
    steps = (t1 - t0) / tau
    return steps + 2.0 if math.isfinite(steps) else math.inf


def check_resampled_size(plans: Sequence["Plan"], tau: float) -> None:
    """Refuse, before allocating, plans whose resampling to ``tau`` would exceed
    :data:`MAX_PLAN_WAYPOINTS` (one plan) or :data:`MAX_TRAFFIC_WAYPOINTS` (all): PlanError with the numbers."""
    total = 0.0
    for p in plans:
        t0, t1 = float(p.waypoints[0, 3]), float(p.waypoints[-1, 3])
        count = resampled_count(t0, t1, tau)
        if count > MAX_PLAN_WAYPOINTS:
            raise PlanError(p.source, p.id, "waypoints",
                            f"too long to resample: {t1 - t0:g} s at tau {tau:g} s make {count:.4g} waypoints, "
                            f"over the limit of {MAX_PLAN_WAYPOINTS:,} per plan (utm4d.plans.MAX_PLAN_WAYPOINTS): "
                            f"use a larger --tau or split the plan")
        total += max(count, p.waypoints.shape[0])
    if total > MAX_TRAFFIC_WAYPOINTS:
        sources = sorted({str(p.source) for p in plans})
        where = sources[0] if len(sources) == 1 else f"{len(sources)} files"
        raise PlanError(where, None, "plans",
                        f"too much traffic: {len(plans):,} plans resampled to tau {tau:g} s make {total:.4g} "
                        f"waypoints, over the limit of {MAX_TRAFFIC_WAYPOINTS:,} (utm4d.plans.MAX_TRAFFIC_WAYPOINTS): "
                        f"use a larger --tau or fewer plans")


def dense_count(waypoints: np.ndarray, spacing: float) -> float:
    """How many points :func:`utm4d.generator.densify` makes at ``spacing`` m (without making them)."""
    seg = np.linalg.norm(np.diff(waypoints[:, :3], axis=0), axis=1)
    return float(np.ceil(seg / spacing).sum()) + waypoints.shape[0]


def check_flight_size(plan: "Plan", spacing: float, rate_hz: float, extra_s: float = 0.0) -> None:
    """Refuse, before allocating, a flight whose reference curve (``spacing`` m) or follower steps
    (``rate_hz`` over the plan + ``extra_s``) exceed :data:`MAX_DENSE_POINTS` / :data:`MAX_FLIGHT_STEPS`."""
    dense = dense_count(plan.waypoints, spacing)
    if not dense <= MAX_DENSE_POINTS:
        length = float(np.linalg.norm(np.diff(plan.waypoints[:, :3], axis=0), axis=1).sum())
        raise PlanError(plan.source, plan.id, "waypoints",
                        f"too long to fly: {length:.4g} m at {spacing:g} m spacing make {dense:.4g} reference "
                        f"points, over the limit of {MAX_DENSE_POINTS:,} (utm4d.plans.MAX_DENSE_POINTS): split the plan")
    duration = float(plan.waypoints[-1, 3] - plan.waypoints[0, 3]) + extra_s
    steps = duration * rate_hz
    if not steps <= MAX_FLIGHT_STEPS:
        raise PlanError(plan.source, plan.id, "waypoints",
                        f"too long to fly: {duration:.4g} s at {rate_hz:g} Hz make {steps:.4g} follower steps, "
                        f"over the limit of {MAX_FLIGHT_STEPS:,} (utm4d.plans.MAX_FLIGHT_STEPS): split the plan")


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
    count = resampled_count(t0, t1, tau)
    if count > MAX_PLAN_WAYPOINTS:
        raise ValueError(f"resampled to tau {tau:g} s, {t1 - t0:g} s make {count:.4g} waypoints, over the "
                         f"limit of {MAX_PLAN_WAYPOINTS:,} per plan")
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
        """Stack plans (resampled to ``tau`` first when given; PlanError when that would exceed the size limits)."""
        if tau:
            check_resampled_size(plans, tau)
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


def file_mode() -> int:
    """The mode a plain ``open(path, "w")`` would give a new file: 0o666 less the umask (read from
    /proc where available, so no thread ever sees a changed umask)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return 0o666 & ~int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def _stage(dest: Path, data: str | bytes) -> Path:
    """Write ``data`` to a temporary file next to ``dest`` (mode per the umask); returns its path."""
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
    try:
        os.fchmod(fd, file_mode())  # mkstemp creates 0600
        with os.fdopen(fd, "wb" if isinstance(data, bytes) else "w") as f:
            f.write(data)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return Path(tmp)


def atomic_write(files: dict[str | os.PathLike, str | bytes]) -> list[Path]:
    """Write every ``path: data`` atomically, all or none: each is staged in its directory and
    renamed only when all are written, so a failure leaves no half-written file behind. New files
    get the mode the umask gives (not mkstemp's 0600)."""
    staged: list[tuple[Path, Path]] = []
    try:
        for path, data in files.items():
            dest = Path(path)
            dest.parent.mkdir(parents=True, exist_ok=True)
            staged.append((_stage(dest, data), dest))
    except BaseException:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
        raise
    for tmp, dest in staged:
        os.replace(tmp, dest)
    return [dest for _, dest in staged]


def write_plans(plans: Sequence[Plan], out_dir: str | os.PathLike) -> list[Path]:
    """Write ``OUT_DIR/<id>.yaml`` for every plan, atomically: all files or none are replaced."""
    out = Path(out_dir)
    return atomic_write({out / f"{p.id}.yaml": dump_yaml(p.to_dict()) for p in plans})
