"""Resolution of the flown paths (beyond the paper; the default of ``utm4d resolve`` and the hub).

What must stay >= the separation (delta + margin) is the exact closest approach of the linearly
interpolated plans, not only the waypoint samples. Every loss of separation between two segments
(a *piece*, :mod:`utm4d.monitoring.continuous`) goes through a chain of stages, each applied only
to what the previous left; a plan pair climbs one stage each round it is still in loss:

0. **Structure** (issue 26), once before the pair stages: take-offs and landings at shared pads
   sequenced by ground holds (:mod:`.pads`: a departure that would find the pad busy starts
   later), crossing and head-on flows put on altitude layers by heading, and overtakers within a
   flow given a passing lane (:mod:`.flows`). Each applies only where the traffic has that
   structure; the hub (an estimate over the next minute, drones already flying) runs without it.
1. **Geometric pushes at the closest approach**, keeping arrival times: the lower-priority segment
   (both, half each, at equal priority) is shifted rigidly so that the pair is ``target`` metres
   apart there: along the joining line (``joint``, the paper's rule on the exact closest
   approach), then perpendicular to the relative velocity (which separates the pair over its whole
   common time, and does not oscillate when one drone runs along the other's line), then
   horizontally, then vertically. Moves that would break max_speed are spread over the
   neighbouring waypoints (:mod:`.feasibility`), clipped to the altitude band.
2. **Speed/time change** of the lower-priority plan: it flies the segment before the loss more
   slowly (a multicopter may also hover there), so it arrives later and the rest of its plan
   shifts by the same delay; a plan that has not started may start later instead. The smallest
   delay (from :data:`DELAYS`) that separates the pair and creates no other loss is taken, else the
   smallest that separates the pair. Higher-priority arrival times never change.
3. Only then **unresolved**, with the reason: both plans fixed at that time (freeze window, a
   first waypoint in conflict), or no move and no delay up to ``max_delay`` separates them
   (boxed in by higher priorities).

One stuck pair never stops the others: every round treats every pair in loss. A plan is delayed
at most once a round, for its earliest loss (the others wait a round), and a delay option is
checked over :data:`PROBE_WINDOW` s after the loss (the next round's detection sees the rest): the
work grows with the plans, not with pairs x options x delays x segments. ``budget`` (s) ends the
rounds early; every pair still in loss is then reported, "the time budget ran out". Re-detection after
each round is incremental (:class:`~utm4d.monitoring.LossMonitor`) and exact.

Hysteresis: losses are detected below ``trigger`` (default the separation) and pushed to
``target`` = separation + ``clearance``; the hub triggers below separation - clearance, so a
drone a little off its revised plan does not cause a new revision.

Deterministic: the same input gives the same output (no randomness, stable orders only).
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from ..arrays import unique_inverse, unique_pairs
from ..monitoring import LossMonitor, Pieces, merge_pieces
from ..monitoring.continuous import Segments, _segments_from, cpa_pieces
from ..kinematics import DynamicLimits
from ..plans import Traffic
from .common import (
    DIRECTIONS,
    SEPARATION_EPSILON,
    Resolution,
    Unresolved,
    unique_sorted,
    z_band,
)
from .feasibility import PX4_DYNAMICS, apply_feasible
from .flows import DEFAULT_LAYERS, lane_moves, layer_moves
from .pads import DEFAULT_MAX_HOLD, sequence_pads
from .waypoint import aggregate, pair_weights

DEFAULT_CLEARANCE = 0.5  # m beyond the protected separation that revisions aim for (hysteresis)
DEFAULT_ROUNDS = 200  # resolution rounds at most (each re-detects the changed segments only)
DEFAULT_MAX_DELAY = 60.0  # s: the largest single delay the time stage gives a plan
DELAYS = (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.5, 15.0, 20.0, 25.0, 30.0, 40.0, 50.0, 60.0)
ROUNDS_PER_KIND = 2  # rounds a plan pair spends on each push direction before the next one
DELAY_BATCH = 4  # delays probed per batch (a pair with a clean option stops looking)
RETRIES = 2  # fresh starts for pairs given up, once everything else is settled
SOFT_ROUNDS = 2  # rounds of pushes for a pair left only inside the clearance band
TIME_ROUNDS = 3  # rounds of the time stage before a pair is reported unresolved
SLOW_BACK = (0, 1, 2, 4, 8)  # the time stage slows the segment ending this many waypoints before the loss
MAX_FIRST_GAIN = 4.0  # a segment with one fixed end moves its other end by at most this x the push
PROBE_WINDOW = 120.0  # s after a loss over which a delay option is checked for new losses (the
# rest of the plan is checked by the next round's detection: the resolution is iterative)
LAYER_PASSES = 2  # passes of the layer stage before the pair stages
PUSH_KINDS = ("joint", "perpendicular", "horizontal", "vertical")

# the stage sequence of a plan pair, per --direction
_SEQUENCES = {
    "joint": tuple(k for k in PUSH_KINDS for _ in range(ROUNDS_PER_KIND)),
    "horizontal": ("horizontal",) * (2 * ROUNDS_PER_KIND),
    "vertical": ("vertical",) * (2 * ROUNDS_PER_KIND),
}


def _at(points: np.ndarray, rows: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position (m), velocity (m/s) and fraction along segment ``rows`` -> ``rows + 1`` at ``t``."""
    t0, t1 = points[rows, 3], points[rows + 1, 3]
    f = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)
    d = points[rows + 1, :3] - points[rows, :3]
    return points[rows, :3] + f[:, None] * d, d / (t1 - t0)[:, None], f


