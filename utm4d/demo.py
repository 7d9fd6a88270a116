"""``utm4d demo``: the paper's three in-flight tests (section 4.2, Fig. 14-16) end to end, in one process.

One event loop owns everything: the hub (:class:`utm4d.hub.HubServer`, uvicorn on a free loopback
port, a temporary SQLite journal and tokens file), one mocked PX4 per drone
(:class:`utm4d.mock_vehicle.MockVehicle`, real MAVLink over UDP) and one :func:`utm4d.flight.fly`
per drone with its hub link (:func:`utm4d.hub_client.flight_link`, real WebSocket). All drones
share one plan clock (plan t = 0 is the same UNIX instant for all of them). Scenarios:

1. uav0 + uav1 (priorities 0 and 1): conflict at t = 15 s; the hub revises only uav0; both finish
   on schedule with the 4D follower; their flown distance stays >= delta (Fig. 14).
2. uav0 + uav1 + uav2 (uav2's plan 7.5 s longer): the same resolution, no conflict with uav2 (Fig. 15).
3. as 2, but uav0 flies with the constant-speed follower (cruise = its current plan's mean speed,
   the paper's 2.7 m/s) and, after its first revision, the hub no longer resolves (monitoring only):
   uav0 runs late and comes closer than delta to uav2 (Fig. 16) -- why the 4D follower matters.

Numeric post-processing (:func:`pair_distances`, :func:`drone_report`) is pure numpy on the flown
logs; :func:`run_demo` is the async I/O layer; :func:`cli_demo` the command.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import signal
import socket
import sys
import tempfile
import time
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .plans import Plan, load_plans

log = logging.getLogger("utm4d.demo")

DATA_DIR = Path(__file__).resolve().parent / "data" / "inflight"  # packaged copy of flightplans/uav*.yaml
SAFETY_DISTANCE = 10.0  # m, delta of the paper's in-flight tests
TAU = 5.0  # s
HORIZON = 60.0  # s: the whole plan is in view from the registration on
START_LEAD = 16.0  # s from launch to plan t = 0: connect, arm, take off to 10 m, reach the first waypoint
START_LEAD_PX4 = 35.0  # s, the same on real PX4 SITL (armable ~4 s after start, slower take-off and holds)
PX4_MARGIN = 3.0  # m, the hub's tracking margin with real PX4 vehicles (--px4)
SETTLE = 1.5  # s flown after the last plan's last waypoint time
FINISH_TOLERANCE = 0.5  # s, "on schedule" (the paper: 37.46 / 37.51 s for 37.5 s)
ARRIVE_RADIUS = 0.5  # m from the final waypoint that counts as "reached" for the live line
POLL = 0.1  # s between looks at the hub's state for live lines
NO_RESOLUTION_FREEZE = 1e9  # s: a hub freeze this long moves no waypoint (monitoring only)


@dataclass(frozen=True)
class ScenarioSpec:
    number: int
    title: str
    figure: str
    drones: tuple[str, ...]
    followers: dict[str, str]  # drone id -> follower name (others: DEFAULT_FOLLOWER)
    resolve_once: bool = False  # after the first revision the hub only monitors (moves no waypoint)
    plans_file: str | None = None  # a packaged scenario file (utm4d/data/inflight) instead of one file per drone


SCENARIOS: dict[int, ScenarioSpec] = {
    1: ScenarioSpec(1, "two drones, conflict at 15 s, priorities 0 and 1", "Fig. 14", ("uav0", "uav1"), {}),
    2: ScenarioSpec(2, "three drones, uav2's plan 7.5 s longer", "Fig. 15", ("uav0", "uav1", "uav2"), {}),
    3: ScenarioSpec(3, "as 2, uav0 flies its revision at constant speed, no re-resolution", "Fig. 16",
                    ("uav0", "uav1", "uav2"), {"uav0": "constant"}, resolve_once=True),
    4: ScenarioSpec(4, "the ring: eight drones through one point at one instant (flightplans/ring.yaml)",
                    "issue 25", tuple(f"ring{k}" for k in range(8)), {}, plans_file="ring.yaml"),
}


@dataclass
class DemoConfig:
    scenario: int = 1
    safety_distance: float = SAFETY_DISTANCE  # m
    tau: float = TAU  # s
    horizon: float = HORIZON  # s
    margin: float | None = None  # m; None: the hub's DEFAULT_MARGIN
    start_lead: float | None = None  # s; None: START_LEAD (mock) or START_LEAD_PX4 (real PX4)
    settle: float = SETTLE  # s
    seed: int | None = 0  # mock vehicles' random seed (drift); vehicle i uses seed + i
    plans: Sequence[Plan] | None = None  # default: the packaged uav0-2 (or flightplans/ when present)
    default_follower: str | None = None  # None: utm4d.follower.DEFAULT_FOLLOWER
    px4: str | None = None  # a PX4 SITL build folder: fly real PX4 SIH instances instead of the mock
    status: Any = None  # a utm4d.progress.FleetStatus fed with every flight's samples and events


@dataclass
class DemoEvent:
    t: float  # s on the shared plan clock (negative before the start)
    kind: str  # conflict | conflict_status | revision | ack | applied | started | reached | landed | info
    drone: str | None
    text: str

    def line(self) -> str:
        return f"[t={self.t:+7.2f} s] {self.text}"


@dataclass
class DroneReport:
    id: str
    priority: int
    follower: str
    status: str
    revisions: int  # revisions flown (applied by the drone)
    finish_time: float | None  # s, plan clock
    scheduled_finish: float  # s, of the plan flown (last revision)
    space_error_mean: float | None  # m
    space_error_max: float | None
    time_error_mean: float | None  # s (absolute)
    time_error_max: float | None
    length_m: float | None

    @property
    def finish_error(self) -> float | None:
        return None if self.finish_time is None else self.finish_time - self.scheduled_finish


@dataclass
class PairReport:
    a: str
    b: str
    min_distance: float  # m, flown (both logs on the shared plan clock)
    t_min: float  # s
    safety_distance: float  # m

    @property
    def below(self) -> bool:
        return self.min_distance < self.safety_distance


@dataclass
class DemoResult:
    scenario: int
    title: str
    figure: str
    safety_distance: float
    tau: float
    margin: float
    start: float  # UNIX s of plan t = 0
    wall_time: float  # s from launch to the end
    drones: list[DroneReport]
    pairs: list[PairReport]
    conflicts: list[dict[str, Any]]  # the hub's conflict records (GET /conflicts entries)
    events: list[DemoEvent]
    logs: dict[str, Any] = field(default_factory=dict)  # id -> FlightLog
    waypoints: dict[str, np.ndarray] = field(default_factory=dict)  # id -> plan flown (last revision)
    original: dict[str, np.ndarray] = field(default_factory=dict)  # id -> plan as registered
    flight_events: dict[str, list[str]] = field(default_factory=dict)  # id -> utm4d.flight events

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (no logs)."""
        return {
            "scenario": self.scenario,
            "title": self.title,
            "figure": self.figure,
            "safety_distance": self.safety_distance,
            "tau": self.tau,
            "margin": self.margin,
            "start": self.start,
            "wall_time_s": self.wall_time,
            "drones": [
                {
                    "id": d.id, "priority": d.priority, "follower": d.follower, "status": d.status,
                    "revisions": d.revisions, "finish_time": d.finish_time, "scheduled_finish": d.scheduled_finish,
                    "finish_error": d.finish_error, "space_error_mean": d.space_error_mean,
                    "space_error_max": d.space_error_max, "time_error_mean": d.time_error_mean,
                    "time_error_max": d.time_error_max, "length_m": d.length_m,
                    # the plan as registered and the last one flown (x, y, z m ENU, t s plan clock)
                    "original": self.original[d.id].tolist() if d.id in self.original else None,
                    "waypoints": self.waypoints[d.id].tolist() if d.id in self.waypoints else None,
                }
                for d in self.drones
            ],
            "pairs": [
                {"a": p.a, "b": p.b, "min_distance": p.min_distance, "t_min": p.t_min,
                 "safety_distance": p.safety_distance, "below_safety_distance": p.below}
                for p in self.pairs
            ],
            "conflicts": self.conflicts,
            "events": [{"t": e.t, "kind": e.kind, "drone": e.drone, "text": e.text} for e in self.events],
        }


