"""Dynamic feasibility of a 4D plan for a multicopter under PX4 offboard control (pure numeric).

A plan is piecewise linear in time: segment k flies at the constant velocity v_k = dp_k / dt_k.
What a drone is asked at the knots is measured by finite differences (the figures quoted for a
revision, e.g. "turns with 2.3 m/s^2 between segments"):

* speed of every segment (m/s) against ``max_speed``, its climb rate against ``MPC_Z_VEL_MAX_UP``
  and its descent rate against ``MPC_Z_VEL_MAX_DN`` (PX4 and the followers cap them: a revision
  that descends faster is flown late, 3.7 m off the plan on the model for a 12.5 m hop in 5 s);
* acceleration at knot j, a_j = (v_j - v_{j-1}) / ((dt_{j-1} + dt_j) / 2) (m/s^2): its horizontal
  part against PX4's ``MPC_ACC_HOR``, its vertical part against ``MPC_ACC_UP_MAX`` (up) and
  ``MPC_ACC_DOWN_MAX`` (down);
* jerk between knots j and j+1, (a_{j+1} - a_j) / dt_j (m/s^3) against ``MPC_JERK_AUTO``;
* no segment shorter than ``min_segment`` s (a sliver turns a small displacement into a large
  acceleration).

The defaults are PX4's own limits for planned (auto-mode) trajectories, read from the PX4 SITL
of ``../shared/px4-sitl`` (PX4 main of 2026-03-02) on 2026-12-24: MPC_ACC_HOR 3.0 m/s^2,
MPC_ACC_UP_MAX 4.0 m/s^2, MPC_ACC_DOWN_MAX 3.0 m/s^2, MPC_JERK_AUTO 4.0 m/s^3, MPC_Z_VEL_MAX_UP
3.0 m/s, MPC_Z_VEL_MAX_DN 1.5 m/s. A drone configured
otherwise passes its own (:meth:`DynamicLimits.from_px4_params`).

:func:`make_feasible` changes a revised plan *after* a time ``t_from`` (the end of the hub's
freeze window: the plan before it is what the drone is flying now and stays exactly as it is):
slivers are merged, segments over ``max_speed`` are slowed and the delay caught up as soon as
later segments allow (arrival times kept wherever the speed allows), and knots that ask too much
acceleration or jerk have their displacement from the unrevised plan smoothed. What cannot be
made feasible raises :class:`Infeasible` with the reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Mapping

import numpy as np

from .plans import SPEED_TOLERANCE, position_at

# PX4's defaults (read from PX4 SITL on 2026-12-24; see the module docstring)
PX4_MPC_ACC_HOR = 3.0  # m/s^2
PX4_MPC_ACC_UP_MAX = 4.0  # m/s^2
PX4_MPC_ACC_DOWN_MAX = 3.0  # m/s^2
PX4_MPC_JERK_AUTO = 4.0  # m/s^3
PX4_MPC_Z_VEL_MAX_UP = 3.0  # m/s
PX4_MPC_Z_VEL_MAX_DN = 1.5  # m/s
MIN_SEGMENT = 1.0  # s: the shortest segment a revision may add
HEADROOM = 0.8  # fraction of a speed limit a revision's new climbs, descents and catch-ups may ask
PX4_LIMIT_PARAMETERS = ("MPC_ACC_HOR", "MPC_ACC_UP_MAX", "MPC_ACC_DOWN_MAX", "MPC_JERK_AUTO",
                        "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN")
SMOOTH_ROUNDS = 40  # rounds of displacement smoothing before a revision is called infeasible
_EPS = 1e-9


class Infeasible(ValueError):
    """A revision that cannot be made dynamically feasible (the message says why)."""


@dataclass(frozen=True)
class DynamicLimits:
    """What a revision may ask of a drone (SI units; ENU: z up)."""

    max_speed: float  # m/s
    max_acc_hor: float = PX4_MPC_ACC_HOR  # m/s^2
    max_acc_up: float = PX4_MPC_ACC_UP_MAX  # m/s^2
    max_acc_down: float = PX4_MPC_ACC_DOWN_MAX  # m/s^2
    max_jerk: float = PX4_MPC_JERK_AUTO  # m/s^3
    min_segment: float = MIN_SEGMENT  # s
    max_climb: float = PX4_MPC_Z_VEL_MAX_UP  # m/s
    max_descent: float = PX4_MPC_Z_VEL_MAX_DN  # m/s
    # fraction of max_speed a push may ask of a segment it lengthens (a segment already faster keeps
    # its own speed); below 1 the rest is the follower's to catch up a lag with (the hub: 0.9)
    speed_headroom: float = 1.0

    def __post_init__(self) -> None:
        for name in ("max_speed", "max_acc_hor", "max_acc_up", "max_acc_down", "max_jerk", "max_climb", "max_descent"):
            v = getattr(self, name)
            if not (v > 0 and (math.isfinite(v) or name != "max_speed")):  # inf: no limit (not max_speed)
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not (0.0 < self.speed_headroom <= 1.0):
            raise ValueError(f"speed_headroom must be in (0, 1], got {self.speed_headroom!r}")
        if not (math.isfinite(self.min_segment) and self.min_segment >= 0):
            raise ValueError(f"min_segment must be a non-negative number of s, got {self.min_segment!r}")

    @classmethod
    def from_px4_params(cls, max_speed: float, params: Mapping[str, float] | None = None) -> "DynamicLimits":
        """Limits from PX4 parameters by name (MPC_ACC_HOR, MPC_ACC_UP_MAX, MPC_ACC_DOWN_MAX,
        MPC_JERK_AUTO, MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN); a missing name takes PX4's default."""
        p = dict(params or {})
        unknown = sorted(set(p) - set(PX4_LIMIT_PARAMETERS))
        if unknown:
            raise ValueError(f"not a PX4 limit utm4d uses: {unknown[0]} (expected one of {', '.join(PX4_LIMIT_PARAMETERS)})")
        return cls(float(max_speed), float(p.get("MPC_ACC_HOR", PX4_MPC_ACC_HOR)),
                   float(p.get("MPC_ACC_UP_MAX", PX4_MPC_ACC_UP_MAX)),
                   float(p.get("MPC_ACC_DOWN_MAX", PX4_MPC_ACC_DOWN_MAX)),
                   float(p.get("MPC_JERK_AUTO", PX4_MPC_JERK_AUTO)),
                   max_climb=float(p.get("MPC_Z_VEL_MAX_UP", PX4_MPC_Z_VEL_MAX_UP)),
                   max_descent=float(p.get("MPC_Z_VEL_MAX_DN", PX4_MPC_Z_VEL_MAX_DN)))

    def min_durations(self, wp: np.ndarray, speed: float | np.ndarray = 1.0,
                      vertical: float | np.ndarray = 1.0) -> np.ndarray:
        """(n-1,) s the shortest each segment of ``wp`` may last: its length at max_speed, its
        climb at max_climb, its descent at max_descent (each limit times ``speed`` / ``vertical``)."""
        d = np.diff(np.asarray(wp, dtype=float)[:, :3], axis=0)
        dz = d[:, 2]
        return np.maximum.reduce([np.linalg.norm(d, axis=1) / (self.max_speed * speed),
                                  np.maximum(dz, 0.0) / (self.max_climb * vertical),
                                  np.maximum(-dz, 0.0) / (self.max_descent * vertical)])


