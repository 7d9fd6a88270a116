"""4D trajectory followers (paper section 3.2): drone state in, velocity command out (ENU m/s). No I/O.

* ``carrot``      the paper's 4D carrot chaser: closest point, carrot one look-ahead further along
                  the dense curve, speed = path distance to the carrot / time left to the carrot's
                  scheduled time (max_speed when late), along the unit vector drone -> carrot.
* ``feedforward`` beyond the paper: the scheduled reference velocity plus corrections on the
                  along-track (schedule) and cross-track errors, all evaluated on the state
                  *predicted* one response lag ahead (a Smith-predictor-like compensation of the
                  PX4 velocity loop's dead time and lag, which otherwise makes any feedback late).
* ``constant``    the classical 3D follower (the paper's "without the 4D follower", Fig. 16):
                  a carrot chaser at a fixed cruise speed that ignores the times.

``lookahead`` (m) is the carrot distance for ``carrot``/``constant``; for ``feedforward`` it only
sizes the closest-point search window. All followers share the windowed monotone closest-point search of :class:`CurveTracker` and expose
``closest_index`` (dense index), ``s`` (arc length m), ``time_error`` (scheduled time of the closest
point minus now, s; negative = behind schedule) and ``space_error`` (m) of the last command.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from .generator import DEFAULT_SPACING, CurveTracker, ReferenceCurve, densify

FOLLOWERS = ("carrot", "feedforward", "constant")
DEFAULT_FOLLOWER = "feedforward"
DEFAULT_LOOKAHEAD = {"carrot": 1.5, "feedforward": 1.5, "constant": 1.5}  # m
PX4_Z_VEL_MAX_UP = 3.0  # m/s, PX4 default MPC_Z_VEL_MAX_UP
PX4_Z_VEL_MAX_DN = 1.5  # m/s, PX4 default MPC_Z_VEL_MAX_DN


@runtime_checkable
class Follower(Protocol):
    name: str
    curve: ReferenceCurve
    closest_index: int
    s: float
    time_error: float
    space_error: float

    def command(self, t: float, position: np.ndarray, velocity: np.ndarray) -> np.ndarray: ...

    def set_plan(self, waypoints: np.ndarray) -> None: ...


def cap_velocity(v: np.ndarray, max_speed: float, max_up: float, max_down: float) -> np.ndarray:
    """Scale ``v`` (ENU m/s) down, keeping its direction, to |v| <= max_speed and the climb/descent
    limits (PX4 would clip the vertical part alone and bend the path)."""
    scale = 1.0
    n = float(np.linalg.norm(v))
    if n > max_speed:
        scale = max_speed / n
    vz = v[2] * scale
    if vz > max_up:
        scale *= max_up / vz
    elif vz < -max_down:
        scale *= -max_down / vz
    return v * scale if scale < 1.0 else v


class _CurveFollower:
    """Shared state: the dense curve, the tracker, the speed caps, the telemetry."""

    name = "base"

    def __init__(self, waypoints: np.ndarray, max_speed: float, lookahead: float | None = None, *,
                 spacing: float = DEFAULT_SPACING, smooth: bool = False,
                 max_up: float = PX4_Z_VEL_MAX_UP, max_down: float = PX4_Z_VEL_MAX_DN,
                 hold_gain: float = 0.8):
        if max_speed <= 0:
            raise ValueError("max_speed must be positive")
        self.max_speed = float(max_speed)
        self.lookahead = float(DEFAULT_LOOKAHEAD[self.name] if lookahead is None else lookahead)
        if self.lookahead <= 0:
            raise ValueError("lookahead must be positive")
        self.spacing = spacing
        self.smooth = smooth
        self.max_up, self.max_down = float(max_up), float(max_down)
        self.hold_gain = float(hold_gain)  # 1/s, convergence onto the final waypoint
        self._last_position: np.ndarray | None = None
        self._last_time: float | None = None
        self._install(densify(waypoints, spacing, smooth), anchor_at=None)

    # ------------------------------------------------------------------ plan handling
    def _install(self, curve: ReferenceCurve, anchor_at: np.ndarray | None) -> None:
        self.curve = curve
        self.tracker = CurveTracker(curve, window=max(self.lookahead, 1.0))
        self._anchored = False
        self.closest_index = 0
        self.s = 0.0
        self.time_error = 0.0
        self.space_error = float("nan")
        if anchor_at is not None:
            self._anchor(anchor_at, self._last_time)

    def _anchor(self, p: np.ndarray, now: float | None) -> None:
        """Global search, restricted to the part of the curve scheduled within 15 s of now (so a
        plan that comes back near itself anchors on the right pass), all of it when that is empty."""
        c = self.curve
        if now is not None:
            s_lo = float(c.s_at_time(now - 15.0))
            s_hi = float(c.s_at_time(now + 15.0))
            self.tracker.anchor(p, s_lo, s_hi)
        else:
            self.tracker.anchor(p, 0.0, min(c.length, 3.0 * self.lookahead))
        self._anchored = True

    def set_plan(self, waypoints: np.ndarray) -> None:
        """Swap to a revised plan mid-flight: re-anchor on the new curve near the drone."""
        self._install(densify(waypoints, self.spacing, self.smooth), self._last_position)
        self._on_new_plan()

    def _on_new_plan(self) -> None:
        pass

    @property
    def schedule_offset(self) -> float:
        """Alias of ``time_error`` (s): scheduled time of the closest point minus now."""
        return self.time_error

    def _track(self, t: float, p: np.ndarray) -> float:
        if not self._anchored:
            self._anchor(p, t)
        s = self.tracker.update(p)
        self.s = s
        self.closest_index = self.tracker.piece
        self.space_error = self.tracker.distance
        self.time_error = self.curve.scheduled_time(s, t) - t
        self._last_position = p.copy()
        self._last_time = t
        return s

    def _cap(self, v: np.ndarray) -> np.ndarray:
        return cap_velocity(v, self.max_speed, self.max_up, self.max_down)

    def _toward(self, p: np.ndarray, target: np.ndarray, speed: float) -> np.ndarray:
        d = target - p
        n = float(np.linalg.norm(d))
        return d * (speed / n) if n > 1e-9 else np.zeros(3)


class CarrotFollower(_CurveFollower):
    """The paper's 4D carrot chaser (look-ahead L along the dense curve)."""

    name = "carrot"

    def command(self, t: float, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        p = np.asarray(position, dtype=float)
        c = self.curve
        s_c = self._track(t, p)
        s_k = min(s_c + self.lookahead, c.length)
        carrot = c.position_at_s(s_k)
        t_k = float(c.time_at_s(s_k))
        left = t_k - t
        at_end = s_k >= c.length - 1e-9
        path = s_k - s_c
        if at_end:  # carrot is the final waypoint: straight-line distance, then converge and hold
            path = max(path, float(np.linalg.norm(carrot - p)))
        speed = self.max_speed if left <= 1e-6 else min(path / left, self.max_speed)
        if at_end and left <= 1e-6:  # plan time is over: converge onto the final waypoint and hold
            speed = min(speed, self.hold_gain * float(np.linalg.norm(carrot - p)))
        return self._cap(self._toward(p, carrot, speed))


class ConstantSpeedFollower(_CurveFollower):
    """3D carrot chaser at a fixed cruise speed (m/s), ignoring the plan's times: the baseline.
    Default cruise: the plan's mean speed (total length / duration)."""

    name = "constant"

    def __init__(self, waypoints, max_speed, lookahead=None, *, cruise_speed: float | None = None, **kw):
        super().__init__(waypoints, max_speed, lookahead, **kw)
        self.cruise_speed = cruise_speed

    def command(self, t: float, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        p = np.asarray(position, dtype=float)
        c = self.curve
        s_c = self._track(t, p)
        cruise = self.cruise_speed
        if cruise is None:
            cruise = c.length / max(c.t_end - c.t0, 1e-9)
        s_k = min(s_c + self.lookahead, c.length)
        carrot = c.position_at_s(s_k)
        speed = min(cruise, self.max_speed)
        if s_k >= c.length - 1e-9:
            speed = min(speed, self.hold_gain * float(np.linalg.norm(carrot - p)))
        return self._cap(self._toward(p, carrot, speed))


class FeedforwardFollower(_CurveFollower):
    """Scheduled velocity + along/cross-track corrections on the lag-predicted state.

    PX4's velocity loop answers a command only after a dead time and a lag (together ``lead`` s,
    horizontal / vertical), so any feedback on the *measured* position is late by that much. Here
    the position is predicted ``lead`` ahead (p + v * lead) and everything is evaluated there, at
    time now + lead: the closest curve point q (arc length s_p), the scheduled arc length s_ref, the
    unit tangent T. Command = T * (v_sched(s_ref) + k_along * (s_ref - s_p)) + k_cross * (q - p_pred)
    + an integral of both errors (``k_int`` 1/s^2, clipped at ``int_limit`` m/s; it rejects PX4's
    drag creep, steady wind and the slow hover disturbance), capped at max_speed with anti-windup.
    Once the predicted position reaches the end of the curve: a P loop onto the final waypoint.
    The integral's time step is the time between calls (``1 / rate_hz`` for the first one).

    Across the track the prediction is shorter (``cross_lead`` s) so the cross gain can be higher.
    Gains tuned on the PX4-calibrated model (``utm4d.vehicle_model``, seeds 1-2, the straight,
    turn+climb and mixed-speed plans) and kept with k_along * lead and k_cross * cross_lead below 1,
    so that a vehicle faster than modelled (SIH_KDV 0.2, ``--vehicle ideal``) stays stable: the
    prediction feeds the measured velocity back with gain k * lead.
    """

    name = "feedforward"
    END_LEAK_TC = 1.0  # s, decay of the integral once holding on the final waypoint

    def __init__(self, waypoints, max_speed, lookahead=None, *, lead=(0.6, 0.3),
                 k_along: float = 1.4, k_cross: float = 1.8, k_int: float = 2.0, rate_hz: float = 20.0,
                 int_limit: float = 1.0, chord: float = 1.5, cross_lead: float | None = 0.4,
                 k_cross_z: float | None = 1.2, k_int_along: float | None = 1.0,
                 int_zone: float = 0.3, **kw):
        super().__init__(waypoints, max_speed, lookahead, **kw)
        self.lead = np.array([lead[0], lead[0], lead[1]], dtype=float)
        self.k_along = float(k_along)
        self.k_cross = float(k_cross)
        kz = self.k_cross if k_cross_z is None else float(k_cross_z)
        self._k_cross_vec = np.array([self.k_cross, self.k_cross, kz])  # 1/s, vertical apart
        self.k_int = float(k_int)  # 1/s^2, on the cross-track error
        self.k_int_along = self.k_int if k_int_along is None else float(k_int_along)  # on the along
        self.int_zone = float(int_zone)  # m, integrate only errors smaller than this (no transients)
        self.int_limit = float(int_limit)
        self.chord = float(chord)  # m
        self.cross_lead = float(lead[0] if cross_lead is None else cross_lead)  # s, horizontal
        self.rate_hz = float(rate_hz)
        self._integral = np.zeros(3)
        self.pred_tracker = CurveTracker(self.curve, window=max(self.lookahead, 1.0))
        self._pred_anchored = False

    def _on_new_plan(self) -> None:
        self.pred_tracker = CurveTracker(self.curve, window=max(self.lookahead, 1.0))
        self._pred_anchored = False

    def command(self, t: float, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        p = np.asarray(position, dtype=float)
        v = np.asarray(velocity, dtype=float)
        c = self.curve
        t_prev = self._last_time
        self._track(t, p)  # telemetry on the measured state
        dt = 1.0 / self.rate_hz if t_prev is None else min(max(t - t_prev, 0.0), 0.5)
        if self.cross_lead != self.lead[0]:  # shorter prediction across the track than along it
            tan_now = c.tangent_at_s(min(self.s, c.length - 1e-6))
            v_al = tan_now * float(v @ tan_now)
            v_cr = v - v_al
            lead_cr = np.array([self.cross_lead, self.cross_lead, self.lead[2]])
            p_pred = p + v_al * self.lead + v_cr * lead_cr
        else:
            p_pred = p + v * self.lead
        if not self._pred_anchored:
            self.pred_tracker.s = self.s
            self._pred_anchored = True
        s_p = self.pred_tracker.update(p_pred)
        t_pred = t + float(self.lead[0])
        s_ref = float(c.s_at_time(t_pred))
        q = c.position_at_s(s_p)
        end = s_p >= c.length - 1e-6
        if end:
            err = c.points[-1] - p_pred
            v_cmd = self.k_along * err  # k_along * lead < 1: stable on an instant vehicle too
            left = c.t_end - t
            if left > 1.0 / self.rate_hz:  # still time in the plan: arrive on time whatever the lag
                to_end = c.points[-1] - p
                d_now = float(np.linalg.norm(to_end))
                need = d_now / left
                if need > float(np.linalg.norm(v_cmd)) and d_now > 1e-6:
                    v_cmd = to_end * (need / d_now)
            # the integral compensated motion-dependent losses (drag creep); at rest it would only
            # offset the hold, and PX4's own velocity integrator takes care of a steady wind
            self._integral *= np.exp(-dt / self.END_LEAK_TC)
            err = np.zeros(3)
        else:
            # direction: the chord from q to the curve point ``chord`` m further on, so the command
            # starts turning before a corner (the vehicle needs ~1 s to change its velocity)
            ahead = c.position_at_s(min(s_p + self.chord, c.length))
            tangent = ahead - q
            tangent = tangent / max(float(np.linalg.norm(tangent)), 1e-9)
            speed_ref = c.speed_at_s(s_ref) if t_pred < c.t_end else 0.0
            e_along = s_ref - s_p  # m, positive = behind schedule
            e_cross = q - p_pred
            along = speed_ref + self.k_along * e_along
            v_cmd = tangent * along + self._k_cross_vec * e_cross
            e_al = float(np.clip(e_along, -self.int_zone, self.int_zone))
            n_cr = float(np.linalg.norm(e_cross))
            e_cr = e_cross * (min(1.0, self.int_zone / n_cr) if n_cr > 0 else 0.0)
            err = tangent * (e_al * self.k_int_along) + e_cr * self.k_int
        out = self._cap(v_cmd + self._integral)
        if np.linalg.norm(out) < self.max_speed * 0.99:  # anti-windup: no integration when capped
            self._integral = np.clip(self._integral + err * dt,
                                     -self.int_limit, self.int_limit)
        return out


_CLASSES = {"carrot": CarrotFollower, "feedforward": FeedforwardFollower, "constant": ConstantSpeedFollower}


def make_follower(name: str, waypoints: np.ndarray, max_speed: float, lookahead: float | None = None,
                  **kw) -> Follower:
    """A follower by name (one of :data:`FOLLOWERS`) for ``waypoints`` (n, 4) ENU m / s."""
    try:
        cls = _CLASSES[name]
    except KeyError:
        raise ValueError(f"unknown follower {name!r} (choose from {', '.join(FOLLOWERS)})") from None
    if cls is not FeedforwardFollower:
        kw.pop("rate_hz", None)
    return cls(np.asarray(waypoints, dtype=float), max_speed, lookahead, **kw)