# ---------------------------------------------------------------------------------------------
# Plans


def default_plans(ids: Sequence[str] = ("uav0", "uav1", "uav2"), plans_file: str | None = None) -> list[Plan]:
    """The in-flight test plans: the packaged copy (``utm4d/data/inflight``), which
    ``tests/test_inflight.py`` keeps identical to ``flightplans/uav*.yaml`` (and
    ``tests/test_ring.py`` ``flightplans/ring.yaml``, the one-file ``plans_file``)."""
    files = [DATA_DIR / plans_file] if plans_file else [DATA_DIR / f"{i}.yaml" for i in ids]
    by_id = {p.id: p for p in load_plans(files).plans}
    return [by_id[i] for i in ids]


# ---------------------------------------------------------------------------------------------
# Numeric post-processing (pure)


def pair_distances(logs: dict[str, Any], safety_distance: float, dt: float = 0.05) -> list[PairReport]:
    """Minimum flown distance per drone pair: both logs interpolated on a common ``dt`` grid over
    the span where both were logged (same plan clock), vectorised per pair."""
    ids = sorted(logs)
    out = []
    for ia, a in enumerate(ids):
        for b in ids[ia + 1 :]:
            la, lb = logs[a], logs[b]
            if la.t.shape[0] < 2 or lb.t.shape[0] < 2:
                continue
            t0, t1 = max(la.t[0], lb.t[0]), min(la.t[-1], lb.t[-1])
            if t1 <= t0:
                continue
            t = np.arange(t0, t1 + 1e-9, dt)
            pa = np.column_stack([np.interp(t, la.t, la.pos[:, k]) for k in range(3)])
            pb = np.column_stack([np.interp(t, lb.t, lb.pos[:, k]) for k in range(3)])
            d = np.linalg.norm(pa - pb, axis=1)
            k = int(np.argmin(d))
            out.append(PairReport(a, b, float(d[k]), float(t[k]), safety_distance))
    return out


