"""Numeric core of one monitoring cycle (pure: arrays in, arrays out, no I/O; runs in a worker thread).

Estimated trajectories (:func:`estimate_trajectory`) of every drone inside the horizon, conflict
detection on them, the resolution (:func:`_resolve`: the one call into :mod:`utm4d.deconfliction`),
and the revised plans (:func:`splice_revision`: the plan plus the resolution's displacement, exact
outside the moved span and inside the freeze window).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Mapping

import numpy as np

from ..deconfliction import PX4_DYNAMICS, grid_detector, resolve_continuous, resolve_geometric
from ..deconfliction.zones import ZoneStage
from ..kinematics import DynamicLimits, Infeasible, make_feasible
from ..monitoring import detect_continuous
from ..plans import MIN_LAST_STEP, SPEED_TOLERANCE, Traffic, position_at
from ..zones import PROHIBITED, ZoneIndex, merge_events, zone_pieces
from .config import REVISION_SPEED_HEADROOM, HubConfig

_UNHEARD_PRIORITY = 2**62  # effective priority of a drone that cannot receive revisions
REACH = 3.0  # separations: plans closer than this to a conflicting one are resolved with it
_SAME_TIME = 1e-9  # s: knots closer than this are one knot


def estimate_trajectory(
    waypoints: np.ndarray,
    now: float,
    horizon: float,
    tau: float,
    schedule_offset: float = 0.0,
    anchor: np.ndarray | None = None,
    phase: float = 0.0,
    boundary: float | None = None,
) -> np.ndarray:
    """A drone's estimated 4D trajectory inside ``[now, now + horizon]`` sampled every tau.

    ``waypoints`` (n, 4) x, y, z (m) and t (hub s); the plan is shifted by ``schedule_offset`` s
    (> 0: late) and, if ``anchor`` (x, y, z at ``now``) is given, starts at the reported position and
    rejoins the plan at its next waypoint (a drone reporting before its plan starts, flying to its
    start or waiting there, is predicted on its way to its first waypoint: it is in the air, and
    what it flies before the plan is airspace too). Samples at ``phase + k tau`` (hub s; the hub passes the
    shifted plan's first waypoint time, so the samples fall on the plan's own tau grid in plan time
    and a revision lands where the next cycle samples it), preceded by the anchor at ``now`` and
    followed by the final waypoint if it falls inside the horizon; as in :func:`plans.resample`, a
    final step under ``MIN_LAST_STEP`` tau joins the step before (the final waypoint replaces the
    last grid sample), so no two samples are a sliver of time apart. ``boundary`` (hub s, the end
    of the freeze window): one more sample there, so that a revision may start right at it, unless
    it falls within ``MIN_LAST_STEP`` tau before another sample (that one is then the boundary).
    Returns (m, 4), possibly empty (plan over or beyond the horizon).
    """
    wp = waypoints.copy()
    wp[:, 3] += schedule_offset
    end = now + horizon
    if wp[-1, 3] <= now or wp[0, 3] > end:
        return np.empty((0, 4))
    lead: list[float] = []
    if anchor is not None:  # from where it is now (before its plan starts too: on its way to its start)
        future = wp[wp[:, 3] > now + 1e-6]
        wp = np.vstack([np.append(np.asarray(anchor, dtype=float), now), future])
        lead = [now]
    start = max(wp[0, 3], now)
    k0 = math.ceil((start - phase) / tau - 1e-9)
    if lead and phase + k0 * tau - now < 1e-3:
        k0 += 1
    k1 = math.floor((min(wp[-1, 3], end) - phase) / tau + 1e-9)
    times = np.concatenate([lead, phase + tau * np.arange(k0, k1 + 1)])
    t_end = float(wp[-1, 3])
    if t_end <= end:
        if times.size > len(lead) and t_end - times[-1] <= 1e-3:
            times = times[:-1]  # the final waypoint is on the grid: it closes it
        if times.size > max(len(lead), 1) and t_end - times[-1] < MIN_LAST_STEP * tau:
            times = times[:-1]  # a sliver of a final step joins the step before
        if times.size == 0 or t_end - times[-1] > 1e-3:
            times = np.append(times, t_end)
    if times.size == 0:
        return np.empty((0, 4))
    if boundary is not None and times[0] < boundary < times[-1]:
        k = int(np.searchsorted(times, boundary))
        if times[k] - boundary >= MIN_LAST_STEP * tau and boundary - times[k - 1] > 1e-3:
            times = np.insert(times, k, boundary)
    return np.column_stack([position_at(wp, times), times])


def estimate_all(drones: list["DroneSnapshot"], now: float, horizon: float, tau: float,
                 boundary: float | None = None) -> list[np.ndarray]:
    """:func:`estimate_trajectory` of every drone at once (vectorised over the whole fleet; the same
    samples and positions, to rounding): no Python loop over waypoints or samples."""
    n = len(drones)
    if n == 0:
        return []
    counts = np.fromiter((d.waypoints.shape[0] for d in drones), dtype=np.int64, count=n)
    starts = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(counts, out=starts[1:])
    wp = np.concatenate([d.waypoints for d in drones])
    owner = np.repeat(np.arange(n), counts)
    offset = np.fromiter((d.schedule_offset for d in drones), dtype=float, count=n)
    t = wp[:, 3] + offset[owner]
    first, last = t[starts[:-1]], t[starts[1:] - 1]
    end = now + horizon
    active = (last > now) & (first <= end)
    has_anchor = np.fromiter((d.anchor is not None for d in drones), dtype=bool, count=n)
    anchored = active & has_anchor  # from where it is now (before its plan starts too)
    # knots: the shifted plan; an anchored drone starts at its anchor at `now`, then its knots after now
    keep = ~anchored[owner] | (t > now + 1e-6)
    anchor_xyz = np.array([d.anchor if d.anchor is not None else (0.0, 0.0, 0.0) for d in drones], dtype=float)
    k_owner = np.concatenate([owner[keep], np.flatnonzero(anchored)])
    k_t = np.concatenate([t[keep], np.full(int(anchored.sum()), now)])
    k_xyz = np.concatenate([wp[keep, :3], anchor_xyz[anchored]])
    order = np.lexsort((k_t, k_owner))
    k_owner, k_t, k_xyz = k_owner[order], k_t[order], k_xyz[order]
    # sample times: [now if anchored] + the plan's grid (phase + k tau) + the final waypoint rules
    phase = wp[starts[:-1], 3] + offset
    start = np.where(anchored, now, np.maximum(first, now))
    k0 = np.ceil((start - phase) / tau - 1e-9)
    k0 += anchored & (phase + k0 * tau - now < 1e-3)
    k1 = np.floor((np.minimum(last, end) - phase) / tau + 1e-9)
    n_grid = np.maximum(k1 - k0 + 1, 0).astype(np.int64)
    lead = anchored.astype(np.int64)
    closes = last <= end  # the final waypoint is inside the horizon
    last_t = np.where(n_grid > 0, phase + (k0 + n_grid - 1) * tau, now)  # last sample so far (lead if no grid)
    drop = closes & (n_grid > 0) & (last - last_t <= 1e-3)
    n_grid -= drop
    last_t = np.where(n_grid > 0, phase + (k0 + n_grid - 1) * tau, now)
    drop = closes & (lead + n_grid > np.maximum(lead, 1)) & (last - last_t < MIN_LAST_STEP * tau)
    n_grid -= drop
    last_t = np.where(n_grid > 0, phase + (k0 + n_grid - 1) * tau, now)
    append = closes & ((lead + n_grid == 0) | (last - last_t > 1e-3))
    size = np.where(active, lead + n_grid + append, 0)
    # all samples, flat: owner, time
    s_owner = np.repeat(np.arange(n), size)
    pos_in = np.arange(int(size.sum())) - np.repeat(np.cumsum(size) - size, size)
    s_lead = pos_in < lead[s_owner]
    s_final = append[s_owner] & (pos_in == size[s_owner] - 1)
    grid_t = phase[s_owner] + (k0[s_owner] + pos_in - lead[s_owner]) * tau
    s_t = np.where(s_lead, now, np.where(s_final, last[s_owner], grid_t))
    if boundary is not None and s_t.size:  # one more sample at the end of the freeze window
        s_start = np.cumsum(size) - size
        nonempty = size > 0
        t0 = np.where(nonempty, s_t[np.minimum(s_start, s_t.size - 1)], np.inf)
        t1 = np.where(nonempty, s_t[np.minimum(s_start + size - 1, s_t.size - 1)], -np.inf)
        big = 4.0 * (horizon + tau) + 1.0  # drones apart on one time axis: searchsorted per drone
        key = (s_t - now) + s_owner * big
        cand = np.flatnonzero((t0 < boundary) & (boundary < t1))
        if cand.size:
            k = np.searchsorted(key, (boundary - now) + cand * big)
            ok = (s_t[k] - boundary >= MIN_LAST_STEP * tau) & (boundary - s_t[k - 1] > 1e-3)
            ins = k[ok]
            s_t = np.insert(s_t, ins, boundary)
            s_owner = np.insert(s_owner, ins, cand[ok])
            size[cand[ok]] += 1
    # positions: piecewise linear per drone, all at once on one time axis (drones kept apart)
    span = float(max(np.abs(k_t - now).max(initial=0.0), np.abs(s_t - now).max(initial=0.0))) * 2.0 + 1.0
    kx = (k_t - now) + k_owner * span
    sx = (s_t - now) + s_owner * span
    xyz = np.stack([np.interp(sx, kx, k_xyz[:, c]) for c in range(3)], axis=-1)
    out = np.column_stack([xyz, s_t])
    bounds = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(size, out=bounds[1:])
    empty = np.empty((0, 4))
    return [out[bounds[k]:bounds[k + 1]] if size[k] else empty for k in range(n)]


def splice_revision(
    plan: np.ndarray, times: np.ndarray, displacement: np.ndarray, moved: np.ndarray, rejoin: float,
    delay: np.ndarray | None = None, max_speed: float | None = None, limits: DynamicLimits | None = None,
    smooth: bool = True,
) -> np.ndarray:
    """The revised plan: ``plan`` (n, 4; plan s) plus the resolution's displacement field.

    ``times`` (m,) plan s of the estimate's samples, ``displacement`` (m, 3) m the resolution moved
    each, ``moved`` (m,) bool. The displacement D(t) is piecewise linear through the samples from
    the sample before the first moved one to the sample after the last moved one (D = 0 at every
    unmoved sample), and 0 outside that span; when the last moved sample closes the estimate before
    the plan ends, D returns to 0 at ``rejoin`` s after it (or at the plan's end). The result keeps
    every plan waypoint (displaced by D at its time: unchanged outside the span, so a plan's corners
    are kept where nothing moved) and adds the samples' times inside the span. Since the sample
    before the first moved one is frozen, the plan is unchanged up to it: the freeze window holds
    exactly. ``delay`` (m,) s, the resolution's time change of each sample (its speed/time stage:
    0 up to a slowed segment, its delay after): the revised plan reaches each original point
    that much later, piecewise linearly between the samples, and the whole rest of the plan after
    the last sample keeps the last sample's delay (a delay is not caught up).

    With ``max_speed`` (m/s; the hub passes max_speed x REVISION_SPEED_HEADROOM) the
    return to the plan after the estimate's end takes as long as it must to keep every segment of
    the return within it (``rejoin`` doubled, up to the plan's end; the segments the resolver made
    inside the estimate are not its business): the resolver only saw the horizon, so a return
    within ``rejoin`` of a big displacement at its edge (drones converging just inside it) made a
    revision that failed max_speed and was never sent, cycle after cycle, while the conflict came
    closer.

    With ``limits`` the splice is then made dynamically feasible after the last frozen sample
    (:func:`utm4d.kinematics.make_feasible`: no sliver, within max_speed, acceleration and jerk,
    the plan's own knots kept); :class:`~utm4d.kinematics.Infeasible` when it cannot be.
    ``smooth`` False: slivers and max_speed only (acceleration and jerk as the resolver left them).
    """
    out = _splice_within(plan, times, displacement, moved, rejoin, delay, max_speed)
    if limits is None or not np.any(moved):
        return out
    first = int(np.flatnonzero(moved)[0])
    t_from = float(times[first - 1]) if first > 0 else float(times[0]) - _SAME_TIME
    return make_feasible(out, t_from, limits, reference=plan, smooth=smooth)


def _splice_within(
    plan: np.ndarray, times: np.ndarray, displacement: np.ndarray, moved: np.ndarray, rejoin: float,
    delay: np.ndarray | None, max_speed: float | None,
) -> np.ndarray:
    """:func:`splice_revision` before its feasibility stage: the return after the estimate's end
    stretched until it is within ``max_speed``."""
    if max_speed is None or not np.any(moved) or int(np.flatnonzero(moved)[-1]) + 1 < times.shape[0]:
        return _splice(plan, times, displacement, moved, rejoin, delay)
    limit = max_speed * (1 + SPEED_TOLERANCE)
    span = max(float(plan[-1, 3]) - float(times[-1]), rejoin)
    end = float(times[-1]) + (float(delay[-1]) if delay is not None and len(delay) else 0.0)  # the estimate's end, delayed
    r = rejoin
    while True:
        out = _splice(plan, times, displacement, moved, r, delay)
        seg = out[:, 3] > end - _SAME_TIME  # the return's segments and the rest (not the resolver's own)
        seg = seg[1:] & seg[:-1]
        dt = np.diff(out[:, 3])
        speed = np.linalg.norm(np.diff(out[:, :3], axis=0), axis=1) / np.where(dt > 0, dt, 1.0)
        if r >= span or not (seg & (speed > limit)).any():
            return out
        r = min(2.0 * r, span)


def _splice(
    plan: np.ndarray, times: np.ndarray, displacement: np.ndarray, moved: np.ndarray, rejoin: float,
    delay: np.ndarray | None,
) -> np.ndarray:
    """:func:`splice_revision` with a fixed ``rejoin`` (s)."""
    idx = np.flatnonzero(moved)
    if idx.size == 0:
        return plan.copy()
    m = times.shape[0]
    lo, hi = max(int(idx[0]) - 1, 0), int(idx[-1]) + 1
    kt = np.asarray(times[lo : min(hi, m - 1) + 1], dtype=float)
    kd = np.where(np.asarray(moved[lo : min(hi, m - 1) + 1], dtype=bool)[:, None],
                  np.asarray(displacement[lo : min(hi, m - 1) + 1], dtype=float), 0.0)
    t_plan_end = float(plan[-1, 3])
    # a sample within _SAME_TIME of a plan knot is that knot (its exact time: a sample 2e-16 s
    # before the plan's end must not leave the end knot outside D's support)
    near = np.clip(np.searchsorted(plan[:, 3], kt), 1, plan.shape[0] - 1)
    below, above = plan[near - 1, 3], plan[near, 3]
    kt = np.where(np.abs(kt - below) <= _SAME_TIME, below, np.where(np.abs(kt - above) <= _SAME_TIME, above, kt))
    if moved[0]:  # nothing before it to ramp from: D starts as it is (not reached by the hub)
        kt, kd = np.r_[kt[0] - _SAME_TIME, kt], np.vstack([np.zeros(3), kd])
    if hi >= m and kt[-1] < t_plan_end - _SAME_TIME:
        kt, kd = np.r_[kt, min(kt[-1] + rejoin, t_plan_end)], np.vstack([kd, np.zeros(3)])
    extra = kt[(kt >= plan[0, 3]) & (kt <= t_plan_end)]
    t_all = np.union1d(plan[:, 3], extra)
    keep = np.r_[True, np.diff(t_all) > _SAME_TIME]
    t_all = t_all[keep]
    base = position_at(plan, t_all)
    exact = np.searchsorted(plan[:, 3], t_all)  # plan knots keep their exact coordinates
    on_knot = (exact < plan.shape[0]) & (np.abs(plan[np.minimum(exact, plan.shape[0] - 1), 3] - t_all) <= _SAME_TIME)
    base[on_knot] = plan[exact[on_knot], :3]
    d = np.stack([np.interp(t_all, kt, kd[:, k], left=0.0, right=0.0) for k in range(3)], axis=-1)
    if delay is None or not np.any(delay):
        return np.column_stack([base + d, t_all])
    # the time field: 0 before the first delayed sample, through the samples, then held
    later = np.asarray(delay, dtype=float)
    t_new = t_all + np.interp(t_all, np.asarray(times, dtype=float), later, left=0.0, right=float(later[-1]))
    return np.column_stack([base + d, t_new])


@dataclass
class DroneSnapshot:
    """What the cycle needs of one drone (hub frame, hub seconds)."""

    id: str
    priority: int
    max_speed: float
    waypoints: np.ndarray  # (n, 4) hub frame, hub s
    schedule_offset: float
    anchor: np.ndarray | None  # (3,) m at `now`, or None
    movable: bool  # connected (can hear a revision)
    # -- sharing the airspace with other monitors (utm4d.cluster); the defaults are the single hub
    owned: bool = True  # this cycle may revise it (False: another monitor's drone, seen in the halo)
    rank: int | None = None  # the priority the resolver ranks it at; None: priority (unheard: above all)
    px4_limits: Mapping[str, float] | None = None  # its own PX4 limits (the authority's), over the hub's
    grounded: bool = False  # on the ground and its plan not started: it may start later (a ground hold)
    reslot: bool = False  # late on the ground: ``waypoints`` is its plan moved to a new take-off slot, sent

    def effective_rank(self) -> int:
        if self.rank is not None:
            return int(self.rank)
        return int(self.priority) if self.movable else _UNHEARD_PRIORITY


@dataclass
class PairEvent:
    """Detected conflicts between two drones in one cycle (before resolution)."""

    a: int  # snapshot indices, a < b
    b: int
    time: float  # hub s of the closest conflicting waypoint pair
    distance: float  # m
    t_a: float  # hub s of a's waypoint in that pair
    t_b: float


@dataclass
class CycleResult:
    now: float
    n_points: int
    events: list[PairEvent]
    revised: dict[int, np.ndarray]  # snapshot index -> revised plan (hub frame, hub s)
    moved_pairs: dict[int, set[int]]  # snapshot index -> other drones whose conflicts moved it
    remaining: int
    iterations: int
    unresolved: list[tuple[int, int]]
    duration: float  # s of compute
    # losses of separation (< delta) left between the waypoints of the (revised) estimated
    # trajectories, linearly interpolated: (a, b, hub s of the minimum, distance m)
    continuous: list[tuple[int, int, float, float]] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)  # s per stage: estimate, detect, resolve, splice
    resolved_drones: int = 0  # drones handed to the resolver (the conflicts' neighbourhood)
    # stays in active prohibited zones (as published) predicted after this cycle's revisions:
    # (drone, zone id, hub s of entry, hub s of exit); and those the resolver gave up on
    zone_infringements: list[tuple[int, str, float, float]] = field(default_factory=list)
    zone_unresolved: list[tuple[int, str, str]] = field(default_factory=list)  # (drone, zone id, reason)
    # revisions sent over PX4's acceleration / jerk limits (smoothed, they would not have separated
    # the drones, or could not be smoothed): (drone, reason); separation comes first
    over_limits: list[tuple[int, str]] = field(default_factory=list)


def _pair_events(traffic: Traffic, pairs: np.ndarray) -> list[PairEvent]:
    """Group waypoint pairs by drone pair; keep the closest pair of each (vectorised)."""
    if pairs.shape[0] == 0:
        return []
    pts, own = traffic.points, traffic.owner
    i, j = pairs[:, 0], pairs[:, 1]
    swap = own[i] > own[j]
    i, j = np.where(swap, j, i), np.where(swap, i, j)
    d = np.linalg.norm(pts[i, :3] - pts[j, :3], axis=1)
    key = own[i] * traffic.n_plans + own[j]
    order = np.lexsort((d, key))
    first = np.flatnonzero(np.r_[True, key[order][1:] != key[order][:-1]])
    best = order[first]
    return [
        PairEvent(
            int(own[i[k]]), int(own[j[k]]), float(0.5 * (pts[i[k], 3] + pts[j[k], 3])), float(d[k]),
            float(pts[i[k], 3]), float(pts[j[k], 3]),
        )
        for k in best
    ]


def frozen_samples(traffic: Traffic, now: float, freeze: float, movable: np.ndarray) -> np.ndarray:
    """Samples the resolution may not move: those of drones that cannot hear a revision, and per
    drone every sample up to and including its first one at or after ``now + freeze`` (so the
    displacement of a revision ramps up only after the freeze window: the plan is unchanged on
    [now, now + freeze))."""
    t = traffic.points[:, 3]
    cand = np.where(t >= now + freeze, t, np.inf)
    starts = traffic.offsets[:-1]
    boundary = np.minimum.reduceat(cand, starts) if t.size else np.empty(0)
    return (t <= boundary[traffic.owner] + _SAME_TIME) | ~movable[traffic.owner]


def _resolve(traffic: Traffic, cfg: HubConfig, frozen: np.ndarray, zones: ZoneStage | None = None,
             pinned: np.ndarray | None = None, may_start_later: np.ndarray | bool = False):
    """The hub's one call into the resolver (:mod:`utm4d.deconfliction`), at delta + margin.

    Continuous mode (the default): the chain of :func:`resolve_continuous` with the hysteresis
    (triggered below delta + margin - clearance, pushed to delta + margin + clearance). Revisions
    may also slow a plan down after its freeze window (the speed/time stage; spliced by
    :func:`splice_revision`); an estimate's first sample is the drone now (frozen) and its last the
    horizon, not a landing, so no end is pinned, and no plan in the air starts later (its first
    sample after the freeze window is frozen as the boundary); ``may_start_later`` (P,) the plans of
    drones still on the ground, which may (a ground hold), their take-off point ``pinned``. ``zones`` (continuous mode): the plans also kept
    out of the active prohibited zones. The structure stages (altitude layers, pad sequencing:
    :mod:`utm4d.deconfliction.flows`, :mod:`~utm4d.deconfliction.pads`) are strategic, for plans
    before take-off (``utm4d resolve``), not for an estimate over the next minute: off here. The
    resolver stops at ``cycle_budget`` s (the cycle's deadline), what is left waits for the next cycle.
    Its pushes keep to PX4's default climb, descent, acceleration and jerk limits
    (``PX4_DYNAMICS``), and each drone's revision is then made feasible for its own limits by
    :func:`splice_revision` (from where it is and how fast it moves). Pushes held to max_speed
    only were made feasible after the fact by slowing them down, which undid the separation they
    made: in fast time (500 drones at the paper's density, seed 21, no perturbation, 2026-12-25)
    they left 2 flown loss events (closest 37.4 m), a p95 path deviation of 107 m and flights
    lasting twice as many cycles, against 0, 48 m and on time. Separation before smoothness: when
    the limited pushes leave pairs unresolved (a conflict found late, tight geometry), the pushes
    held to max_speed only are tried too and the answer leaving fewer unresolved is taken (the
    feasible one on a tie).
    """
    common = dict(cell=cfg.cell, direction=cfg.direction, max_iterations=cfg.max_iterations, frozen=frozen,
                  margin=cfg.margin, altitude_limits=(cfg.min_altitude, cfg.max_altitude))
    if cfg.mode == "continuous":
        t0 = time.perf_counter()
        # a delay past half the horizon only moves the conflict out of sight (two drones held
        # 41 s in the air and meeting again after it, seen in tests/test_hub.py): at most that
        kw = dict(clearance=cfg.clearance_m, trigger=cfg.trigger_m, pin_ends=False, may_start_later=may_start_later,
                  pinned=pinned, zones=zones, layers=0, pads=False, max_delay=0.5 * cfg.horizon)
        res = resolve_continuous(traffic, cfg.safety_distance, cfg.tau, **common, **kw, budget=cfg.cycle_budget_s,
                                 dynamics=PX4_DYNAMICS)
        left = cfg.cycle_budget_s - (time.perf_counter() - t0) if cfg.cycle_budget_s is not None else None
        if res.unresolved and (left is None or left > 0):
            rough = resolve_continuous(traffic, cfg.safety_distance, cfg.tau, **common, **kw, budget=left, dynamics=None)
            if len(rough.unresolved) < len(res.unresolved):
                res = rough
        return res
    separation = cfg.safety_distance + cfg.margin
    return resolve_geometric(traffic, cfg.safety_distance, cfg.tau, **common,
                             detector=grid_detector(traffic, separation, cfg.tau, cfg.cell))


def monitoring_cycle(drones: list[DroneSnapshot], now: float, cfg: HubConfig,
                     zones: tuple[ZoneIndex, float] | None = None) -> CycleResult:
    """One monitoring + deconfliction cycle over the drones' estimated trajectories (pure numeric).

    ``zones``: (the UAS geographical zones in the hub frame, the UNIX time of hub t = 0). In
    continuous mode a drone predicted inside an active prohibited zone grown by the zone buffer
    (less the clearance: hysteresis) is revised with the others; the stays left are reported."""
    t0 = time.perf_counter()
    est = estimate_all(drones, now, cfg.horizon, cfg.tau, boundary=now + cfg.freeze_s)
    active = [k for k, e in enumerate(est) if e.shape[0] > 0]
    t_est = time.perf_counter()
    empty = CycleResult(now, 0, [], {}, {}, 0, 0, [], 0.0)
    if zones is not None and (cfg.mode != "continuous" or not (zones[0].restriction == PROHIBITED).any()):
        zones = None
    if len(active) < (1 if zones is not None else 2):
        empty.duration = time.perf_counter() - t0
        empty.timings = {"estimate": t_est - t0}
        return empty
    traffic = Traffic.from_arrays(
        [drones[k].id for k in active],
        # A drone that cannot hear a revision (lost, or not connected) outranks every other: the
        # connected drones are the ones that can still be moved, whatever their own priority.
        [drones[k].effective_rank() for k in active],
        [drones[k].max_speed for k in active],
        [est[k] for k in active],
    )
    # The hub protects delta + margin (the tracking margin), so that is what it detects and resolves.
    separation = cfg.safety_distance + cfg.margin
    # one exact closest-approach detection out to REACH separations: the conflicts (continuous mode)
    # and the neighbourhood each conflict is resolved in
    near = _closest_per_pair(traffic.points, traffic, REACH * separation, cfg.tau)
    if cfg.mode == "continuous":
        # The exact closest approach of the estimated (interpolated) trajectories: it sees losses
        # between the samples, and raises no false alarm for samples of drones running early or
        # late by different amounts (the waypoint rule compares samples up to tau apart in time).
        events = [PairEvent(active[a], active[b], tm, dist, tm, tm)
                  for (a, b), (tm, dist) in sorted(near.items()) if dist < cfg.trigger_m]
    else:
        detect = grid_detector(traffic, separation, cfg.tau, cfg.cell)
        events = _pair_events(traffic, detect(traffic.points, traffic.owner, separation, cfg.tau))
        for e in events:
            e.a, e.b = active[e.a], active[e.b]
    shared = not all(d.owned for d in drones)
    if shared:  # only the pairs this cycle decides (the others are another monitor's)
        events = [e for e in events if decides(drones[e.a], drones[e.b])]
    in_zone: set[int] = set()
    if zones is not None:  # plans predicted inside a grown, active prohibited zone
        hits = zone_pieces(traffic.points, traffic.owner, traffic.offsets, np.full(traffic.n_plans, zones[1]),
                           _zone_stage(zones, traffic.n_plans, cfg).trigger)
        in_zone = set(hits.plan.tolist())
    t_detect = time.perf_counter()
    result = CycleResult(now, traffic.points.shape[0], events, {}, {}, 0, 0, [], 0.0)
    t_resolve = t_detect
    final = traffic.points
    splices: dict[int, tuple] = {}  # per revised drone, what its revision was spliced from
    if events or in_zone:
        plan_of = {k: p for p, k in enumerate(active)}
        cluster = _neighbourhood({plan_of[e.a] for e in events} | {plan_of[e.b] for e in events} | in_zone, near)
        rows = np.concatenate([np.arange(traffic.offsets[p], traffic.offsets[p + 1]) for p in cluster])
        sub = traffic if len(cluster) == traffic.n_plans else Traffic.from_arrays(
            [traffic.ids[p] for p in cluster], traffic.priority[cluster], traffic.max_speed[cluster],
            [traffic.plan_points(p) for p in cluster])
        movable = np.array([drones[active[p]].movable and drones[active[p]].owned for p in cluster])
        frozen = frozen_samples(sub, now, cfg.freeze_s, movable)
        # a drone still on the ground may start later (a ground hold): the freeze window is for a
        # drone in flight (a change it must have time to hear and fly), so none of its plan is
        # frozen, and its take-off point keeps its place
        first = sub.offsets[:-1]
        hold = (np.array([drones[active[p]].grounded for p in cluster]) & movable & (cfg.mode == "continuous"))
        frozen[hold[sub.owner]] = False
        pinned = np.zeros(frozen.shape, dtype=bool)
        pinned[first[hold]] = True
        # a plan's last waypoint inside the horizon is where it lands (a pad, a customer): never
        # moved, but it may be reached later (two plans ending near each other at once)
        ends = np.array([float(drones[active[p]].waypoints[-1, 3]) + drones[active[p]].schedule_offset for p in cluster])
        last = sub.offsets[1:] - 1
        pinned[last[sub.points[last, 3] >= ends - _SAME_TIME]] = True
        res = _resolve(sub, cfg, frozen, _zone_stage(zones, sub.n_plans, cfg) if zones is not None else None,
                       pinned=pinned, may_start_later=hold)
        t_resolve = time.perf_counter()
        moved = np.asarray(res.moved, dtype=bool) & ~frozen
        final = traffic.points.copy()
        final[rows] = res.points
        result.iterations = int(res.iterations)
        result.remaining = int(np.asarray(res.remaining).reshape(-1, 2).shape[0])
        index = {drones[k].id: k for k in active}
        result.unresolved = sorted(
            {
                tuple(sorted((index[u.plan], index[u.other])))  # type: ignore[misc]
                for u in res.unresolved
                if u.other is not None and u.plan in index and u.other in index
                and (not shared or decides(drones[index[u.plan]], drones[index[u.other]]))
            }
        )
        for q, p in enumerate(cluster):
            sl = slice(sub.offsets[q], sub.offsets[q + 1])
            if not moved[sl].any():
                continue
            k = active[p]
            d = drones[k]
            # The plan itself plus the resolution's displacements (not the position-anchored
            # estimate), so the revised span joins the rest of the plan without a jump. A drone held
            # on the ground gets a new take-off time: its lateness so far is in it (the revised
            # plan starts when the resolution has it start, not that late again).
            later = res.points[sl, 3] - est[k][:, 3] + (d.schedule_offset if hold[q] else 0.0)
            splices[k] = (d.waypoints, est[k][:, 3] - d.schedule_offset, res.points[sl, :3] - est[k][:, :3],
                          moved[sl], cfg.tau, later, d.max_speed, d.px4_limits)
            result.revised[k], why = _feasible_splice(splices[k], cfg, smooth=True)
            if why:  # sent all the same: a revision that separates beats none (reported)
                result.over_limits.append((k, why))
            result.moved_pairs[k] = {e.b if e.a == k else e.a for e in events if k in (e.a, e.b)}
        result.resolved_drones = len(cluster)
        result.zone_unresolved = [(active[cluster[sub.ids.index(u.plan)]], u.zone, u.reason)
                                  for u in res.unresolved if u.zone]
    for k in active:  # new take-off slots are sent, moved by the resolution or not
        if drones[k].reslot and k not in result.revised:
            result.revised[k] = drones[k].waypoints.copy()
    # judged on what is sent: the estimates of the revised plans as spliced and made feasible (not
    # the resolver's own samples), with the plans of the drones left as they are
    if result.revised:
        traffic, final = _sent_traffic(drones, result.revised, est, active, traffic, now, cfg)
        # the headroom kept only where it keeps the pairs as far apart as the resolver pushed them
        # (slowed to it, a push arrives later, where the other drone may be): else all of max_speed
        capped = [k for k in result.revised
                  if k in splices and _at_headroom(result.revised[k], splices[k][0], drones[k].max_speed)]
        if capped:
            made = {k: _feasible_splice(splices[k], cfg, smooth=True, headroom=False) for k in capped}
            full = {k: wp for k, (wp, _) in made.items()}
            target = cfg.safety_distance + cfg.margin + cfg.clearance_m - _PUSH_SLACK
            t_traffic, t_final = _sent_traffic(drones, {**result.revised, **full}, est, active, traffic, now, cfg)
            near_kept = _continuous_losses(final, traffic, target, cfg.tau, active)
            near_full = _continuous_losses(t_final, t_traffic, target, cfg.tau, active)
            # no more pairs below the trigger, and less short of the target in all (a pair the full
            # speed leaves below the trigger is the fallback's below to weigh, not this swap's)
            (n_full, short_full), (n_kept, short_kept) = (_shortfall(near, target, cfg.trigger_m)
                                                          for near in (near_full, near_kept))
            if n_full <= n_kept and short_full < short_kept:
                result.revised.update(full)
                traffic, final = t_traffic, t_final
                result.over_limits += [(k, why) for k, (_, why) in sorted(made.items()) if why]
        # separation before smoothness: a revision that no longer keeps a pair apart (or out of a
        # zone) is sent at all of max_speed, then unsmoothed (within the speed limits, no sliver),
        # its acceleration over PX4's limits reported
        lost, n_lost = _problems(traffic, final, cfg, active, zones)
        suspects = sorted(lost & set(splices) - {k for k, _ in result.over_limits})  # (a new slot alone: no splice)
        for smooth in (True, False):
            rough, why_rough = {}, {}
            for k in suspects:
                rough[k], why_rough[k] = _feasible_splice(splices[k], cfg, smooth=smooth, headroom=False)
            if not rough:
                break
            trial = {**result.revised, **rough}
            t_traffic, t_final = _sent_traffic(drones, trial, est, active, traffic, now, cfg)
            n_trial = _problems(t_traffic, t_final, cfg, active, zones)[1]
            if n_trial < n_lost:
                result.revised, traffic, final = trial, t_traffic, t_final
                result.over_limits += [(k, why_rough[k] or "over PX4's acceleration / jerk limits: smoothed, "
                                        "it no longer separated the drones") for k in sorted(rough)
                                       if why_rough[k] or not smooth]
                break
    if zones is not None:  # what is left inside a zone as published, after the revisions
        real = zones[0].select(zones[0].restriction == PROHIBITED)
        ev = merge_events(zone_pieces(final, traffic.owner, traffic.offsets, np.full(traffic.n_plans, zones[1]), real))
        result.zone_infringements = [(active[p], real.zones[z].id, a, b) for p, z, a, b in zip(
            ev.plan.tolist(), ev.zone.tolist(), ev.t_enter.tolist(), ev.t_exit.tolist())]
    if cfg.mode == "continuous":
        # what the cycle leaves below its trigger, as sent (the revisions spliced and made feasible,
        # not the resolver's own samples), is not resolved: reported, whatever the resolver said
        below = _continuous_losses(final, traffic, cfg.trigger_m, cfg.tau, active)
        if shared:
            below = [c for c in below if decides(drones[c[0]], drones[c[1]])]
        result.unresolved = sorted(set(result.unresolved) | {(min(a, b), max(a, b)) for a, b, _, _ in below})
        result.continuous = [c for c in below if c[3] < cfg.safety_distance]
    else:
        result.continuous = _continuous_losses(final, traffic, cfg.safety_distance, cfg.tau, active)
        if shared:
            result.continuous = [c for c in result.continuous if decides(drones[c[0]], drones[c[1]])]
    t_end = time.perf_counter()
    result.duration = t_end - t0
    result.timings = {"estimate": t_est - t0, "detect": t_detect - t_est, "resolve": t_resolve - t_detect,
                      "splice_and_check": t_end - t_resolve}
    return result


def _problems(tr: Traffic, pts: np.ndarray, cfg: HubConfig, active: list[int],
              zones: tuple[ZoneIndex, float] | None) -> tuple[set[int], int]:
    """Drones (snapshot indices) in loss below the trigger or inside an active prohibited zone, and
    how many such losses and stays there are."""
    losses = _continuous_losses(pts, tr, cfg.trigger_m, cfg.tau, active)
    who = {x for a, b, _, _ in losses for x in (a, b)}
    stays: set[int] = set()
    if zones is not None:
        hits = zone_pieces(pts, tr.owner, tr.offsets, np.full(tr.n_plans, zones[1]),
                           zones[0].select(zones[0].restriction == PROHIBITED))
        stays = set(hits.plan.tolist())
        who |= {active[p] for p in stays}
    return who, len(losses) + len(stays)


_PUSH_SLACK = 0.01  # m under the push target (delta + margin + clearance) still taken as reached


def _at_headroom(wp: np.ndarray, plan: np.ndarray, max_speed: float) -> bool:
    """A segment of the revision ``wp`` (n, 4) at REVISION_SPEED_HEADROOM of ``max_speed`` that is not
    one of the ``plan``'s own (same two knots): the splice slowed it there. (A plan revised before keeps
    its slowed segments; one cruising at that speed is not slowed.)"""
    d = np.diff(wp, axis=0)
    speed = np.linalg.norm(d[:, :3], axis=1) / np.where(d[:, 3] > 0, d[:, 3], np.inf)
    at = np.flatnonzero(np.abs(speed - REVISION_SPEED_HEADROOM * max_speed) <= 1e-6 * max_speed)
    if at.size == 0:
        return False
    k = np.clip(np.searchsorted(plan[:, 3], wp[at, 3]), 0, plan.shape[0] - 2)
    own = (np.abs(plan[k, 3] - wp[at, 3]) <= _SAME_TIME) & (np.abs(plan[k + 1, 3] - wp[at + 1, 3]) <= _SAME_TIME)
    own &= (np.abs(plan[k, :3] - wp[at, :3]).max(axis=1) <= 1e-9) & (np.abs(plan[k + 1, :3] - wp[at + 1, :3]).max(axis=1) <= 1e-9)
    return bool((~own).any())


def _shortfall(near: list[tuple[int, int, float, float]], target: float, trigger: float) -> tuple[int, float]:
    """The pairs of ``near`` (closest approaches under ``target``) below ``trigger``, and how far m they
    all fall short of ``target``, summed."""
    return sum(1 for c in near if c[3] < trigger), float(sum(target - c[3] for c in near))


def _feasible_splice(args: tuple, cfg: HubConfig, smooth: bool, headroom: bool = True) -> tuple[np.ndarray, str | None]:
    """:func:`splice_revision` of one drone's resolution within its dynamic limits, and None; when
    that cannot be, the best it can be (within max_speed, no sliver: ``smooth`` False; else the
    splice as the resolver made it) and why. ``headroom`` False: what the splice adds may ask all
    of max_speed (not only ``REVISION_SPEED_HEADROOM`` of it)."""
    plan, times, disp, moved, rejoin, delay, max_speed, px4 = args
    lim = cfg.dynamic_limits(max_speed, px4)
    if not headroom:
        lim = replace(lim, speed_headroom=1.0)
    kw = dict(delay=delay, max_speed=max_speed * lim.speed_headroom, limits=lim)
    why = None
    for level in ((True, False) if smooth else (False,)):
        try:
            return splice_revision(plan, times, disp, moved, rejoin, **kw, smooth=level), why
        except Infeasible as e:
            why = why or str(e)
    out = splice_revision(plan, times, disp, moved, rejoin, delay=delay, max_speed=max_speed)
    first = int(np.flatnonzero(moved)[0]) if np.any(moved) else 0
    t_from = float(times[first - 1]) if first > 0 else float(times[0]) - _SAME_TIME
    return within_speed(out, max_speed, t_from), why


def within_speed(wp: np.ndarray, max_speed: float, t_from: float) -> np.ndarray:
    """``wp`` (n, 4) with every segment from ``t_from`` (s) on slowed to ``max_speed`` (m/s) where it
    asks more (the rest of the plan later by the time that adds, a delay): the last resort of a
    revision that could not be made dynamically feasible, so that a splice whose interpolated
    knots ask a fraction of a percent over max_speed is still sent (never refused by the drone's
    own check and left unsent while the conflict comes closer)."""
    dt = np.diff(wp[:, 3])
    dist = np.linalg.norm(np.diff(wp[:, :3], axis=0), axis=1)
    need = dist / max_speed
    late = (wp[:-1, 3] >= t_from - _SAME_TIME) & (need > dt)  # the splice's segments: from t_from on
    if not late.any():
        return wp
    out = wp.copy()
    out[1:, 3] = wp[0, 3] + np.cumsum(np.where(late, need * (1 + 1e-9), dt))
    return out


def _sent_traffic(drones: list[DroneSnapshot], revised: dict[int, np.ndarray], est: list[np.ndarray],
                  active: list[int], traffic: Traffic, now: float, cfg: HubConfig) -> tuple[Traffic, np.ndarray]:
    """The cycle's traffic with each revised drone estimated on the plan it is sent (a drone held on
    the ground on time for its new take-off: its lateness is in the plan)."""
    keys = sorted(revised)
    held = cfg.mode == "continuous"
    sent = dict(zip(keys, estimate_all([replace(drones[k], waypoints=revised[k], schedule_offset=(
        0.0 if held and drones[k].grounded else drones[k].schedule_offset)) for k in keys], now, cfg.horizon, cfg.tau)))
    out = Traffic.from_arrays(traffic.ids, traffic.priority, traffic.max_speed, [sent.get(k, est[k]) for k in active])
    return out, out.points


def decides(a: DroneSnapshot, b: DroneSnapshot) -> bool:
    """Does this cycle decide the pair? Both owned; or one owned and it is the one that moves (the
    lower rank); or neither can move (equal unheard ranks) and the owned one has the smaller id
    (it reports it). Ranks of drones of different monitors never tie otherwise (utm4d.cluster.tiles)."""
    if a.owned and b.owned:
        return True
    if a.owned == b.owned:
        return False
    mine, other = (a, b) if a.owned else (b, a)
    rm, ro = mine.effective_rank(), other.effective_rank()
    return rm < ro or (rm == ro and mine.id < other.id)


def _zone_stage(zones: tuple[ZoneIndex, float], n_plans: int, cfg: HubConfig) -> ZoneStage:
    """The resolver's zone stage for plans in hub time (t = 0 at UNIX ``zones[1]``): it avoids the
    zones grown by the zone buffer, triggered a clearance inside it; then, like pairs, slowed down
    after the freeze window (spliced by :func:`splice_revision`)."""
    buffer = cfg.zone_buffer_m
    return ZoneStage(zones[0], np.full(n_plans, zones[1]), buffer, clearance=cfg.clearance_m,
                     trigger=max(buffer - cfg.clearance_m, 0.0))


def _closest_per_pair(
    points: np.ndarray, traffic: Traffic, distance: float, tau: float
) -> dict[tuple[int, int], tuple[float, float]]:
    """Per plan pair (traffic indices, a < b) the closest approach below ``distance`` (m) of their
    interpolated trajectories: (hub s of the minimum, distance m); exact, on the grid."""
    cc = detect_continuous(points, traffic.owner, traffic.offsets, distance, tau)
    out: dict[tuple[int, int], tuple[float, float]] = {}
    for a, b, tm, dist in zip(cc.a.tolist(), cc.b.tolist(), cc.t_min.tolist(), cc.distance.tolist()):
        key = (a, b) if a < b else (b, a)
        if key not in out or dist < out[key][1]:
            out[key] = (tm, dist)
    return out


def _neighbourhood(involved: set[int], near: dict[tuple[int, int], tuple[float, float]]) -> list[int]:
    """The plans a cycle resolves: those in conflict and every plan that comes within the reach of
    one of them (a revision moves a plan by about a separation, so plans farther away cannot be
    drawn in; a loss it would still create is seen by the final check and resolved next cycle)."""
    cluster = set(involved)
    for a, b in near:
        if a in involved or b in involved:
            cluster.update((a, b))
    return sorted(cluster)


def _continuous_losses(
    points: np.ndarray, traffic: Traffic, safety_distance: float, tau: float, active: list[int]
) -> list[tuple[int, int, float, float]]:
    """Closest approach below delta per drone pair between the waypoints (the flown distance is
    what must stay >= delta; the waypoint monitoring alone does not see it)."""
    near = _closest_per_pair(points, traffic, safety_distance, tau)
    return [(active[a], active[b], tm, dist) for (a, b), (tm, dist) in sorted(near.items())]