@dataclass
class Profile:
    """Finite-difference kinematics of a plan with n knots (see the module docstring)."""

    dt: np.ndarray  # (n-1,) s, segment durations
    speed: np.ndarray  # (n-1,) m/s
    acc: np.ndarray  # (n-2, 3) m/s^2 at knots 1..n-2
    jerk: np.ndarray  # (n-3,) m/s^3 between knots 1..n-2


def differences(pos: np.ndarray, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Finite differences of consecutive positions ``pos`` (n, 3) m, ``dt`` (n-1,) s apart:
    segment velocities (n-1, 3) m/s, knot accelerations (n-2, 3) m/s^2 at knots 1..n-2, jerks
    (n-3,) m/s^3 between them (a duration <= 0 counts as infinite)."""
    v = np.diff(pos, axis=0) / np.where(dt > 0, dt, np.inf)[:, None]
    mid = 0.5 * (dt[1:] + dt[:-1])
    acc = np.diff(v, axis=0) / np.where(mid > 0, mid, np.inf)[:, None]
    jerk = np.linalg.norm(np.diff(acc, axis=0), axis=1) / np.where(dt[1:-1] > 0, dt[1:-1], np.inf)
    return v, acc, jerk


def knot_demand(acc: np.ndarray, lim: DynamicLimits) -> np.ndarray:
    """(k,) what knot accelerations ``acc`` (k, 3) ask, as a fraction of ``lim`` (> 1: over):
    the horizontal part against MPC_ACC_HOR, the vertical against MPC_ACC_UP_MAX / _DOWN_MAX."""
    az = acc[:, 2]
    return np.maximum(np.linalg.norm(acc[:, :2], axis=1) / lim.max_acc_hor,
                      np.where(az >= 0, az / lim.max_acc_up, -az / lim.max_acc_down))


def profile(wp: np.ndarray) -> Profile:
    """The plan's segment speeds, knot accelerations and jerks (``wp`` (n, 4) x, y, z m, t s)."""
    wp = np.asarray(wp, dtype=float)
    dt = np.diff(wp[:, 3])
    v, acc, jerk = differences(wp[:, :3], dt)
    return Profile(dt, np.linalg.norm(v, axis=1), acc, jerk)


def _knot_excess(pr: Profile, lim: DynamicLimits) -> np.ndarray:
    """(n,) how far each knot's acceleration / jerk is over its limit (ratio - 1; <= 0: within)."""
    n = pr.dt.shape[0] + 1
    out = np.full(n, -1.0)
    if pr.acc.shape[0]:
        out[1:-1] = knot_demand(pr.acc, lim) - 1.0
    if pr.jerk.shape[0]:
        j = pr.jerk / lim.max_jerk - 1.0
        out[1:-2] = np.maximum(out[1:-2], j)
        out[2:-1] = np.maximum(out[2:-1], j)
    return out


def violations(wp: np.ndarray, lim: DynamicLimits, t_from: float = -math.inf,
               reference: np.ndarray | None = None) -> list[str]:
    """One line per limit a plan breaks after ``t_from`` (s) (empty: feasible). With
    ``reference`` (the unrevised plan) a knot or segment that the reference itself has, with the
    same or a larger demand, is not counted: the revision is judged on what it adds."""
    wp = np.asarray(wp, dtype=float)
    if wp.shape[0] < 2:
        return []
    pr = profile(wp)
    t = wp[:, 3]
    seg_after = t[1:] > t_from + _EPS
    out: list[str] = []
    need = lim.min_durations(wp)  # s at max_speed / max_climb / max_descent
    fast = seg_after & (need > pr.dt * (1 + SPEED_TOLERANCE))
    if reference is not None:
        fast &= ~_inherited_speed(wp, pr.dt, reference, lim)
    if fast.any():
        k = int(np.argmax(need / np.where(pr.dt > 0, pr.dt, np.inf) * fast))
        vz = (wp[k + 1, 2] - wp[k, 2]) / pr.dt[k]
        out.append(f"segment {k} ({t[k]:.2f}-{t[k + 1]:.2f} s) asks {pr.speed[k]:.3f} m/s, {vz:+.2f} m/s vertical "
                   f"(max_speed {lim.max_speed:g} m/s, climb {lim.max_climb:g}, descent {lim.max_descent:g} m/s)")
    short = seg_after & (pr.dt < lim.min_segment - _EPS)
    if reference is not None:  # the reference's own short segment (both ends its consecutive knots)
        rt = np.round(np.asarray(reference, dtype=float)[:, 3], 6)
        k0 = np.searchsorted(rt, np.round(t[:-1], 6))
        own = (k0 + 1 < rt.shape[0]) & (rt[np.minimum(k0, rt.shape[0] - 1)] == np.round(t[:-1], 6)) & (
            rt[np.minimum(k0 + 1, rt.shape[0] - 1)] == np.round(t[1:], 6))
        short &= ~own
    if short.any():
        k = int(np.argmax(short))
        out.append(f"segment {k} ({t[k]:.2f}-{t[k + 1]:.2f} s) lasts {pr.dt[k]:.2f} s < {lim.min_segment:g} s")
    ex = _knot_excess(pr, lim)
    ex[t < t_from - _EPS] = -1.0  # the knot at t_from counts: its new segment is the revision's
    if reference is not None:
        ex[_inherited_knots(wp, ex, reference, lim)] = -1.0
    if (ex > 1e-6).any():
        j = int(np.argmax(ex))
        a = pr.acc[j - 1] if 1 <= j <= pr.acc.shape[0] else np.zeros(3)
        jerk = max((pr.jerk[i] for i in (j - 2, j - 1) if 0 <= i < pr.jerk.shape[0]), default=0.0)
        out.append(f"knot {j} ({t[j]:.2f} s) asks {np.linalg.norm(a[:2]):.2f} m/s^2 horizontal (max "
                   f"{lim.max_acc_hor:g}), {a[2]:+.2f} m/s^2 vertical (max +{lim.max_acc_up:g}/-{lim.max_acc_down:g}), "
                   f"jerk {jerk:.2f} m/s^3 (max {lim.max_jerk:g})")
    return out


def _inherited_speed(wp: np.ndarray, dt: np.ndarray, reference: np.ndarray, lim: DynamicLimits) -> np.ndarray:
    """(n-1,) segments that ask no more of the limits than the reference's segment at their mid-time."""
    ref = np.asarray(reference, dtype=float)
    r_ratio = lim.min_durations(ref) / np.where(np.diff(ref[:, 3]) > 0, np.diff(ref[:, 3]), np.inf)
    mid = 0.5 * (wp[1:, 3] + wp[:-1, 3])
    k = np.clip(np.searchsorted(ref[:, 3], mid) - 1, 0, r_ratio.shape[0] - 1)
    return lim.min_durations(wp) / np.where(dt > 0, dt, np.inf) <= r_ratio[k] * (1 + SPEED_TOLERANCE)


def _inherited_knots(wp: np.ndarray, excess: np.ndarray, reference: np.ndarray, lim: DynamicLimits) -> np.ndarray:
    """(n,) knots at a reference knot's time whose excess is no larger than the reference's there."""
    ref = np.asarray(reference, dtype=float)
    rex = _knot_excess(profile(ref), lim)
    k = np.searchsorted(ref[:, 3], wp[:, 3])
    k = np.clip(k, 0, ref.shape[0] - 1)
    same = np.abs(ref[k, 3] - wp[:, 3]) <= 1e-6
    return same & (excess <= rex[k] + 1e-9)


def _merge_slivers(wp: np.ndarray, t_from: float, min_segment: float, keep: np.ndarray) -> np.ndarray:
    """Drop knots after ``t_from`` that bound a segment shorter than ``min_segment`` s (never the
    last knot, a knot at or before ``t_from``, or one marked ``keep``); of two droppable knots the
    later goes, one at a time, the shortest segment first. A kept knot right after a fixed one that
    is not kept goes too (a plan knot 0.5 s after the freeze boundary's sample, where a retimed
    plan's knots left the tau grid): only two kept knots make a short segment the plan's own."""
    wp = wp.copy()
    keep = keep.copy()
    while wp.shape[0] > 2:
        dt = np.diff(wp[:, 3])
        t = wp[:, 3]
        after = t > t_from + _EPS
        after[-1] = False
        can = after & ~keep
        # a fixed sample, then a kept knot that does not begin a short segment of the plan's own
        own_next = np.r_[keep[1:-1] & keep[2:] & (dt[1:] < min_segment - _EPS), False]
        boxed = ~can[:-1] & ~can[1:] & ~keep[:-1] & ~after[:-1] & after[1:] & ~own_next
        bad = (dt < min_segment - _EPS) & (can[:-1] | can[1:] | boxed)
        if not bad.any():
            break
        k = int(np.flatnonzero(bad)[np.argmin(dt[bad])])
        drop = k + 1 if (can[k + 1] or boxed[k]) else k
        wp = np.delete(wp, drop, axis=0)
        keep = np.delete(keep, drop)
    return wp


def _retime(wp: np.ndarray, t_from: float, lim: DynamicLimits, reference: np.ndarray | None = None) -> np.ndarray:
    """Slow every segment after ``t_from`` to within max_speed, max_climb and max_descent and
    catch the delay up as soon as the later segments allow: t'_k = max(t_k, t'_{k-1} + the
    segment's shortest duration) (never early). Headroom (a drone asked for exactly its limit has
    nothing left to correct an error with: on PX4 SITL a descent at MPC_Z_VEL_MAX_DN, then a
    catch-up at max_speed, left it 7.6 m behind to the plan's end): a segment the revision made
    (not the ``reference``'s own) climbs or descends at most :data:`HEADROOM` of the limit and flies
    at most ``lim.speed_headroom`` of max_speed, and a
    segment that catches a delay up flies at most :data:`HEADROOM` of max_speed (or as fast as it
    was)."""
    t = wp[:, 3]
    first = int(np.searchsorted(t, t_from + _EPS))  # first knot strictly after t_from
    if first >= t.shape[0] or first == 0:
        return wp
    own = (_inherited_speed(wp, np.diff(t), reference, lim) if reference is not None
           else np.zeros(t.shape[0] - 1, dtype=bool))
    dt = np.diff(t)
    d_lim = lim.min_durations(wp, speed=np.where(own, 1.0, lim.speed_headroom), vertical=np.where(own, 1.0, HEADROOM))
    d_catch = np.minimum(dt, lim.min_durations(wp, speed=HEADROOM, vertical=HEADROOM))
    # and no catch-up squeezes a segment under min_segment (one already shorter keeps its length)
    d_min = np.maximum.reduce([d_lim, d_catch, np.minimum(dt, lim.min_segment)])
    out = wp.copy()
    # forward pass from the last fixed knot: t'_k = C_k + max_{j<=k} (t_j - C_j), C = cumsum of d_min
    seg = d_min[first - 1:]
    c = np.concatenate([[0.0], np.cumsum(seg)])
    base = t[first - 1:]
    out[first - 1:, 3] = c + np.maximum.accumulate(base - c)
    return out


def make_feasible(revised: np.ndarray, t_from: float, lim: DynamicLimits,
                  reference: np.ndarray | None = None, smooth: bool = True) -> np.ndarray:
    """``revised`` (n, 4) made feasible after ``t_from`` s (unchanged up to it), see the module
    docstring. ``reference`` (the unrevised plan, same time axis): its own knots are kept and
    what it asks itself is not held against the revision; smoothing acts on the displacement
    from it. Raises :class:`Infeasible` with the reason when the limits cannot be met.
    ``smooth`` False: slivers and speed only (acceleration and jerk left as they are; the hub's
    fallback when the smoothed displacement would no longer separate the drones)."""
    wp = np.asarray(revised, dtype=float)
    if wp.shape[0] < 3 or wp[-1, 3] <= t_from:
        return wp.copy()
    ref = None if reference is None else np.asarray(reference, dtype=float)
    keep = np.zeros(wp.shape[0], dtype=bool)
    if ref is not None:  # the plan's own knots (its corners) stay, unless they are what is short
        k = np.clip(np.searchsorted(ref[:, 3], wp[:, 3]), 0, ref.shape[0] - 1)
        keep = np.abs(ref[k, 3] - wp[:, 3]) <= 1e-6
    wp = _merge_slivers(wp, t_from, lim.min_segment, keep)
    out = _retime(wp, t_from, lim, ref)
    for _ in range(SMOOTH_ROUNDS if smooth else 0):
        pr = profile(out)
        ex = _knot_excess(pr, lim)
        t = out[:, 3]
        ex[t < t_from - _EPS] = -1.0
        ex[-1] = -1.0
        if ref is not None:
            ex[_inherited_knots(out, ex, ref, lim)] = -1.0
        bad = np.flatnonzero(ex > 1e-6)
        if bad.size == 0:
            break
        # smooth the displacement (from the reference, else the position) at the offending knots
        # and their movable neighbours: a quarter of the way to the mean of the two neighbours
        base = position_at(ref, wp[:, 3]) if ref is not None else np.zeros_like(wp[:, :3])
        disp = wp[:, :3] - base
        movable = (wp[:, 3] > t_from + _EPS)
        movable[-1] = False
        idx = np.unique(np.clip(np.concatenate([bad - 1, bad, bad + 1]), 1, wp.shape[0] - 2))
        idx = idx[movable[idx]]
        if idx.size == 0:
            break
        target = 0.5 * (disp[idx - 1] + disp[idx + 1])
        disp[idx] += 0.5 * (target - disp[idx])
        wp = np.column_stack([base + disp, wp[:, 3]])
        out = _retime(wp, t_from, lim, ref)
    problems = violations(out, lim if smooth else replace(lim, max_acc_hor=math.inf, max_acc_up=math.inf,
                                                             max_acc_down=math.inf, max_jerk=math.inf), t_from, ref)
    if problems:
        raise Infeasible("; ".join(problems))
    return out


def traffic_over_limits(points: np.ndarray, offsets: np.ndarray, max_speed: np.ndarray,
                        reference: np.ndarray | None = None, lim: DynamicLimits | None = None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Per plan of a flat traffic (``points`` (N, 4), ``offsets`` (P+1,), ``max_speed`` (P,) m/s):
    (a segment over its max_speed; a segment over ``lim``'s climb / descent rates or a knot over its
    acceleration / jerk limits, PX4's defaults when None), vectorised over all plans. With ``reference`` (N, 4), the same rows
    before resolution, a segment or knot no worse than the reference's is not counted."""
    lim = lim or DynamicLimits(1.0)
    n_plans = offsets.shape[0] - 1
    owner = np.repeat(np.arange(n_plans), np.diff(offsets))

    def rows(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pr = profile(pts)  # across plan boundaries too: masked below
        ex = np.full(pts.shape[0], -1.0)
        if pr.acc.shape[0]:
            ex[1:-1] = knot_demand(pr.acc, lim) - 1.0
        jerk = np.full(pts.shape[0], -1.0)
        if pr.jerk.shape[0]:
            jerk[1:-2] = pr.jerk / lim.max_jerk - 1.0
        return pr.speed, ex, jerk

    if points.shape[0] < 2:
        return np.zeros(n_plans, dtype=bool), np.zeros(n_plans, dtype=bool)
    speed, ex, jerk = rows(points)
    same = owner[1:] == owner[:-1]  # segment k joins rows k, k+1 of one plan
    inner = np.zeros(points.shape[0], dtype=bool)  # knots with a segment of their own plan on each side
    inner[1:-1] = same[1:] & same[:-1]
    inner_j = np.zeros(points.shape[0], dtype=bool)  # jerk between knots j, j+1 (both inner)
    inner_j[:-1] = inner[:-1] & inner[1:]
    def vertical(pts: np.ndarray) -> np.ndarray:  # > 1: over the climb or descent rate
        dt, dz = np.diff(pts[:, 3]), np.diff(pts[:, 2])
        dt = np.where(dt > 0, dt, np.inf)
        return np.maximum(np.maximum(dz, 0.0) / lim.max_climb, np.maximum(-dz, 0.0) / lim.max_descent) / dt

    fast = same & (speed > max_speed[owner[:-1]] * (1 + SPEED_TOLERANCE))
    steep = same & (vertical(points) > 1 + SPEED_TOLERANCE)
    sharp = inner & (ex > 1e-6)
    jerky = inner_j & (jerk > 1e-6)
    if reference is not None:
        ref = np.asarray(reference, dtype=float)
        r_speed, r_ex, r_jerk = rows(ref)
        fast &= speed > r_speed * (1 + SPEED_TOLERANCE)
        steep &= vertical(points) > vertical(ref) * (1 + SPEED_TOLERANCE)
        sharp &= ex > r_ex + 1e-9
        jerky &= jerk > r_jerk + 1e-9
    over_speed = np.zeros(n_plans, dtype=bool)
    over_speed[owner[:-1][fast]] = True
    over_dyn = np.zeros(n_plans, dtype=bool)
    over_dyn[owner[sharp | jerky]] = True
    over_dyn[owner[:-1][steep]] = True
    return over_speed, over_dyn
