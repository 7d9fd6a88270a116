"""Who may fly and at what rank: the tokens file (the authority), drone authentication, the read token.

The tokens file maps each drone id to its token and, optionally, the priority and max speed the
authority grants it::

    uav0: 0b1f...                                   # plain: priority as declared, capped
    uav1: {token: 9c2e..., priority: 1, max_speed: 8.0}
    uav2: {token: 4d7a..., px4: {MPC_Z_VEL_MAX_DN: 1.0}}   # its airframe's PX4 limits, where not PX4's defaults

A drone never chooses its own rank: with the mapping form the hub uses the authority's
``priority`` whatever the drone declares, and caps the declared ``max_speed`` at the authority's
(a plan that needs more is rejected); with the plain form (or a mapping without ``priority``) the
declared priority is capped at ``HubConfig.max_declared_priority`` (default 0). What the hub
overrode is said in the ``accepted`` message and shown by ``GET /plans/{id}``. ``px4`` gives
the drone's own PX4 limits by parameter name (``utm4d.kinematics.PX4_LIMIT_PARAMETERS``): the hub's
revisions for it stay within them (over ``HubConfig.px4_limits``, the hub-wide ones).
"""

from __future__ import annotations

import hmac
import logging
import math
import os
import secrets
import stat
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import yaml

from ..kinematics import PX4_LIMIT_PARAMETERS, DynamicLimits
from ..plans import ID_PATTERN

log = logging.getLogger("utm4d.hub")

AUTHORITY_KEYS = ("token", "priority", "max_speed", "px4")
PRIORITY_RANGE = (-(2**31), 2**31 - 1)


@dataclass(frozen=True)
class Authority:
    """One tokens-file entry: the drone's token, and the priority / max speed (m/s) granted, if any."""

    token: str
    priority: int | None = None
    max_speed: float | None = None
    px4: Mapping[str, float] | None = None  # the drone's PX4 limits by parameter name (m/s, m/s^2, m/s^3)

    @property
    def plain(self) -> bool:
        return self.priority is None and self.max_speed is None and not self.px4


@dataclass(frozen=True)
class Grant:
    """What the hub flies a registered drone at, and what it changed from the drone's declaration."""

    priority: int
    max_speed: float  # m/s
    overridden: list[dict[str, Any]] = field(default_factory=list)  # [{field, declared, applied, why}]
    px4: dict[str, float] = field(default_factory=dict)  # the authority's PX4 limits for this drone


def grant(
    authority: Authority, declared_priority: int, declared_max_speed: float, plan_speed: float,
    max_declared_priority: int,
) -> Grant | str:
    """The rank a drone flies at (a :class:`Grant`), or why its plan is refused (str).

    ``plan_speed`` (m/s): the fastest segment of the declared plan. Priority: the authority's when
    it gives one, else the declared one capped at ``max_declared_priority``. Max speed: the
    declared one capped at the authority's; a plan faster than the authority's max speed is refused.
    """
    over: list[dict[str, Any]] = []
    if authority.priority is not None:
        priority, why = int(authority.priority), "set by the authority (tokens file)"
    else:
        priority, why = min(int(declared_priority), int(max_declared_priority)), \
            f"capped at --max-declared-priority {max_declared_priority}"
    if priority != declared_priority:
        over.append({"field": "priority", "declared": declared_priority, "applied": priority, "why": why})
    max_speed = float(declared_max_speed)
    if authority.max_speed is not None and authority.max_speed < max_speed:
        if plan_speed > authority.max_speed * (1 + 1e-6):
            return (f"bad plan: max_speed: the plan needs {plan_speed:.2f} m/s, the authority allows "
                    f"{authority.max_speed:g} m/s")
        max_speed = float(authority.max_speed)
        over.append({"field": "max_speed", "declared": float(declared_max_speed), "applied": max_speed,
                     "why": "capped by the authority (tokens file)"})
    return Grant(priority, max_speed, over, dict(authority.px4 or {}))


