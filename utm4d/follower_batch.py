"""The trajectory follower's law for many drones at once (row i of every array is drone i).

The one implementation of the default follower (``trajectory``, see
:class:`utm4d.follower.TrajectoryFollower` for what each term is for and how it was measured on
real PX4): the one-drone class used by ``utm4d fly`` and ``utm4d track`` is this core with one row,
and ``utm4d simulate`` steps every airborne drone in one call. Every call takes the plan clock
``t`` (s, shared), the measured ENU positions (n, 3) m and velocities (n, 3) m/s, and returns the
trajectory setpoint PX4 is sent: velocity feed-forward (m/s), position (m), acceleration (m/s^2).

Plans are dense reference curves (:func:`utm4d.generator.densify`) laid end to end in one array,
so the scheduled positions of all drones at their query times are one ``searchsorted``. Pure
numerics, no I/O, no Python loop over drones.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from .generator import DEFAULT_SPACING, densify

PRESTART_HOLD = 2.0  # s held at the first waypoint before t0 without a flying start
BACK_OFF_SPEED = 1.0  # m/s, the flying start's move back along the first segment
START_WAIT = 1.0  # s held at the back-off point before the run-up
HINT_STEPS = 3  # pieces a hinted lookup walks forward before it falls back to the full search


def bounded(v: np.ndarray, limit: float | np.ndarray) -> np.ndarray:
    """Rows of ``v`` (..., 3) scaled down to norm <= limit (direction kept)."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    limit = np.asarray(limit, dtype=float)
    if limit.ndim:
        limit = limit[..., None]
    return np.where(n > limit, v * (limit / np.where(n > 0, n, 1.0)), v)


def cap_velocities(v: np.ndarray, max_speed: np.ndarray, max_up: np.ndarray, max_down: np.ndarray) -> np.ndarray:
    """Rows of ``v`` (n, 3) ENU m/s scaled down, direction kept, to |v| <= max_speed and the climb /
    descent limits (n,) (PX4 would clip the vertical part alone and bend the path)."""
    n = np.linalg.norm(v, axis=1)
    scale = np.where(n > max_speed, max_speed / np.where(n > 0, n, 1.0), 1.0)
    vz = v[:, 2] * scale
    safe = np.where(vz != 0, vz, 1.0)
    scale = np.where(vz > max_up, scale * (max_up / safe), np.where(vz < -max_down, scale * (-max_down / safe), scale))
    return np.where((scale < 1.0)[:, None], v * scale[:, None], v)