def _f(v: Any) -> float | None:
    return None if v is None or not math.isfinite(float(v)) else float(v)


def drone_report(plan: Plan, follower: str, status: str, revisions: int, metrics: dict[str, Any] | None,
                 waypoints: np.ndarray) -> DroneReport:
    m = metrics or {}
    se, te = m.get("space_error") or {}, m.get("time_error") or {}
    return DroneReport(
        plan.id, int(plan.priority), follower, status, revisions, _f(m.get("finish_time")),
        float(waypoints[-1, 3]), _f(se.get("mean")), _f(se.get("max")), _f(te.get("mean")), _f(te.get("max")),
        _f(m.get("length_m")),
    )


def _num(v: float | None, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    widths = [max(len(h), *(len(r[k]) for r in rows)) if rows else len(h) for k, h in enumerate(head)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths)).rstrip()]
    lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip() for r in rows]
    return lines


def format_result(r: DemoResult) -> str:
    """The final table: per drone finish vs schedule and errors; per pair minimum flown distance vs delta."""
    lines = [
        f"scenario {r.scenario} ({r.figure}): {r.title}; delta {r.safety_distance:g} m, tau {r.tau:g} s, "
        f"hub margin {r.margin:g} m; {r.wall_time:.1f} s wall time",
    ]
    rows = [
        (d.id, str(d.priority), d.follower, str(d.revisions), _num(d.finish_time), _num(d.scheduled_finish),
         _num(d.finish_error, "+.2f"), _num(d.space_error_mean), _num(d.space_error_max),
         _num(d.time_error_mean), _num(d.time_error_max), d.status)
        for d in r.drones
    ]
    lines += _table(("drone", "prio", "follower", "revisions", "finish_s", "schedule_s", "late_s",
                     "space_mean_m", "space_max_m", "time_mean_s", "time_max_s", "status"), rows)
    lines.append("")
    rows = [
        (f"{p.a}-{p.b}", _num(p.min_distance), _num(p.t_min, ".1f"), f"{p.safety_distance:g}",
         "BELOW delta" if p.below else "ok")
        for p in r.pairs
    ]
    lines += _table(("pair", "min_flown_m", "at_t_s", "delta_m", "separation"), rows)
    if r.conflicts:
        lines.append("")
        rows = [
            (str(c["id"]), "-".join(c["drones"]), _num(c["time"] - r.start, ".1f"), _num(c["distance"]),
             c["status"], ",".join(f"{v['drone']}#{v['revision']}" for v in c["resolution"]["revisions"]) or "-")
            for c in r.conflicts
        ]
        lines += _table(("conflict", "drones", "predicted_t_s", "predicted_m", "status", "revisions"), rows)
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Live lines from the hub's state (polled; no log scraping)