def _unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.linalg.norm(v, axis=1)
    ok = n > 1e-9
    out = np.zeros_like(v)
    out[ok] = v[ok] / n[ok, None]
    return out, n


def push_directions(r: np.ndarray, w: np.ndarray, va: np.ndarray, kind: np.ndarray, target: float):
    """Per piece: unit push ``u`` (K, 3; plan a moves along +u, plan b along -u) and the distance
    ``s`` (K,) m to add in that direction so that the pair is ``target`` m apart.

    ``r`` = p_a - p_b at the closest approach, ``w`` = v_a - v_b, ``va`` plan a's velocity; ``kind``
    (K,) index into :data:`PUSH_KINDS`. A pair on a collision course (no perpendicular offset)
    moves to the right of plan a's relative motion, so two drones head-on both keep right.
    """
    k = r.shape[0]
    u = np.zeros((k, 3))
    s = np.zeros(k)
    joint, perp, horiz, vert = (kind == c for c in range(4))
    # the perpendicular part of r (3D, or in the horizontal plane)
    for sel, planar in ((joint | perp, False), (horiz, True)):
        if not sel.any():
            continue
        rr, ww = r[sel].copy(), w[sel].copy()
        dz = rr[:, 2].copy()
        if planar:
            rr[:, 2] = 0.0
            ww[:, 2] = 0.0
        wn2 = np.einsum("ij,ij->i", ww, ww)
        moving = wn2 > 1e-12
        along = np.where(moving, np.einsum("ij,ij->i", rr, ww) / np.where(moving, wn2, 1.0), 0.0)
        rp = rr - along[:, None] * ww
        if not planar:  # joint: the joining line itself; perpendicular: its part across w
            rp = np.where(joint[sel][:, None], rr, rp)
        uu, n = _unit(rp)
        flat = n <= 1e-6
        if flat.any():  # collision course: to the right of the relative (or own) motion
            ref = np.where((np.hypot(ww[flat, 0], ww[flat, 1]) > 1e-9)[:, None], ww[flat], va[sel][flat])
            right = np.column_stack([ref[:, 1], -ref[:, 0], np.zeros(ref.shape[0])])
            ru, rn = _unit(right)
            ru[rn <= 1e-9] = (1.0, 0.0, 0.0)
            uu[flat] = ru
            n[flat] = 0.0
        need = np.sqrt(np.maximum(target * target - dz * dz, 0.0)) if planar else np.full(n.shape, target)
        u[sel] = uu
        s[sel] = np.maximum(need - n, 0.0)
    if vert.any():
        up = np.where(r[vert, 2] >= 0.0, 1.0, -1.0)
        u[vert, 2] = up
        h = np.hypot(r[vert, 0], r[vert, 1])
        s[vert] = np.maximum(np.sqrt(np.maximum(target * target - h * h, 0.0)) - np.abs(r[vert, 2]), 0.0)
    return u, s


class _PairBook:
    """Per engaged plan pair (key a * P + b): rounds below the trigger so far, time-stage attempts,
    rounds spent only inside the clearance band, given up."""

    def __init__(self) -> None:
        self.keys = np.empty(0, dtype=np.int64)
        self.rounds = np.empty(0, dtype=np.int64)
        self.tries = np.empty(0, dtype=np.int64)
        self.soft = np.empty(0, dtype=np.int64)
        self.given_up = np.empty(0, dtype=bool)

    def find(self, keys: np.ndarray) -> np.ndarray:
        """Positions of ``keys`` in the book, -1 where absent."""
        pos = np.searchsorted(self.keys, keys)
        ok = pos < self.keys.shape[0]
        ok[ok] = self.keys[pos[ok]] == keys[ok]
        return np.where(ok, pos, -1)

    def lookup(self, keys: np.ndarray) -> np.ndarray:
        """Positions of ``keys`` (sorted unique) in the book, adding new ones."""
        new = keys[~np.isin(keys, self.keys, assume_unique=True)]
        if new.size:
            allk = np.concatenate([self.keys, new])
            o = np.argsort(allk, kind="stable")
            self.keys = allk[o]
            self.rounds = np.concatenate([self.rounds, np.zeros(new.size, dtype=np.int64)])[o]
            self.tries = np.concatenate([self.tries, np.zeros(new.size, dtype=np.int64)])[o]
            self.soft = np.concatenate([self.soft, np.zeros(new.size, dtype=np.int64)])[o]
            self.given_up = np.concatenate([self.given_up, np.zeros(new.size, dtype=bool)])[o]
        return np.searchsorted(self.keys, keys)