class Curves:
    """The plans of n drones end to end (their waypoints, or their dense curves when smoothed):
    scheduled positions at per-drone times, linear in time between points."""

    def __init__(self, plans: Sequence[np.ndarray], smooth: bool = False, spacing: float = DEFAULT_SPACING):
        self.waypoints = [np.asarray(w, dtype=float) for w in plans]
        if smooth:
            dense = [densify(w, spacing, True) for w in self.waypoints]
            times, points = [c.time for c in dense], [c.points for c in dense]
        else:  # a polyline's dense curve is linear in time between its waypoints: the waypoints say it all
            times, points = [w[:, 3] for w in self.waypoints], [w[:, :3] for w in self.waypoints]
        sizes = np.array([t.shape[0] for t in times], dtype=np.int64)
        if (sizes < 2).any():
            raise ValueError("every plan needs two waypoints")
        self.first = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        self.last = self.first + sizes - 1
        self.time = np.concatenate(times)
        self.points = np.concatenate(points)
        self.t0 = self.time[self.first]
        self.t_end = self.time[self.last]
        base = float(self.time.min())
        self._span = float(self.time.max()) - base + 1.0
        self._base = base
        rows = np.repeat(np.arange(len(times)), sizes)
        self._keys = (self.time - base) + rows * self._span  # increasing: one search for every drone

    def __len__(self) -> int:
        return len(self.waypoints)

    def piece(self, t: np.ndarray, rows: np.ndarray, lo: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Index i (m, ...) of the piece [i, i + 1] holding each time ``t`` (m, ...) s of drones
        ``rows`` (m,), and the time clamped to the plan. ``lo`` (m,): a piece at or before the answer
        (that of an earlier time of the same drone): the answer is walked to from it, at most
        HINT_STEPS pieces (a follower's window spans one or two), instead of searched for."""
        sh = (-1,) + (1,) * (np.ndim(t) - 1)
        t0, t1 = self.t0[rows].reshape(sh), self.t_end[rows].reshape(sh)
        tq = np.minimum(np.maximum(t, t0), t1)
        first, top = self.first[rows].reshape(sh), self.last[rows].reshape(sh) - 1
        if lo is not None:
            i = np.broadcast_to(np.minimum(np.maximum(lo.reshape(sh), first), top), tq.shape)
            i = np.where(self.time[i] > tq, first, i)  # not at or before it after all: from the start
            for _ in range(HINT_STEPS):
                nxt = np.minimum(i + 1, top)
                step = (nxt > i) & (self.time[nxt] <= tq)
                if not step.any():
                    return i, tq
                i = np.where(step, nxt, i)
            nxt = np.minimum(i + 1, top)
            if not ((nxt > i) & (self.time[nxt] <= tq)).any():
                return i, tq
        key = (tq - self._base) + rows.reshape(sh) * self._span
        i = np.searchsorted(self._keys, key, side="right") - 1
        return np.minimum(np.maximum(i, first), top), tq

    def position_at_time(self, t: np.ndarray, rows: np.ndarray, lo: np.ndarray | None = None) -> np.ndarray:
        """Scheduled positions (m, k, 3) ENU m of drones ``rows`` (m,) at times ``t`` (m, k) s,
        each clamped to its plan (``lo``: see :meth:`piece`)."""
        i, tq = self.piece(t, rows, lo)
        ta, tb = self.time[i], self.time[i + 1]
        dt = tb - ta
        w = np.where(dt > 0, (tq - ta) / np.where(dt > 0, dt, 1.0), 1.0)
        w = np.minimum(np.maximum(w, 0.0), 1.0)[..., None]
        pa = self.points[i]
        return pa + w * (self.points[i + 1] - pa)


class TrajectoryBatch:
    """4D trajectory setpoints for n drones (the ``trajectory`` follower's law; parameters as in
    :class:`utm4d.follower.TrajectoryFollower`, shared by the batch; ``max_speed``, ``max_up``,
    ``max_down`` m/s per drone)."""

    def __init__(self, plans: Sequence[np.ndarray], max_speed: np.ndarray | float, *,
                 smooth: bool = False, spacing: float = DEFAULT_SPACING,
                 max_up: np.ndarray | float = 3.0, max_down: np.ndarray | float = 1.5,
                 lead: float = 0.1, window: float = 1.2, drag: np.ndarray | float = 1.0, k_int: float = 0.3,
                 int_limit: float = 1.5, pos_gain: tuple[float, float] = (0.95, 1.0), acceleration: bool = True,
                 rate_hz: float = 20.0, samples: int = 9, k_pos: float = 1.0, int_zone: float = 0.5,
                 drift_window: float = 0.5, drift_limit: float = 0.5, drift_gate: float = math.inf,
                 start_acc: float = 1.5, inflight: np.ndarray | bool = False):
        n = self.n = len(plans)
        # drones that enter flying their first segment (a fast-time simulation's traffic already in
        # the air): no flying start, the plan extended backwards at its first segment's velocity
        self.inflight = np.broadcast_to(np.asarray(inflight, dtype=bool), (n,)).copy()
        self.smooth, self.spacing = bool(smooth), float(spacing)
        self.max_speed = np.broadcast_to(np.asarray(max_speed, dtype=float), (n,)).copy()
        if (self.max_speed <= 0).any():
            raise ValueError("max_speed must be positive")
        self.max_up = np.broadcast_to(np.asarray(max_up, dtype=float), (n,)).copy()
        self.max_down = np.broadcast_to(np.asarray(max_down, dtype=float), (n,)).copy()
        self.lead, self.window = float(lead), float(window)
        self.drag = np.broadcast_to(np.asarray(drag, dtype=float), (n,)).copy()  # 1/s, per drone (its airframe)
        self.k_pos, self.k_int = float(k_pos), float(k_int)
        self.int_limit, self.int_zone = float(int_limit), float(int_zone)
        self.drift_window, self.drift_limit, self.drift_gate = float(drift_window), float(drift_limit), float(drift_gate)
        self.start_acc = float(start_acc)
        self.pos_gain = np.array([pos_gain[0], pos_gain[0], pos_gain[1]], dtype=float)
        self.acceleration = bool(acceleration)
        self.rate_hz = float(rate_hz)
        self._u = np.linspace(-0.5, 0.5, max(2, int(samples)))  # window sample offsets, fraction
        self.curves = Curves(plans, self.smooth, self.spacing)
        self.integral = np.zeros((n, 3))  # m, the integral of the measured error
        self.drift = np.zeros((n, 3))  # m/s, the last velocity-estimate drift estimates
        self.last_time = np.full(n, np.nan)  # s, plan time of each drone's last call
        self._vsum = np.zeros((n, 3))
        self._v_prev = np.zeros((n, 3))
        self._v_prev_ok = np.zeros(n, dtype=bool)
        self._drift_t = np.full(n, np.nan)
        k = int(math.ceil(self.drift_window * self.rate_hz * 1.5)) + 4  # slots: the window's calls and then some
        self._hist_t = np.full(k, -np.inf)  # drift-fit samples: shared stamps, per-drone x and validity
        self._hist_x = np.zeros((n, k, 3))
        self._hist_ok = np.zeros((n, k), dtype=bool)
        self._hist_i = 0
        self.start = self._flying_start(np.arange(n))  # (u (n, 3), v (n,), t_run (n,))
        self._hint = self.curves.first.copy()  # per drone, the piece of its last window's start

    # ---------------------------------------------------------------- plans
    def _flying_start(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(unit direction, scheduled speed m/s, run-up time s) of each drone's first segment."""
        wp0 = np.array([self.curves.waypoints[i][0] for i in rows]).reshape(-1, 4)
        wp1 = np.array([self.curves.waypoints[i][1] for i in rows]).reshape(-1, 4)
        d = wp1[:, :3] - wp0[:, :3]
        n = np.linalg.norm(d, axis=1)
        dt = wp1[:, 3] - wp0[:, 3]
        inflight = self.inflight[rows]
        moving = (n >= 1e-6) & (dt > 0) & ((self.start_acc > 0) | inflight)
        v = np.where(moving, np.minimum(n / np.where(dt > 0, dt, 1.0), self.max_speed[rows]), 0.0)
        u = np.where(moving[:, None], d / np.where(n > 0, n, 1.0)[:, None], 0.0)
        t_run = np.where(moving & ~inflight, v / (self.start_acc if self.start_acc > 0 else 1.0), 0.0)
        return u, v, t_run  # t_run 0 with v > 0: flown in at speed

    def set_plans(self, revised: dict[int, np.ndarray]) -> None:
        """New plans for some drones mid-flight. One revised before its flight reached its first
        waypoint's time keeps a flying start onto the new plan; later, none. The integral and the
        drift estimate belong to the vehicle and its estimator, not the plan: kept."""
        if not revised:
            return
        plans = list(self.curves.waypoints)
        for i, w in revised.items():
            plans[i] = w
        old = self.curves
        self.curves = Curves(plans, self.smooth, self.spacing)
        rows = np.array(sorted(revised), dtype=np.int64)
        c = self.curves  # the hints move with the plans' places in the arrays; a new plan's from its start
        self._hint = c.first + np.minimum(self._hint - old.first, c.last - c.first - 1)
        self._hint[rows] = c.first[rows]
        u, v, t_run = self._flying_start(rows)
        started = ~np.isnan(self.last_time[rows]) & (self.last_time[rows] >= self.curves.t0[rows] - START_WAIT)
        su, sv, st = self.start
        su[rows] = np.where(started[:, None], 0.0, u)
        sv[rows] = np.where(started, 0.0, v)
        st[rows] = np.where(started, 0.0, t_run)

    @property
    def prestart(self) -> np.ndarray:
        """s before t0 that each drone's follower flies itself: a short hold, or the flying start's
        back-off, wait and run-up."""
        _, v, t_run = self.start
        fly = 0.5 * v * t_run / BACK_OFF_SPEED + START_WAIT + t_run + 0.5 * self.window + self.lead
        return np.where(self.inflight, 0.0, np.where(v > 0, fly, PRESTART_HOLD))

    # ---------------------------------------------------------------- reference
    def raw_position(self, ts: np.ndarray, rows: np.ndarray, lo: np.ndarray | None = None) -> np.ndarray:
        """The positions to track (m, k, 3) at times ``ts`` (m, k) s, before smoothing: each plan
        from t0 on; before t0 a flying start (back off along the first segment, wait, run up at
        ``start_acc`` so as to pass the first waypoint at t0 at the scheduled speed); a drone that
        enters in flight, its first segment extended backwards."""
        out = self.curves.position_at_time(ts, rows, lo)
        u, v, t_run = self.start
        c0 = self.curves.t0[rows]
        pre = (v[rows] > 0) & (ts.min(axis=1) < c0)  # drones flying their start now
        if not pre.any():
            return out
        sub = np.flatnonzero(pre)
        r, tsub, c0 = rows[sub], ts[sub], c0[sub][:, None]
        vr, tr = v[r][:, None], t_run[r][:, None]
        back = 0.5 * vr * tr  # m behind the first waypoint where the run-up begins
        t_back = back / BACK_OFF_SPEED  # s, the slow move back
        tau = tsub - (c0 - tr)  # s into the run-up
        x = np.where(tau >= 0, -back + 0.5 * self.start_acc * np.minimum(np.maximum(tau, 0.0), tr) ** 2, -back)
        t_mb = c0 - tr - START_WAIT - tsub  # > 0: still moving back from the waypoint
        x = np.where(t_mb > 0, -back * np.minimum(np.maximum(1.0 - t_mb / np.where(t_back > 0, t_back, 1.0), 0.0), 1.0), x)
        x = np.where(tr > 0, x, vr * (tsub - c0))  # in flight: on the line, at speed
        p0 = self.curves.points[self.curves.first[r]]
        out[sub] = np.where((tsub < c0)[..., None], p0[:, None, :] + x[..., None] * u[r][:, None, :], out[sub])
        return out

    def _window_times(self, t: float) -> np.ndarray:
        w, h = self.window, 1e-3
        return np.concatenate([t + self._u * w, [t + w / 2 - h, t - w / 2 + h]])

    def _smooth(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Window mean position, its velocity and acceleration from raw samples (m, k + 2, 3)."""
        w, h = self.window, 1e-3
        ends, pts = pts[:, -2:], pts[:, :-2]
        p = (pts[:, 1:] + pts[:, :-1]).sum(axis=1) / (2.0 * (pts.shape[1] - 1))  # trapezoidal mean
        v = (pts[:, -1] - pts[:, 0]) / w
        v_hi = (pts[:, -1] - ends[:, 0]) / h  # just inside each window end
        v_lo = (ends[:, 1] - pts[:, 0]) / h
        return p, v, (v_hi - v_lo) / w

    def reference(self, t: float, rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Smoothed positions (m, 3) ENU m, velocities m/s, accelerations m/s^2 to track at time t."""
        rows = np.arange(self.n) if rows is None else rows
        if self.window <= 1e-6:
            ts = np.broadcast_to(np.array([t, t + 1e-3, t - 1e-3]), (rows.shape[0], 3))
            pts = self.raw_position(ts, rows)
            return pts[:, 0], (pts[:, 1] - pts[:, 2]) / 2e-3, np.zeros((rows.shape[0], 3))
        ts = np.broadcast_to(self._window_times(t), (rows.shape[0], self._u.shape[0] + 2))
        return self._smooth(self.raw_position(ts, rows))

    def _references(self, t: float, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The smoothed reference at t + lead (position, velocity, acceleration: what to send) and
        its position at t (the error now), (m, 3) each. A drone whose whole window lies on one
        piece of its plan (most of them, most of the time) gets it in closed form: the window's
        mean of a linear piece is its value at the centre, its acceleration 0; the others sample
        the window."""
        m = rows.shape[0]
        w, lead = self.window, self.lead
        if w <= 1e-6:
            p_ref, v_ref, a_ref = self.reference(t + lead, rows)
            return p_ref, v_ref, a_ref, self.reference(t, rows)[0]
        c = self.curves
        i_lo, _ = c.piece(np.full(m, t - w / 2), rows, self._hint[rows])  # (the plan clock only moves on)
        self._hint[rows] = i_lo
        i_hi, _ = c.piece(np.full(m, t + lead + w / 2), rows, i_lo)
        straight = ((i_lo == i_hi) & (t - w / 2 >= c.t0[rows]) & (t + lead + w / 2 <= c.t_end[rows]))
        p_ref, v_ref, a_ref, p_now = (np.empty((m, 3)) for _ in range(4))
        if straight.any():
            s = np.flatnonzero(straight)
            i = i_lo[s]
            ta, dt = c.time[i], c.time[i + 1] - c.time[i]
            pa, dp = c.points[i], c.points[i + 1] - c.points[i]
            p_ref[s] = pa + ((t + lead - ta) / dt)[:, None] * dp
            p_now[s] = pa + ((t - ta) / dt)[:, None] * dp
            v_ref[s] = dp / dt[:, None]
            a_ref[s] = 0.0
        if not straight.all():
            s = np.flatnonzero(~straight)
            k = self._u.shape[0] + 2
            both = np.concatenate([self._window_times(t + lead), self._window_times(t)])
            pts = self.raw_position(np.broadcast_to(both, (s.shape[0], 2 * k)), rows[s], i_lo[s])
            p_ref[s], v_ref[s], a_ref[s] = self._smooth(pts[:, :k])
            p_now[s] = self._smooth(pts[:, k:])[0]
        return p_ref, v_ref, a_ref, p_now

    # ---------------------------------------------------------------- the law
    def _drift_rate(self, t: float, p: np.ndarray, v: np.ndarray, dt: np.ndarray, quiet: np.ndarray,
                    rows: np.ndarray) -> np.ndarray:
        """The velocity estimates' drift from the position estimates' rate, d = v - dp/dt (m, 3)
        ENU m/s: the least-squares slope of x = p - integral(v dt) over the last ``drift_window``
        s, sign flipped; the last estimate while fewer than 5 samples over half a window are in."""
        if self.drift_window <= 0:
            return np.zeros((rows.shape[0], 3))
        # a gap between calls (a link loss): start over
        gap = ~np.isnan(self._drift_t[rows]) & (t - self._drift_t[rows] > 0.5)
        if gap.any():
            g = rows[gap]
            self._hist_ok[g] = False
            self._vsum[g] = 0.0
            self.drift[g] = 0.0
            self._v_prev_ok[g] = False
        self._drift_t[rows] = t
        # trapezoidal: the rectangle rule's a*dt/2 offset was fitted as a drift toward the acceleration
        ok_prev = self._v_prev_ok[rows][:, None]
        inc = np.where(ok_prev, 0.5 * (v + self._v_prev[rows]), v) * dt[:, None]
        vsum = self._vsum[rows] + inc
        self._vsum[rows] = vsum
        self._v_prev[rows] = v
        self._v_prev_ok[rows] = True
        j = self._hist_i
        self._hist_i = (j + 1) % self._hist_t.shape[0]
        self._hist_t[j] = t
        self._hist_ok[:, j] = False
        self._hist_ok[rows, j] = quiet
        self._hist_x[rows, j] = p - vsum
        on = self._hist_ok[rows] & (self._hist_t >= t - self.drift_window)  # (m, k)
        w = on.astype(float)
        cnt = w.sum(axis=1)
        span = (np.where(on, self._hist_t, -np.inf).max(axis=1)
                - np.where(on, self._hist_t, np.inf).min(axis=1))  # -inf when none
        fit = (cnt >= 5) & (span >= 0.5 * self.drift_window)
        d = self.drift[rows]
        if fit.any():
            tt = np.where(on, self._hist_t, 0.0)
            c = np.where(cnt > 0, cnt, 1.0)
            tc = (tt - (tt.sum(axis=1) / c)[:, None]) * w  # (m, k), centred: sum(tc) = 0, so
            den = (tc * tc).sum(axis=1)  # the slope needs no mean of x
            slope = np.einsum("mk,mkd->md", tc, self._hist_x[rows]) / np.where(den > 0, den, 1.0)[:, None]
            d = np.where(fit[:, None], bounded(-slope, self.drift_limit), d)
            self.drift[rows] = d
        return d

    def command(self, t: float, position: np.ndarray, velocity: np.ndarray,
                rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Setpoints for drones ``rows`` (default all) at plan time ``t`` (s) from their measured
        positions (m, 3) ENU m and velocities m/s: (velocity feed-forward m/s, position m,
        acceleration m/s^2 or NaN when ``acceleration`` is off), each (m, 3)."""
        rows = np.arange(self.n) if rows is None else np.asarray(rows, dtype=np.int64)
        p = np.asarray(position, dtype=float).reshape(-1, 3)
        v = np.asarray(velocity, dtype=float).reshape(-1, 3)
        t_prev = self.last_time[rows]
        dt = np.where(np.isnan(t_prev), 1.0 / self.rate_hz, np.minimum(np.maximum(t - t_prev, 0.0), 0.5))
        self.last_time[rows] = t
        p_ref, v_ref, a_ref, p_now = self._references(t, rows)
        e_now = p_now - p  # m, the measured position against the plan now
        quiet = np.linalg.norm(a_ref, axis=1) <= self.drift_gate
        # the vertical part clipped alone (its position setpoint keeps the path)
        v_ff = v_ref + self._drift_rate(t, p, v, dt, quiet, rows)
        up, down, vmax = self.max_up[rows], self.max_down[rows], self.max_speed[rows]
        v_ff[:, 2] = np.minimum(np.maximum(v_ff[:, 2], -down), up)
        v_ff = cap_velocities(v_ff, vmax, up, down)
        if self.k_int > 0:
            # PX4's P-only position loop on a drifting velocity estimate settles off the setpoint:
            # this integral (1/s) moves the setpoint until the measured position is on the plan;
            # only errors under int_zone m (not the catch-up from rest)
            grow = (np.linalg.norm(e_now, axis=1) < self.int_zone)[:, None]
            integ = self.integral[rows]
            self.integral[rows] = np.where(grow, bounded(integ + self.k_int * e_now * dt[:, None], self.int_limit), integ)
        err = p_ref - p + self.k_pos * e_now + self.integral[rows]
        # the velocity PX4 will demand: v_ff + gain * (p_sp - p); the position part shortened so
        # that it stays within the vertical limits (its vertical part alone) and max_speed
        e = self.pos_gain * err
        vz = v_ff[:, 2] + e[:, 2]
        ez = np.where(e[:, 2] != 0, e[:, 2], 1.0)
        alpha_z = np.where((vz > up) & (e[:, 2] > 1e-9), np.maximum(0.0, (up - v_ff[:, 2]) / ez),
                           np.where((vz < -down) & (e[:, 2] < -1e-9), np.maximum(0.0, (-down - v_ff[:, 2]) / ez), 1.0))
        scale3 = np.column_stack([np.ones_like(alpha_z), np.ones_like(alpha_z), alpha_z])
        e = e * scale3
        a2 = (e * e).sum(axis=1)
        b = 2.0 * (v_ff * e).sum(axis=1)
        c0 = (v_ff * v_ff).sum(axis=1) - vmax ** 2
        over = (a2 > 1e-12) & (((v_ff + e) ** 2).sum(axis=1) > vmax ** 2)
        disc = b * b - 4 * a2 * c0
        root = (-b + np.sqrt(np.maximum(disc, 0.0))) / (2 * np.where(a2 > 0, a2, 1.0))
        alpha = np.where(over, np.where(disc >= 0, np.maximum(0.0, root), 0.0), 1.0)
        p_sp = p + alpha[:, None] * err * scale3
        acc = a_ref + self.drag[rows][:, None] * v_ff if self.acceleration else np.full((rows.shape[0], 3), np.nan)
        return v_ff, p_sp, acc