class _Watcher:
    """Turns changes of the hub's state and of the flights into :class:`DemoEvent` s."""

    def __init__(self, hub: Any, start: float, on_event: Callable[[DemoEvent], Any] | None,
                 safety_distance: float, resolve_once: bool = False):
        self.hub = hub
        self.resolve_once = resolve_once
        self.start = start
        self.on_event = on_event
        self.delta = safety_distance
        self.events: list[DemoEvent] = []
        self._conflicts: dict[int, str] = {}
        self._revisions: dict[str, int] = {}
        self._acks: set[tuple[str, int]] = set()

    def t(self) -> float:
        return time.time() - self.start

    def emit(self, kind: str, drone: str | None, text: str) -> None:
        e = DemoEvent(self.t(), kind, drone, text)
        self.events.append(e)
        if self.on_event is not None:
            self.on_event(e)

    def poll(self) -> None:
        hub = self.hub
        for cid, rec in list(hub.conflicts.items()):
            old = self._conflicts.get(cid)
            if old is None:
                self.emit("conflict", None,
                          f"conflict {cid} found: {rec.a} and {rec.b} predicted {rec.distance:.2f} m apart at "
                          f"t={rec.time - self.start:.1f} s (delta {self.delta:g} m)")
            elif old != rec.status:
                self.emit("conflict_status", None, f"conflict {cid} ({rec.a}, {rec.b}): {rec.status}")
            self._conflicts[cid] = rec.status
        for d in list(hub.drones.values()):
            seen = self._revisions.get(d.id, 0)
            for r in d.history:
                if r.revision > seen:
                    refs = (r.reason or {}).get("conflicts", [])
                    why = ", ".join(f"conflict {c['conflict_id']} with {c['other']} at t={c['t']:.1f} s" for c in refs)
                    self.emit("revision", d.id, f"revision {r.revision} sent to {d.id} ({why or 'no reason'}): "
                              f"{d.waypoints.shape[0]} waypoints")
                    self._revisions[d.id] = r.revision
                    if self.resolve_once and hub.config.freeze_s < NO_RESOLUTION_FREEZE:
                        # from now on every waypoint is frozen: the hub keeps monitoring and
                        # reporting conflicts but moves nothing (the paper's third in-flight test)
                        hub.config.freeze = NO_RESOLUTION_FREEZE
                        self.emit("info", None, "resolve once: the hub no longer re-resolves (monitoring only)")
                if r.acked_at is not None and (d.id, r.revision) not in self._acks:
                    self._acks.add((d.id, r.revision))
                    self.emit("ack", d.id, f"{d.id} {'acked' if r.accepted else 'refused'} revision {r.revision}")

    async def run(self) -> None:
        while True:
            self.poll()
            await asyncio.sleep(POLL)


class _Progress:
    """Per-drone live lines from the flight samples (called in the flight loop; must not block)."""

    def __init__(self, watcher: _Watcher, plan: Plan, forward: Callable[[Any], Any] | None):
        self.w = watcher
        self.plan = plan
        self.forward = forward
        self.started = False
        self.reached = False
        self.final = np.asarray(plan.waypoints[-1, :3], dtype=float)

    def revised(self, waypoints: np.ndarray) -> None:
        self.final = np.asarray(waypoints[-1, :3], dtype=float)

    def __call__(self, s: Any) -> None:
        if self.forward is not None:
            self.forward(s)
        if not self.started:
            self.started = True
            self.w.emit("started", self.plan.id, f"{self.plan.id} started its plan")
        if not self.reached and float(np.linalg.norm(s.position - self.final)) < ARRIVE_RADIUS:
            self.reached = True
            self.w.emit("reached", self.plan.id, f"{self.plan.id} reached its last waypoint "
                        f"(within {ARRIVE_RADIUS:g} m) at t={s.t:.2f} s")