def _time_candidates(
    points: np.ndarray, offsets: np.ndarray, frozen: np.ndarray, may_start_later: np.ndarray,
    mover: np.ndarray, t_loss: np.ndarray, delays: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Delay options per (mover, loss start): (option index, mover, first shifted local row, delay).

    Slow-down: the segment ending at the last waypoint k before the loss is flown more slowly, so
    rows k.. arrive ``delay`` later (its start row k-1 must not be frozen); or one of the segments
    ending at k - 1, k - 2, k - 4, ... (:data:`SLOW_BACK`), down to the first unfrozen one: a mover
    that waits just before the loss may wait inside the other's path (a crossing whose loss starts
    where the paths are already closer than the separation). Start later: every row of a plan that
    may start later. Each option times every delay.
    """
    opt, mv, first, dl = [], [], [], []
    t = points[:, 3]
    for q, (m, ts) in enumerate(zip(mover.tolist(), t_loss.tolist())):
        a, b = int(offsets[m]), int(offsets[m + 1])
        k = a + int(np.searchsorted(t[a:b], ts - 1e-9, side="right")) - 1  # last row at or before ts
        shifts = [k - j - a for j in SLOW_BACK if k - j >= a + 1 and not frozen[k - j - 1]]
        if may_start_later[m] and not frozen[a]:
            shifts.append(0)
        for s in shifts:
            opt.extend([q] * delays.size)
            mv.extend([m] * delays.size)
            first.extend([s] * delays.size)
            dl.extend(delays.tolist())
    return (np.asarray(opt, dtype=np.int64), np.asarray(mv, dtype=np.int64),
            np.asarray(first, dtype=np.int64), np.asarray(dl, dtype=float))


def _probe_segments(
    points: np.ndarray, offsets: np.ndarray, mover: np.ndarray, first: np.ndarray, delay: np.ndarray,
    until: np.ndarray | None = None,
) -> tuple[Segments, np.ndarray]:
    """The changed segments of every delay option (rows ``first``.. of ``mover`` later by ``delay``):
    segments from row max(first - 1, 0) on, up to the one that starts at or before ``until`` (s,
    per option, original times; default the plan's end). Returns them and the option index of each."""
    start = offsets[mover] + np.maximum(first - 1, 0)
    end = offsets[mover + 1] - 1  # last row
    if until is not None:  # the rows up to the first starting after ``until``, kept in the plan
        t = points[:, 3]
        base = float(t.min()) if t.size else 0.0
        span = float(t.max() - base) + 1.0 if t.size else 1.0
        key = np.arange(offsets.shape[0] - 1).repeat(np.diff(offsets)) * span + (t - base)
        last = np.searchsorted(key, mover * span + np.clip(until - base, 0.0, span - 1.0), side="right")
        end = np.clip(last, start + 1, end)
    n_seg = end - start
    opt = np.repeat(np.arange(mover.shape[0]), n_seg)
    local = np.arange(opt.shape[0]) - np.repeat(np.cumsum(n_seg) - n_seg, n_seg)
    row = start[opt] + local
    a = points[row].copy()
    b = points[row + 1].copy()
    shift_from = offsets[mover] + first
    a[:, 3] += np.where(row >= shift_from[opt], delay[opt], 0.0)
    b[:, 3] += np.where(row + 1 >= shift_from[opt], delay[opt], 0.0)
    return _segments_from(a, b, row, mover[opt]), opt


def resolve_continuous(
    traffic: Traffic,
    safety_distance: float,
    tau: float,
    cell: Any = None,
    direction: str = "joint",
    max_iterations: int = DEFAULT_ROUNDS,
    frozen: np.ndarray | None = None,
    margin: float = 0.0,
    altitude_limits: tuple[float | None, float | None] | None = None,
    *,
    clearance: float = DEFAULT_CLEARANCE,
    trigger: float | None = None,
    pinned: np.ndarray | None = None,
    pin_ends: bool = True,
    may_start_later: np.ndarray | bool = True,
    max_delay: float = DEFAULT_MAX_DELAY,
    allow_delay: bool = True,
    zones: Any = None,
    layers: int = DEFAULT_LAYERS,
    pads: Any = None,
    max_hold: float = DEFAULT_MAX_HOLD,
    budget: float | None = None,
    progress: Callable[[int, int], None] | None = None,
    dynamics: DynamicLimits | None = PX4_DYNAMICS,
) -> Resolution:
    """Resolve every loss of separation of the interpolated plans (see the module docstring).

    ``safety_distance`` + ``margin`` (m) is the separation protected; losses are found below
    ``trigger`` (m, default that separation) and pushed to separation + ``clearance``. ``frozen``
    (N,) rows never change (position or time: the hub's freeze window); ``pinned`` (N,) rows keep
    their position but may be delayed; ``pin_ends`` pins every plan's first and last waypoint (a
    take-off, entry or landing point). ``may_start_later`` (P,) or one bool: plans whose start may
    be delayed (not yet flying). ``allow_delay`` False stops at the geometric stages.
    ``altitude_limits`` (lowest, highest ENU z, m) as in :func:`resolve_geometric`.
    ``zones``: a :class:`~utm4d.deconfliction.zones.ZoneStage` (UAS geographical zones), run
    once per round after the pair stages; the loop goes on while either has work left.
    ``dynamics``: what a push may ask of a drone beyond its max_speed (climb and descent rates,
    acceleration, jerk: :mod:`.feasibility`), PX4's defaults unless given; None: max_speed only
    (the paper's rule; plans PX4 may not fly as planned).

    Returns a :class:`Resolution` with the same rows as the input (times may be later),
    ``remaining`` the (segment-start row) pairs of the pieces left, ``delay`` per plan,
    ``min_distance`` of what is left, ``stages`` counts of pushes and delays applied.
    """
    deadline = None if budget is None else time.perf_counter() + float(budget)
    if budget is not None and not (budget > 0 and np.isfinite(budget)):
        raise ValueError(f"budget must be a positive number of seconds, got {budget!r}")
    if direction not in DIRECTIONS:
        raise ValueError(f"direction must be one of {', '.join(DIRECTIONS)}, got {direction!r}")
    if not (safety_distance > 0 and tau > 0 and margin >= 0 and clearance >= 0):
        raise ValueError("safety_distance and tau must be positive, margin and clearance non-negative")
    if max_iterations < 0:
        raise ValueError("max_iterations must be non-negative")
    band = z_band(altitude_limits)
    separation = float(safety_distance + margin)
    trig = separation if trigger is None else float(trigger)
    if not 0 < trig <= separation + clearance:
        raise ValueError("trigger must be positive and at most separation + clearance")
    target = (separation + clearance) * (1 + 1e-9) + SEPARATION_EPSILON
    n, n_plans = traffic.points.shape[0], traffic.n_plans
    owner, offsets = traffic.owner, traffic.offsets
    frozen = np.zeros(n, dtype=bool) if frozen is None else np.asarray(frozen, dtype=bool).copy()
    if frozen.shape != (n,):
        raise ValueError(f"frozen must have shape ({n},), got {frozen.shape}")
    pin = np.zeros(n, dtype=bool) if pinned is None else np.asarray(pinned, dtype=bool).copy()
    if pin_ends and n_plans:
        nonempty = offsets[1:] > offsets[:-1]
        pin[offsets[:-1][nonempty]] = True
        pin[offsets[1:][nonempty] - 1] = True
    fixed = frozen | pin
    start_later = np.broadcast_to(np.asarray(may_start_later, dtype=bool), (n_plans,)).copy()
    delays = np.asarray([d for d in DELAYS if d <= max_delay] or [max_delay], dtype=float)
    kind_of = np.array([PUSH_KINDS.index(k) for k in _SEQUENCES[direction]])  # push kind per stage
    n_geo = kind_of.shape[0]
    infeasible = np.zeros(n, dtype=bool)
    points = traffic.points.copy()
    delay = np.zeros(n_plans)
    prio = traffic.priority
    # pieces below target are watched; a plan pair is engaged once it comes below the trigger, and
    # then pushed until all its pieces reach the target (hysteresis: one that only comes between the
    # two is left alone)
    monitor = LossMonitor(points, owner, offsets, target, tau, cell)
    initial = merge_pieces(_below(monitor.pieces, trig), {})
    # -- stage 0: take-offs and landings at shared pads sequenced by ground holds (.pads) ---------
    may_hold = start_later & ~(frozen[offsets[:-1]] if n else np.zeros(n_plans, dtype=bool))
    hold, pad_reports = (sequence_pads(points, offsets, traffic.ids, prio, may_hold, target, pads, max_hold)
                         if pads is not False else (np.zeros(n_plans), []))
    if hold.any():
        points[:, 3] += hold[owner]
        delay += hold
        monitor.update(points, np.flatnonzero(hold[owner] != 0.0))
    book = _PairBook()
    stages = {"hold": int(np.count_nonzero(hold)), "layer": 0, "lane": 0} | {k: 0 for k in PUSH_KINDS} | {"delay": 0}
    rounds = retries = 0
    # -- stage 0: crossing and head-on flows to their heading's layer, passing lanes (.flows) -----
    if layers >= 2 and direction == "joint":
        _flow_stage(traffic, points, monitor, fixed, trig, target, layers, band, stages)
    # -- hook: UAS geographical zones (deconfliction.zones.ZoneStage) ----------------------------
    zone_open = zones is not None and zones.start(traffic, points, frozen, fixed, band, start_later, delays, stages,
                                                   dynamics)
    out_of_time = False
    while (len(monitor.pieces) or zone_open) and rounds < max_iterations:
        if deadline is not None and time.perf_counter() > deadline:
            out_of_time = True
            break
        pc = monitor.pieces
        if progress is not None:
            progress(rounds, len(pc))
        key = pc.a * n_plans + pc.b
        ukeys, _, inv = unique_inverse(key)
        closest = np.full(ukeys.shape[0], np.inf)
        np.minimum.at(closest, inv, pc.distance)
        known = book.find(ukeys) >= 0
        engaged = known | (closest < trig)
        if not engaged.any() and not zone_open:
            break
        if not engaged.any():  # only the zone stage has work this round
            none = np.empty(0, dtype=np.int64)
            pc, ukeys, inv, closest, engaged = pc.take(none), ukeys[:0], none, closest[:0], engaged[:0]
        # only engaged pairs are in the book; the others get a dummy slot and stay inactive
        slot = np.zeros(ukeys.shape[0], dtype=np.int64)
        slot[engaged] = book.lookup(ukeys[engaged])
        hard = closest < trig
        # a pair only inside the clearance band gets SOFT_ROUNDS of pushes, never a delay
        active = engaged & ~book.given_up[slot] & (hard | (book.soft[slot] < SOFT_ROUNDS))
        if not active.any() and retries < RETRIES and (engaged & hard).any():
            # everything else is settled: the pairs given up get a fresh start (their neighbours
            # may have moved away since)
            retries += 1
            again = slot[engaged & hard]
            book.given_up[again] = False
            book.rounds[again] = 0
            book.tries[again] = 0
            active = engaged & hard
        if not active.any() and not zone_open:
            break
        rounds += 1
        stage = book.rounds[slot].copy()
        book.rounds[slot[active & hard]] += 1
        book.soft[slot[active & ~hard]] += 1
        changed: list[np.ndarray] = []
        touched = np.zeros(n_plans, dtype=bool)  # plans delayed this round
        # -- stage 2: speed/time change for pairs past the geometric stages -------------------
        timing = active & hard & (stage >= n_geo)
        if timing.any():
            exhausted = timing & ((book.tries[slot] >= TIME_ROUNDS) | (not allow_delay))
            book.given_up[slot[exhausted]] = True
            timing &= ~exhausted
        if timing.any():
            tq = np.flatnonzero(timing)
            rows_changed, tried = _time_stage(
                traffic, points, pc, inv, ukeys, tq, frozen, start_later, delays, target, trig,
                monitor, delay, touched, n_plans, deadline,
            )
            book.tries[slot[tq[tried]]] += 1
            if rows_changed.size:
                stages["delay"] += int(np.count_nonzero(touched))
                changed.append(rows_changed)
        # -- stage 1: geometric pushes on the pieces of the other active pairs ---------------
        geo_pair = active & ((stage < n_geo) | ~hard)
        sel = geo_pair[inv] & ~touched[pc.a] & ~touched[pc.b]
        if sel.any():
            kinds = kind_of[np.minimum(stage, n_geo - 1)]
            rows, disp = _pushes(points, pc.take(np.flatnonzero(sel)), kinds[inv[sel]], prio,
                                 fixed | infeasible, target, band)
            if rows.shape[0]:
                for c in range(4):
                    stages[PUSH_KINDS[c]] += int(np.count_nonzero(kinds[inv[sel]] == c))
                _, block, moved = apply_feasible(traffic, points, rows, disp, fixed, partial=True, z_limits=band,
                                                 dynamics=dynamics)
                infeasible[block] = True
                if moved.shape[0]:
                    changed.append(moved)
        # -- hook: zone infringements pushed out of the buffered zones (over/under), else delayed --
        if zones is not None:
            so_far = np.concatenate(changed) if changed else np.empty(0, dtype=np.int64)
            moved = zones.round(points, so_far, monitor, touched, delay)
            if moved.shape[0]:
                changed.append(moved)
            zone_open = zones.open
        if changed:
            monitor.update(points, unique_sorted(np.concatenate(changed)))
    pc = _below(monitor.pieces, trig)
    left = merge_pieces(pc, {})
    unresolved = _describe(traffic, points, left, pc, book, frozen, fixed, infeasible, rounds, n_plans,
                           budget if out_of_time else None, pad_reports, dynamics is not None)
    if zones is not None:  # hook: what is left inside a prohibited zone, and why
        unresolved += zones.finish(points)
    remaining = np.stack(unique_pairs(pc.ia, pc.ib, n, ordered=False), axis=1)
    moved = np.any(points != traffic.points, axis=1)
    return Resolution(
        points, rounds, remaining, unresolved, moved, offsets.copy(), len(initial),
        delay=delay, min_distance=float(pc.distance.min()) if len(pc) else None, stages=stages,
        hold=hold, pads=pad_reports,
    )


def _flow_stage(traffic: Traffic, points: np.ndarray, monitor: LossMonitor, fixed: np.ndarray, trig: float,
                 target: float, layers: int, band: tuple[float, float] | None, stages: dict[str, int]) -> None:
    """Put the plans of crossing and head-on flows on their heading's layer, then give overtakers
    within a flow a passing lane (:mod:`.flows`), in place; :data:`LAYER_PASSES` passes of each (a
    plan moved in one pass may show the next its flow)."""
    done = np.zeros(traffic.n_plans, dtype=bool)
    for _ in range(LAYER_PASSES):
        pc = _below(monitor.pieces, trig)
        rows, z = layer_moves(points, traffic.offsets, traffic.owner, traffic.priority, traffic.max_speed,
                              fixed, pc.ia, pc.ib, target, layers=layers, band=band, done=done)
        if rows.size == 0:
            break
        points[rows, 2] = z
        plans = np.unique(traffic.owner[rows])
        done[plans] = True
        stages["layer"] += int(plans.size)
        monitor.update(points, unique_sorted(rows))
    lane = np.zeros(traffic.n_plans, dtype=bool)
    for _ in range(LAYER_PASSES):
        pc = _below(monitor.pieces, trig)
        rows, xy = lane_moves(points, traffic.offsets, traffic.owner, traffic.priority, traffic.max_speed,
                              fixed, pc.ia, pc.ib, pc.t_start, pc.t_min, pc.t_end, target, done=lane)
        if rows.size == 0:
            return
        points[rows, :2] = xy
        plans = np.unique(traffic.owner[rows])
        lane[plans] = True
        stages["lane"] += int(plans.size)
        monitor.update(points, unique_sorted(rows))


def _below(pc: Pieces, threshold: float) -> Pieces:
    return pc.take(np.flatnonzero(pc.distance < threshold))


def _pushes(points: np.ndarray, pc: Pieces, kind: np.ndarray, prio: np.ndarray, blocked: np.ndarray,
            target: float, band: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Waypoint displacements (rows, (M, 3) m) that push every piece to ``target`` at its closest
    approach: the mover's segment is shifted rigidly; with one end fixed, the other end moves by
    the push / its interpolation weight (at most MAX_FIRST_GAIN x)."""
    pa, va, fa = _at(points, pc.ia, pc.t_min)
    pb, vb, fb = _at(points, pc.ib, pc.t_min)
    r = pa - pb
    u, s = push_directions(r, va - vb, va, kind, target)
    ba = blocked[pc.ia] & blocked[pc.ia + 1]
    bb = blocked[pc.ib] & blocked[pc.ib + 1]
    wa, wb = pair_weights(prio[pc.a], prio[pc.b], ba, bb)
    vert = kind == PUSH_KINDS.index("vertical")
    if band is not None and vert.any():
        sideways = _vertical_in_band(points, pc, r, vert, wa, wb, target, band, u, s)
        if sideways.any():  # neither over nor under fits the band: move horizontally instead
            hk = np.full(int(sideways.sum()), PUSH_KINDS.index("horizontal"))
            u[sideways], s[sideways] = push_directions(r[sideways], (va - vb)[sideways], va[sideways], hk, target)
    rows, vecs = [], []
    for seg, f, wgt, sign in ((pc.ia, fa, wa, 1.0), (pc.ib, fb, wb, -1.0)):
        d = (sign * wgt * s)[:, None] * u
        b0, b1 = blocked[seg][:, None], blocked[seg + 1][:, None]
        d0 = np.where(b0, 0.0, np.where(b1, d / np.maximum(1.0 - f, 1.0 / MAX_FIRST_GAIN)[:, None], d))
        d1 = np.where(b1, 0.0, np.where(b0, d / np.maximum(f, 1.0 / MAX_FIRST_GAIN)[:, None], d))
        rows += [seg, seg + 1]
        vecs += [d0, d1]
    rows_a, vecs_a = np.concatenate(rows), np.concatenate(vecs)
    keep = np.any(vecs_a != 0.0, axis=1)
    if not keep.any():
        return np.empty(0, dtype=np.int64), np.empty((0, 3))
    return aggregate(rows_a[keep], vecs_a[keep])


def _vertical_in_band(points: np.ndarray, pc: Pieces, r: np.ndarray, vert: np.ndarray, wa: np.ndarray,
                      wb: np.ndarray, target: float, band: tuple[float, float], u: np.ndarray,
                      s: np.ndarray) -> np.ndarray:
    """Vertical pushes that would take a mover out of the altitude band pass the partner on its
    other side instead (over it rather than under the floor), the same side for every piece of the
    plan pair (else one waypoint would go under and the next over). In place on ``u``, ``s``;
    returns the pieces (mask over all) for which neither side fits."""
    lo, hi = band
    k = np.flatnonzero(vert)
    need = np.sqrt(np.maximum(target * target - r[k, 0] ** 2 - r[k, 1] ** 2, 0.0))
    rz = r[k, 2]

    def leaves(sense: np.ndarray) -> np.ndarray:
        dz = sense * need - rz  # change of z_a - z_b
        out = np.zeros(k.shape[0], dtype=bool)
        for rows, w, sign in ((pc.ia[k], wa[k], 1.0), (pc.ib[k], wb[k], -1.0)):
            for rr in (rows, rows + 1):
                z = points[rr, 2]
                nz = z + sign * w * dz
                out |= (w > 0) & ((nz < np.minimum(lo, z) - 1e-9) | (nz > np.maximum(hi, z) + 1e-9))
        return out

    _, _, pair = unique_inverse(pc.a[k] * (int(pc.b.max()) + 1) + pc.b[k])
    closest = np.full(pair.max() + 1, np.inf)
    np.minimum.at(closest, pair, np.abs(rz))
    sense = np.where(rz >= 0.0, 1.0, -1.0)
    # the pair's side: that of its piece with the smallest vertical gap
    lead = np.full(pair.max() + 1, 1.0)
    first = np.isclose(np.abs(rz), closest[pair], rtol=0.0, atol=1e-12)
    lead[pair[first]] = sense[first]
    sense = lead[pair]
    bad = np.zeros(pair.max() + 1, dtype=bool)
    np.logical_or.at(bad, pair, leaves(sense))
    flip = bad[pair]
    neither = np.zeros(k.shape[0], dtype=bool)
    if flip.any():
        other_bad = np.zeros(pair.max() + 1, dtype=bool)
        np.logical_or.at(other_bad, pair, leaves(-sense))
        neither = flip & other_bad[pair]
        sense = np.where(flip & ~neither, -sense, sense)
    dz = sense * need - rz
    u[k] = 0.0
    u[k, 2] = np.where(dz >= 0.0, 1.0, -1.0)
    s[k] = np.abs(dz)
    out = np.zeros(vert.shape[0], dtype=bool)
    out[k[neither]] = True
    return out


def _partner_hits(points: np.ndarray, owner: np.ndarray, offsets: np.ndarray, probe: Segments,
                  partner: np.ndarray, monitor: LossMonitor, target: float) -> np.ndarray:
    """Per probe segment: does it come within ``target`` of plan ``partner`` (per probe segment)?
    Exact, against the partner's segments that overlap it in time (found by time, no grid)."""
    t = points[:, 3]
    base = float(t.min())
    span = float(t.max() - base) + 1.0
    key = owner * span + (t - base)  # increasing: plans are row-contiguous, times increasing
    first, last = offsets[partner], offsets[partner + 1] - 1  # the partner's first and last rows
    lo = np.searchsorted(key, partner * span + np.clip(probe.t0 - base, 0.0, span - 1.0), side="right") - 1
    hi = np.searchsorted(key, partner * span + np.clip(probe.t1 - base, 0.0, span - 1.0), side="left")
    lo = np.clip(lo, first, last - 1)
    hi = np.clip(hi, lo + 1, last)
    count = hi - lo  # partner segments lo .. hi - 1 (start rows)
    q = np.repeat(np.arange(len(probe)), count)
    row = np.repeat(lo, count) + (np.arange(q.shape[0]) - np.repeat(np.cumsum(count) - count, count))
    found = cpa_pieces(probe, q, monitor.seg, monitor.seg_of_row[row], target, with_ids=True, orient_ids=False)
    hit = np.zeros(len(probe), dtype=bool)
    hit[found.sa] = True
    return hit


def _evaluate_delays(
    points: np.ndarray, owner: np.ndarray, offsets: np.ndarray, frozen: np.ndarray, start_later: np.ndarray,
    mover: np.ndarray, partner: np.ndarray, t_loss: np.ndarray, delays: np.ndarray, target: float,
    trigger: float, monitor: LossMonitor, near: tuple[np.ndarray, tuple[np.ndarray, np.ndarray]] | None = None,
) -> tuple[np.ndarray, ...]:
    """Probe every delay option of each mover entry: (entry, mover, first shifted local row, delay,
    score, losses) per option; score 0 clean (partner separated to ``target``, no other loss below
    ``trigger``), 1 partner separated, 2 not separated. Only options that separate the partner
    (checked first, cheaply) are probed against every other plan. ``near``: (rows, their
    :meth:`~utm4d.monitoring.incremental.LossMonitor.near_later` pairs over these delays or more),
    to share one neighbour query between calls."""
    opt_of, o_mover, o_first, o_delay = _time_candidates(points, offsets, frozen, start_later, mover, t_loss, delays)
    n_opt = o_mover.shape[0]
    score = np.full(n_opt, 2, dtype=np.int64)
    n_losses = np.zeros(n_opt, dtype=np.int64)
    if n_opt == 0:
        return opt_of, o_mover, o_first, o_delay, score, n_losses
    probe, seg_opt = _probe_segments(points, offsets, o_mover, o_first, o_delay,
                                     until=t_loss[opt_of] + PROBE_WINDOW)
    hit = _partner_hits(points, owner, offsets, probe, partner[opt_of][seg_opt], monitor, target)
    hits_partner = np.zeros(n_opt, dtype=bool)
    hits_partner[seg_opt[hit]] = True
    # of the options that clear the partner, only the smallest delay of each (entry, slowed row) is
    # probed against every other plan (the batch's larger ones would only wait longer where the
    # smallest is not clean: they are tried by the next batch's smallest)
    clears = np.flatnonzero(~hits_partner)
    o = clears[np.lexsort((o_delay[clears], o_first[clears], opt_of[clears]))]
    lead = o[np.r_[True, (opt_of[o][1:] != opt_of[o][:-1]) | (o_first[o][1:] != o_first[o][:-1])]] if o.size else o
    probed = np.zeros(n_opt, dtype=bool)
    probed[lead] = True
    keep = np.flatnonzero(probed[seg_opt])
    if keep.size:
        # the options are time-shifted copies of a few rows: their neighbours are found once per
        # row, over the largest shift, and each option checks only those
        if near is None:
            rows = unique_sorted(probe.row[keep])
            near = rows, monitor.near_later(rows, float(o_delay.max()), threshold=trigger)
        base = np.searchsorted(near[0], probe.row[keep])
        found = monitor.probe_later(probe.take(keep), base, near[1], threshold=trigger)
        n_losses = np.bincount(seg_opt[keep][found.sa], minlength=n_opt)
        score = np.where(hits_partner | ~probed, 2, np.where(n_losses == 0, 0, 1))
    return opt_of, o_mover, o_first, o_delay, score, n_losses


def _time_stage(
    traffic: Traffic, points: np.ndarray, pc: Pieces, inv: np.ndarray, ukeys: np.ndarray, pairs: np.ndarray,
    frozen: np.ndarray, start_later: np.ndarray, delays: np.ndarray, target: float, trigger: float,
    monitor: LossMonitor, delay: np.ndarray, touched: np.ndarray, n_plans: int, deadline: float | None = None,
) -> np.ndarray:
    """Delay the lower-priority plan of each pair in ``pairs`` (indices into ``ukeys``), in place.

    Candidates: each mover (both at equal priority) x each option x each delay, probed against
    the current segments of every other plan. Per pair the smallest delay that separates it to
    ``target`` and leaves no other loss below ``trigger``, else the smallest that separates it
    with the fewest other losses. A plan is delayed once per round. Returns the changed rows
    and, per pair, whether it had its try (delayed, or nothing separates it; not: it waits for a
    plan delayed this round by another pair).
    """
    offsets = traffic.offsets
    prio = traffic.priority
    a = ukeys[pairs] // n_plans
    b = ukeys[pairs] % n_plans
    # loss start per pair: earliest piece
    t_first = np.full(pairs.shape[0], np.inf)
    pos = np.full(ukeys.shape[0], -1)
    pos[pairs] = np.arange(pairs.shape[0])
    sel = pos[inv] >= 0
    np.minimum.at(t_first, pos[inv[sel]], pc.t_start[sel])
    # movers: the lower-priority plan, both at equal priority (listed b first: b yields on ties)
    mv_pair, mv, other = [], [], []
    for q, (pa, pb) in enumerate(zip(a.tolist(), b.tolist())):
        movers = [pb, pa] if prio[pa] == prio[pb] else ([pa] if prio[pa] < prio[pb] else [pb])
        for m in movers:
            mv_pair.append(q)
            mv.append(m)
            other.append(pb if m == pa else pa)
    mv_pair, mv, other = np.asarray(mv_pair), np.asarray(mv, dtype=np.int64), np.asarray(other, dtype=np.int64)
    # a plan is delayed at most once a round: each mover is probed for its earliest loss only (the
    # others wait for the next round), so the options grow with the plans, not with the pairs
    o = np.lexsort((mv_pair, t_first[mv_pair], mv))
    lead = o[np.r_[True, mv[o][1:] != mv[o][:-1]]] if mv.size else o
    deferred = np.ones(pairs.shape[0], dtype=bool)
    deferred[mv_pair[lead]] = False
    mv_pair, mv, other = mv_pair[lead], mv[lead], other[lead]
    # the rows every option of every delay checks (they do not depend on the delay), and their
    # neighbours up to the largest delay later: one query for all the batches below
    c_opt, c_mover, c_first, c_delay = _time_candidates(points, offsets, frozen, start_later, mv, t_first[mv_pair],
                                                        delays[:1])
    c_probe, _ = _probe_segments(points, offsets, c_mover, c_first, c_delay,
                                 until=t_first[mv_pair][c_opt] + PROBE_WINDOW)
    near_rows = unique_sorted(c_probe.row)
    near = near_rows, monitor.near_later(near_rows, float(delays.max(initial=0.0)), threshold=trigger)
    # delays in batches of increasing size: a pair with a clean option stops looking further
    cols: list[list[np.ndarray]] = [[], [], [], [], [], []]
    pending = np.ones(pairs.shape[0], dtype=bool)
    for batch in np.array_split(delays, max(1, -(-delays.size // DELAY_BATCH))):
        e = pending[mv_pair]
        if not e.any() or (deadline is not None and cols[0] and time.perf_counter() > deadline):
            break
        got = _evaluate_delays(points, traffic.owner, offsets, frozen, start_later, mv[e], other[e],
                               t_first[mv_pair[e]], batch, target, trigger, monitor, near)
        opt_of, o_mover, o_first, o_delay, score, n_losses = got
        pair_of = mv_pair[e][opt_of]
        for c, v in zip(cols, (pair_of, o_mover, o_first, o_delay, score, n_losses)):
            c.append(v)
        pending[pair_of[score == 0]] = False
    tried = np.zeros(pairs.shape[0], dtype=bool)
    if not cols[0] or sum(c.size for c in cols[0]) == 0:
        return np.empty(0, dtype=np.int64), ~deferred
    pair_of_opt, o_mover, o_first, o_delay, score_clean, n_losses = (np.concatenate(c) for c in cols)
    # per pair: (clean, then fewest other losses, then smallest delay, then option order)
    order = np.lexsort((np.arange(o_mover.shape[0]), o_delay, n_losses, score_clean, pair_of_opt))
    first = np.flatnonzero(np.r_[True, pair_of_opt[order][1:] != pair_of_opt[order][:-1]])
    best = order[first]
    rows_changed = []
    tried[pair_of_opt[best]] = score_clean[best] == 2  # nothing separates it now
    tried[np.setdiff1d(np.arange(pairs.shape[0]), pair_of_opt)] = True  # no option at all
    tried[deferred] = False
    for k in best.tolist():
        if score_clean[k] == 2:
            continue  # try again next round
        m = int(o_mover[k])
        q = int(pair_of_opt[k])
        if touched[a[q]] or touched[b[q]]:
            continue  # waits for its turn
        tried[q] = True
        r0 = int(offsets[m] + o_first[k])
        r1 = int(offsets[m + 1])
        points[r0:r1, 3] += o_delay[k]
        delay[m] += o_delay[k]
        touched[m] = True
        rows_changed.append(np.arange(r0, r1))
    return (np.concatenate(rows_changed) if rows_changed else np.empty(0, dtype=np.int64)), tried


def _describe(
    traffic: Traffic, points: np.ndarray, left: Any, pc: Pieces, book: _PairBook, frozen: np.ndarray,
    fixed: np.ndarray, infeasible: np.ndarray, rounds: int, n_plans: int, budget: float | None = None,
    pad_reports: list | None = None, px4: bool = True,
) -> list[Unresolved]:
    """One :class:`Unresolved` per plan pair still in loss: where they are closest, and why
    (``px4``: the pushes were held to PX4's limits too)."""
    ids, prio, offsets = traffic.ids, traffic.priority, traffic.offsets
    if len(left) == 0:
        return []
    # a plan cannot change up to the end of its frozen prefix (the hub's freeze window)
    n_rows = offsets[1:] - offsets[:-1]
    local = np.arange(points.shape[0]) - np.repeat(offsets[:-1], n_rows)
    first_free = np.minimum.reduceat(np.where(frozen, np.repeat(n_rows, n_rows), local), offsets[:-1]) \
        if points.shape[0] else np.zeros(n_plans, dtype=np.int64)
    fixed_until = np.where(first_free > 0, points[offsets[:-1] + np.maximum(first_free, 1) - 1, 3], -np.inf)
    out, seen = [], set()
    for a, b, ia, ib, tm, d in zip(left.a.tolist(), left.b.tolist(), left.ia.tolist(), left.ib.tolist(),
                                   left.t_min.tolist(), left.distance.tolist()):
        if (a, b) in seen:
            continue
        seen.add((a, b))
        count = int(np.count_nonzero((left.a == a) & (left.b == b)))
        movers = [a, b] if prio[a] == prio[b] else ([a] if prio[a] < prio[b] else [b])
        stuck = [tm <= fixed_until[m] + 1e-9 for m in movers]
        slot = int(np.searchsorted(book.keys, a * n_plans + b))
        gave_up = slot < book.keys.shape[0] and book.keys[slot] == a * n_plans + b and book.given_up[slot]
        where = f"{d:.2f} m apart at t = {tm:.2f} s"
        if tm <= min(fixed_until[a], fixed_until[b]) + 1e-9:
            reason = f"{where}, when neither plan may change (freeze window, or both already there)"
        elif all(stuck):
            who = f"the lower-priority plan {ids[movers[0]]}" if len(movers) == 1 else "neither plan"
            reason = f"{where}, when {who} may change (freeze window)"
        elif gave_up:
            higher = ids[b] if prio[b] > prio[a] else ids[a] if prio[a] > prio[b] else None
            boxed = f" (boxed in by higher-priority {higher})" if higher else ""
            within = "max_speed and PX4's climb, descent and acceleration limits" if px4 else "max_speed"
            reason = (f"{where}: no push within {within} and no delay up to "
                      f"{DELAYS[-1]:g} s x {TIME_ROUNDS} separates them{boxed}")
        elif budget is not None:
            reason = f"{where}, still in loss when the time budget of {budget:g} s ran out ({rounds} rounds)"
        else:
            reason = f"{where}, still in loss after {rounds} rounds"
        pad = next((r for r in pad_reports or () if ids[a] in r.not_held or ids[b] in r.not_held), None)
        if pad is not None:
            reason += f" ({pad.reason()})"
        out.append(Unresolved(
            plan=ids[a], index=int(ia - offsets[a]), other=ids[b], other_index=int(ib - offsets[b]),
            reason=reason, count=count, time=float(tm), distance=float(d),
        ))
    return out