TOKENS_HEADER = """\
# utm4d hub tokens (the authority): one entry per drone, created by `utm4d serve`.
#   drone_id: TOKEN                                        priority as the drone declares it, capped
#                                                           by `serve --max-declared-priority` (default 0)
#   drone_id: {{token: TOKEN, priority: P, max_speed: V}}   the hub flies it at priority P and at most
#                                                           V m/s, whatever it declares (both optional)
# Add a drone with `utm4d serve --tokens {path} --add-drone ID [--priority P] [--max-speed V]` (prints
# the token once), or edit this file (the hub re-reads it when it changes; a new rank applies from the
# drone's next registration). Keep it private: mode 0600.
"""


def _entry(path: Path, drone_id: Any, value: Any) -> Authority:
    where = f"{path}: tokens: {drone_id}"
    if not isinstance(drone_id, str) or not ID_PATTERN.match(drone_id):
        raise ValueError(f"{path}: tokens: id {drone_id!r} must match [A-Za-z0-9_.-]+")
    if isinstance(value, str):
        value = {"token": value}
    elif not isinstance(value, dict):
        raise ValueError(f"{where}: expected a token or a mapping {{token, priority, max_speed, px4}}")
    unknown = sorted(str(k) for k in value if k not in AUTHORITY_KEYS)
    if unknown:
        raise ValueError(f"{where}: unknown key {unknown[0]!r} (expected token, priority, max_speed, px4)")
    token = value.get("token")
    if not isinstance(token, str) or len(token) < 8:
        raise ValueError(f"{where}: token: must be a string of at least 8 characters")
    priority = value.get("priority")
    if priority is not None and (isinstance(priority, bool) or not isinstance(priority, int)
                                 or not PRIORITY_RANGE[0] <= priority <= PRIORITY_RANGE[1]):
        raise ValueError(f"{where}: priority: must be an integer in [-2^31, 2^31 - 1], got {priority!r}")
    max_speed = value.get("max_speed")
    if max_speed is not None:
        if isinstance(max_speed, bool) or not isinstance(max_speed, (int, float)) or not (
                math.isfinite(max_speed) and 0 < max_speed <= 300):
            raise ValueError(f"{where}: max_speed: must be a number of m/s in (0, 300], got {max_speed!r}")
        max_speed = float(max_speed)
    px4 = value.get("px4")
    if px4 is not None:
        if not isinstance(px4, dict) or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in px4.values()):
            raise ValueError(f"{where}: px4: expected a mapping of PX4 parameter names to numbers "
                             f"({', '.join(PX4_LIMIT_PARAMETERS)})")
        px4 = {str(k): float(v) for k, v in px4.items()}
        try:
            DynamicLimits.from_px4_params(1.0, px4)
        except ValueError as e:
            raise ValueError(f"{where}: px4: {e}") from None
    return Authority(token, priority, max_speed, px4 or None)


def read_tokens(path: Path) -> dict[str, Authority]:
    """The tokens file as {drone id: :class:`Authority`}; ValueError (one line, never a token) if bad."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except OSError as e:
        raise ValueError(f"{path}: tokens: {e.strerror}") from None
    except yaml.YAMLError as e:  # never echo the file: PyYAML's message quotes the line (a token)
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise ValueError(f"{path}: tokens: not valid YAML ({getattr(e, 'problem', None) or 'syntax error'}{where})") from None
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: tokens: expected a mapping `drone_id: token`")
    return {k: _entry(path, k, v) for k, v in doc.items()}


def _write_tokens(path: Path, entries: Mapping[str, Authority]) -> None:
    """Atomic write, mode 0600 (mkstemp creates the file 0600)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    doc: dict[str, Any] = {}
    for k, a in entries.items():
        if a.plain:
            doc[k] = a.token
        else:
            doc[k] = {"token": a.token, **({"priority": a.priority} if a.priority is not None else {}),
                      **({"max_speed": a.max_speed} if a.max_speed is not None else {}),
                      **({"px4": dict(a.px4)} if a.px4 else {})}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(TOKENS_HEADER.format(path=path))
            if doc:
                f.write(yaml.safe_dump(doc, sort_keys=True, default_flow_style=None))
        os.chmod(tmp, 0o600)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def ensure_tokens_file(path: str | Path) -> bool:
    """Create an empty tokens file (mode 0600) if there is none. Returns True if it was created."""
    p = Path(path)
    if p.exists():
        return False
    _write_tokens(p, {})
    return True