def free_udp_port() -> int:
    """A UDP port free right now on 127.0.0.1 (for MAVSDK's ``udpin``)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---------------------------------------------------------------------------------------------
# The run (async I/O layer)


def _with_status(forward: Callable[[Any], Any] | None, status: Any) -> Callable[[Any], Any] | None:
    """``forward`` (the hub link's sample hook), then the status line's bookkeeping."""
    if status is None:
        return forward

    def on_sample(s: Any) -> None:
        if forward is not None:
            forward(s)
        status.sample(s)

    return on_sample


def _status_events(status: Any, plan: Plan, epoch: float) -> Callable[[str], Any] | None:
    if status is None:
        return None
    status.add(plan.id, float(plan.waypoints[-1, 3]), epoch)
    return lambda text: status.event(plan.id, text)


async def run_demo(config: DemoConfig | None = None, on_event: Callable[[DemoEvent], Any] | None = None,
                   stop: asyncio.Event | None = None, drones_in_process: int | None = None,
                   serve: Callable[[str], Any] | None = None) -> DemoResult:
    """Run one scenario: hub, mocked PX4s and flights, all owned here; returns when every drone landed.

    ``stop`` (set on Ctrl-C by the CLI) makes every flight hold and land; the result then holds what
    was flown. ``drones_in_process``: total drones in this event loop (several demos at once).
    ``serve`` (``--serve``): awaited with the hub's base URL and the result once the flights are
    over (the result's wall time ends there), the hub (live page, replay from its journal) staying
    up until it returns.
    """
    from . import hub as hubmod
    from .flight import fly
    from .follower import DEFAULT_FOLLOWER
    from .hub_client import flight_link
    from .mock_vehicle import MockVehicle, fleet_configs

    cfg = config or DemoConfig()
    spec = SCENARIOS[cfg.scenario]
    plans = list(cfg.plans) if cfg.plans is not None else default_plans(spec.drones, spec.plans_file)
    default_follower = cfg.default_follower or DEFAULT_FOLLOWER
    followers = {p.id: spec.followers.get(p.id, default_follower) for p in plans}
    px4 = cfg.px4 is not None
    # real PX4 tracks worse than the mock, and worse still on a loaded machine (its flights here:
    # up to 0.6 m off the plan and 0.3 s late; a run beside a full test suite came within 9.75 m
    # at the 2 m default): a wider tracking margin when the hub resolves for real autopilots
    default_margin = max(hubmod.DEFAULT_MARGIN, PX4_MARGIN) if px4 else hubmod.DEFAULT_MARGIN
    margin = default_margin if cfg.margin is None else float(cfg.margin)
    # every drone follows (logs) until the last plan is over + settle: the pairwise distances cover the
    # whole scenario and a late drone still gets a finish time; it costs no wall time
    t_last = max(float(p.waypoints[-1, 3]) for p in plans)
    settle = {p.id: cfg.settle + t_last - float(p.waypoints[-1, 3]) for p in plans}
    stop = stop or asyncio.Event()
    t_launch = time.time()
    lead = cfg.start_lead if cfg.start_lead is not None else (START_LEAD_PX4 if px4 else START_LEAD)

    async with contextlib.AsyncExitStack() as vehicles:
        # the autopilots first (a real PX4 takes ~1 s to start), so that the plan clock starts
        # ``lead`` s after they are all up
        if px4:
            from . import px4sitl
            from .mock_vehicle import DEFAULT_HOME, plan_home

            urls = []
            for i, p in enumerate(plans):
                task = asyncio.ensure_future(asyncio.to_thread(px4sitl.start, cfg.px4,
                                                               home=plan_home(p, DEFAULT_HOME, i)))
                try:
                    inst = await asyncio.shield(task)
                except asyncio.CancelledError:  # the start goes on in its thread: stop what it starts
                    with contextlib.suppress(Exception):
                        await asyncio.to_thread((await task).stop)
                    raise
                vehicles.push_async_callback(asyncio.to_thread, inst.stop)
                urls.append(inst.url)
            what = f"{len(plans)} real PX4 SITL (SIH) instances"
        else:
            mock_cfgs = fleet_configs(plans, base_port=free_udp_port(), armable_after_s=0.0, seed=cfg.seed)
            for c in mock_cfgs[1:]:
                c.target_port = free_udp_port()
            for c in mock_cfgs:
                await vehicles.enter_async_context(MockVehicle(c))
            urls = [f"udpin://127.0.0.1:{c.port}" for c in mock_cfgs]
            what = f"{len(plans)} mocked PX4 vehicles"
        start_dt = datetime.now(timezone.utc) + timedelta(seconds=lead)
        start = start_dt.timestamp()
        with tempfile.TemporaryDirectory(prefix="utm4d-demo-") as tmp:
            tokens_path = Path(tmp) / "tokens.yaml"
            # the demo is the authority of its own scenario: each drone's rank is its plan's
            tokens = {p.id: hubmod.add_drone(tokens_path, p.id, p.priority, p.max_speed) for p in plans}
            hub_cfg = hubmod.HubConfig(safety_distance=cfg.safety_distance, tau=cfg.tau, horizon=cfg.horizon,
                                       margin=margin)
            hub = hubmod.Hub(hub_cfg, hubmod.TokenStore(tokens_path), hubmod.Journal(Path(tmp) / "journal.sqlite"))
            watcher = _Watcher(hub, start, on_event, cfg.safety_distance, resolve_once=spec.resolve_once)
            results: dict[str, Any] = {}
            clients: dict[str, Any] = {}
            async with hubmod.HubServer(hub) as server:
                watcher.emit("info", None, f"hub on {server.url}; {what}; plan t=0 in {lead:g} s; "
                             + ", ".join(f"{p.id} ({followers[p.id]})" for p in plans))
                if serve is not None:
                    watcher.emit("info", None, f"live page: {server.url}/ (the hub stays up after the run until Ctrl-C)")

                async def one(plan: Plan, url: str) -> None:
                    async with flight_link(server.url, plan, tokens[plan.id], start_dt) as hooks:
                        clients[plan.id] = hooks["client"]
                        progress = _Progress(watcher, plan, _with_status(hooks["on_sample"], cfg.status))
                        client = hooks["client"]
                        client.on_revision = lambda u, pr=progress: pr.revised(u.plan.waypoints)
                        r = await fly(plan, url, follower=followers[plan.id],
                                      start_at=start_dt, settle_s=settle[plan.id],
                                      connect_timeout_s=60.0 if px4 else 20.0, stop=stop,
                                      plan_updates=hooks["plan_updates"], on_sample=progress,
                                      drones_in_process=drones_in_process or len(plans),
                                      name=f"fly {plan.id}", on_event=_status_events(cfg.status, plan, start))
                    results[plan.id] = r
                    fin = (r.metrics or {}).get("finish_time")
                    how = "landed" if "landed and disarmed" in r.events else "done (landing not confirmed)"
                    watcher.emit("landed", plan.id, f"{plan.id} {how}: {r.status}; finish "
                                 f"{_num(fin)} s (schedule {r.waypoints[-1, 3]:.2f} s), "
                                 f"{client.revision} revision{'' if client.revision == 1 else 's'} flown")

                watch = asyncio.create_task(watcher.run(), name="utm4d-demo-watch")
                try:
                    async with asyncio.TaskGroup() as tg:
                        for p, url in zip(plans, urls):
                            tg.create_task(one(p, url), name=f"utm4d-demo-{p.id}")
                finally:
                    watch.cancel()
                    with contextlib.suppress(asyncio.CancelledError):
                        await watch
                    watcher.poll()
                conflicts = [c.to_dict() for c in hub.conflicts.values()]
                drones = [
                    drone_report(p, followers[p.id], results[p.id].status, clients[p.id].revision,
                                 results[p.id].metrics, results[p.id].waypoints)
                    for p in plans
                ]
                logs = {p.id: results[p.id].log for p in plans}
                result = DemoResult(
                    cfg.scenario, spec.title, spec.figure, cfg.safety_distance, cfg.tau, margin, start,
                    time.time() - t_launch, drones, pair_distances(logs, cfg.safety_distance), conflicts,
                    watcher.events, logs, {p.id: np.asarray(results[p.id].waypoints) for p in plans},
                    {p.id: p.waypoints for p in plans}, {p.id: list(results[p.id].events) for p in plans},
                )
                if serve is not None and not stop.is_set():  # the summary first, then the hub stays up
                    await serve(server.url, result)
    return result


# ---------------------------------------------------------------------------------------------
# Plots (Fig. 14-16: 3D paths, pairwise distances against the delta line)


def write_plots(result: DemoResult, out_dir: str | Path) -> list[Path]:
    """``scenarioN_paths3d.png``, ``scenarioN_distances.png``, ``scenarioN.json`` and one flight
    CSV per drone (``scenarioN_<id>.csv``) in ``out_dir``. Returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .tracking import write_log_csv

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = result.scenario
    files: list[Path] = []

    fig = plt.figure(figsize=(7, 5.5))
    ax = fig.add_subplot(projection="3d")
    for k, (pid, lg) in enumerate(sorted(result.logs.items())):
        color = f"C{k}"
        orig = result.original[pid]
        ax.plot(*orig[:, :3].T, ":", color=color, lw=1, label=f"{pid} plan")
        flown = result.waypoints[pid]
        if flown.shape != orig.shape or not np.allclose(flown, orig):
            ax.plot(*flown[:, :3].T, "--", color=color, lw=1, label=f"{pid} revised plan")
        if lg.t.shape[0]:
            ax.plot(*lg.pos.T, "-", color=color, lw=1.6, label=f"{pid} flown")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_zlabel("z up (m)")
    z_top = max([float(w[:, 2].max()) for w in result.original.values()] + [1.0])
    ax.set_zlim(0.0, 1.5 * z_top)
    ax.set_box_aspect((1.0, 1.0, 0.35))
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(f"(a) scenario {n}: 3D trajectories flown")
    files.append(out / f"scenario{n}_paths3d.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 3.6))
    ids = sorted(result.logs)
    for ia, a in enumerate(ids):
        for b in ids[ia + 1 :]:
            la, lb = result.logs[a], result.logs[b]
            if la.t.shape[0] < 2 or lb.t.shape[0] < 2:
                continue
            t = np.arange(max(la.t[0], lb.t[0]), min(la.t[-1], lb.t[-1]), 0.05)
            d = np.linalg.norm(
                np.column_stack([np.interp(t, la.t, la.pos[:, k]) - np.interp(t, lb.t, lb.pos[:, k]) for k in range(3)]),
                axis=1,
            )
            ax.plot(t, d, lw=1.2, label=f"{a}-{b}")
    ax.axhline(result.safety_distance, color="r", ls="--", lw=1, label=f"delta {result.safety_distance:g} m")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("distance (m)")
    ax.set_ylim(bottom=0)
    ax.set_title(f"(b) scenario {n}: distances between UAVs")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    files.append(out / f"scenario{n}_distances.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    files.append(out / f"scenario{n}.json")
    files[-1].write_text(json.dumps(result.to_dict(), indent=1) + "\n")
    for pid, lg in sorted(result.logs.items()):
        if lg.t.shape[0]:
            files.append(out / f"scenario{n}_{pid}.csv")
            write_log_csv(lg, files[-1])
    return files


# ---------------------------------------------------------------------------------------------
# CLI


def cli_demo(args: Any) -> int:
    """``utm4d demo``: options already parsed; raises ValueError for bad option values."""
    if args.scenario not in SCENARIOS:
        raise ValueError(f"--scenario: expected one of {', '.join(map(str, SCENARIOS))}, got {args.scenario}")
    if args.plot is not None:
        p = Path(args.plot)
        if p.exists() and not p.is_dir():
            raise ValueError(f"--plot: {p} exists and is not a directory")
    if getattr(args, "px4", None) is not None:
        from .px4sitl import Px4Error, check_build

        try:
            check_build(args.px4)
        except Px4Error as e:
            raise ValueError(f"--px4: {e}") from None
    from .flight import setup_logging

    setup_logging(args.log_level)  # also routes MAVSDK's own log lines through logging
    from . import progress

    out = sys.stderr if args.json else sys.stdout
    line = progress.StatusLine(out, every=getattr(args, "status_every", None) or progress.DEFAULT_EVERY)
    progress.route_logging(line)
    fleet = progress.FleetStatus()

    def on_event(e: DemoEvent) -> None:
        line.message(e.line())

    interrupted = False
    holding = False  # --serve: the run is over, the hub is up until Ctrl-C
    reported = False  # --serve: the summary was printed before holding

    def report(result: DemoResult) -> None:
        if args.plot is not None:
            files = write_plots(result, args.plot)
            print(f"wrote {len(files)} files to {args.plot}/", file=out)
        if args.json:
            json.dump(result.to_dict(), sys.stdout, separators=(",", ":"))
            sys.stdout.write("\n")
        else:
            print()
            print(format_result(result))
        sys.stdout.flush()

    async def main() -> DemoResult:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        release = asyncio.Event()
        me = asyncio.current_task()

        async def hold(url: str, result: DemoResult) -> None:
            nonlocal holding, reported
            holding = True
            line.finish()
            report(result)
            reported = True
            print(f"utm4d demo: run over; live page {url}/ , replay {url}/?replay=latest ; "
                  "the hub stays up until Ctrl-C", file=out, flush=True)
            await release.wait()

        def interrupt() -> None:
            if holding:  # --serve after the run: Ctrl-C is the normal end
                print("utm4d demo: stopping the hub", file=sys.stderr, flush=True)
                release.set()
                return
            if stop.is_set():  # second Ctrl-C: give up on the landings
                assert me is not None
                me.cancel()
                return
            print("utm4d demo: stopping: every drone holds and lands (Ctrl-C again to quit now)", file=sys.stderr,
                  flush=True)
            stop.set()
            nonlocal interrupted
            interrupted = True

        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, interrupt)
        try:
            config = DemoConfig(scenario=args.scenario, seed=args.seed, default_follower=getattr(args, "follower", None),
                                px4=getattr(args, "px4", None), status=fleet)
            async with progress.ticker(line, fleet.text):
                return await run_demo(config, on_event, stop, serve=hold if getattr(args, "serve", False) else None)
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)

    from .px4sitl import Px4Error
    from .vehicle_link import VehicleError, VehicleTimeout

    try:
        result = asyncio.run(main())
    except Px4Error as e:
        print(f"utm4d: error: demo: {e}", file=sys.stderr)
        return 1
    except asyncio.CancelledError:
        print("utm4d demo: interrupted", file=sys.stderr)
        return 130
    except BaseExceptionGroup as eg:  # from the flights' TaskGroup
        failed, rest = eg.split(VehicleError)
        if failed is None or rest is not None:
            raise
        for e in failed.exceptions:  # a mocked vehicle that never became ready: one line per drone
            print(f"utm4d: error: demo: {e}", file=sys.stderr)
        return 3 if all(isinstance(e, VehicleTimeout) for e in failed.exceptions) else 1
    if not reported:
        report(result)
    if interrupted:
        return 130
    ok = all(d.status == "completed" for d in result.drones)
    # a flown loss where the hub was to keep the drones apart fails the run (scenario 3 shows one on
    # purpose: its hub only monitors after the first revision)
    losses = [] if SCENARIOS[args.scenario].resolve_once else [p for p in result.pairs if p.below]
    for p in losses:
        print(f"utm4d demo: flown loss of separation: {p.a}-{p.b} {p.min_distance:.2f} m < delta "
              f"{p.safety_distance:g} m at t={p.t_min:.1f} s", file=sys.stderr)
    return 0 if ok and not losses else 1