def add_drone(path: str | Path, drone_id: str, priority: int | None = None, max_speed: float | None = None) -> str:
    """Generate a token for a new drone id in the tokens file (with the granted rank) and return it."""
    p = Path(path)
    if not ID_PATTERN.match(drone_id):
        raise ValueError(f"--add-drone: id {drone_id!r} must match [A-Za-z0-9_.-]+")
    entries = read_tokens(p) if p.exists() else {}
    if drone_id in entries:
        raise ValueError(f"{p}: tokens: {drone_id} already has a token (edit the file to rotate it)")
    value: dict[str, Any] = {"token": secrets.token_urlsafe(24)}
    if priority is not None:
        value["priority"] = priority
    if max_speed is not None:
        value["max_speed"] = max_speed
    entries[drone_id] = _entry(p, drone_id, value)  # the same checks as reading the file
    _write_tokens(p, entries)
    return entries[drone_id].token


class TokenStore:
    """The authority: drone id -> :class:`Authority`, from a YAML file re-read when it changes
    (drones can be added live), or from a mapping (``{id: token | Authority | dict}``, tests)."""

    def __init__(self, path: str | Path | None = None, tokens: Mapping[str, Any] | None = None):
        self.path = Path(path) if path is not None else None
        self._entries: dict[str, Authority] = {
            k: v if isinstance(v, Authority) else _entry(Path("<tokens>"), k, v) for k, v in (tokens or {}).items()
        }
        self._mtime: float | None = None
        if self.path is not None:
            self._reload(force=True)

    def _reload(self, force: bool = False) -> None:
        assert self.path is not None
        try:
            st = self.path.stat()
        except OSError as e:
            if force:
                raise ValueError(f"{self.path}: {e.strerror}") from None
            log.error("tokens file %s unreadable: %s (keeping the previous tokens)", self.path, e.strerror)
            return
        if not force and st.st_mtime == self._mtime:
            return
        if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
            log.warning("tokens file %s is readable by group/others (chmod 600 it)", self.path)
        self._entries = read_tokens(self.path)
        self._mtime = st.st_mtime

    def _fresh(self) -> None:
        if self.path is not None:
            try:
                self._reload()
            except ValueError as e:  # a bad edit of the file must not take the hub down
                log.error("%s (keeping the previous tokens)", e)

    def verify(self, drone_id: str, token: str) -> bool:
        """Constant-time check that ``token`` is the one of ``drone_id``."""
        self._fresh()
        entry = self._entries.get(drone_id)
        expected = entry.token if entry is not None else "\0" * 32
        ok = hmac.compare_digest(expected.encode(), token.encode())
        return ok and entry is not None

    def authority(self, drone_id: str) -> Authority | None:
        """The entry of ``drone_id`` (as last read), or None."""
        return self._entries.get(drone_id)

    def __contains__(self, drone_id: str) -> bool:
        return drone_id in self._entries

    def __len__(self) -> int:
        return len(self._entries)


def presented_token(headers: Mapping[str, str], query: Mapping[str, str]) -> str:
    """The read token a request presents: ``Authorization: Bearer T``, else ``?token=`` or
    ``?read_token=`` (a browser page cannot set headers on a WebSocket)."""
    auth = headers.get("authorization", "")
    if auth[:7].lower() == "bearer ":
        return auth[7:]
    return query.get("token") or query.get("read_token") or ""


def read_allowed(want: str | None, headers: Mapping[str, str], query: Mapping[str, str]) -> bool:
    """The one read-token check (HTTP routes and ``/ws/view``): open when no read token is set,
    else the presented token compared in constant time."""
    if not want:
        return True
    return hmac.compare_digest(want.encode(), presented_token(headers, query).encode())
