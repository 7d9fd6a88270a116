"""4D trajectory followers (paper section 3.2): drone state in, velocity command out (ENU m/s). No I/O.

* ``carrot``      the paper's 4D carrot chaser: closest point, carrot one look-ahead further along
                  the dense curve, speed = path distance to the carrot / time left to the carrot's
                  scheduled time (max_speed when late), along the unit vector drone -> carrot.
* ``feedforward`` beyond the paper: the scheduled reference velocity plus corrections on the
                  along-track (schedule) and cross-track errors, all evaluated on the state
                  *predicted* one response lag ahead (a Smith-predictor-like compensation of the
                  PX4 velocity loop's dead time and lag, which otherwise makes any feedback late).
* ``trajectory``  beyond the paper, the default (issue 12, designed on real PX4 SITL): sends PX4 the
                  plan itself, position + velocity + acceleration setpoints smoothed in time, so
                  that PX4's position loop closes on board, plus a fitted compensation of the EKF's
                  velocity-estimate drift, an integral of the measured error and a flying start
                  (it passes the first waypoint at t0 at the scheduled speed); see the class.
* ``predictive``  beyond the paper (the default until issue 12, tuned on the vehicle model; 2-3x
                  worse on real PX4 than there): a model-predictive follower. A small internal model
                  of PX4's closed-loop velocity response (first order + dead time, identified once
                  from ``vehicle_model.step_response``) predicts the state one dead time ahead from
                  the commands already sent, an input-disturbance observer on that model estimates
                  the velocity shortfall (drag creep, wind, turbulence), and a first-order-inverting
                  law tracks the schedule at the predicted time. A bank of models (PX4, instant) is
                  scored online on its one-step velocity predictions, so an instant vehicle
                  (``--vehicle ideal``) switches to gains designed for it instead of oscillating.
                  Its feedback part is bounded (0.5 m/s) except to catch up, which keeps PX4's
                  acceleration and jerk limits out of play (they caused a limit cycle on the
                  lightly damped low-drag variant, SIH_KDV 0.2).
* ``constant``    the classical 3D follower (the paper's "without the 4D follower", Fig. 16):
                  a carrot chaser at a fixed cruise speed that ignores the times.

``lookahead`` (m) is the carrot distance for ``carrot``/``constant``; for the others it only
sizes the closest-point search window. All followers share the windowed monotone closest-point search of :class:`CurveTracker` and expose
``closest_index`` (dense index), ``s`` (arc length m), ``time_error`` (scheduled time of the closest
point minus now, s; negative = behind schedule) and ``space_error`` (m) of the last command.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import bisect
import math
from dataclasses import dataclass

import numpy as np

from . import follower_batch as batch
from .generator import DEFAULT_SPACING, CurveTracker, ReferenceCurve, densify
from .options import parse_number_options

FOLLOWERS = ("carrot", "feedforward", "constant", "predictive", "trajectory")
DEFAULT_FOLLOWER = "trajectory"
DEFAULT_LOOKAHEAD = {"carrot": 1.5, "feedforward": 1.5, "constant": 1.5, "predictive": 1.5, "trajectory": 1.5}  # m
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


@dataclass(frozen=True)
class ResponseModel:
    """Closed-loop velocity response of the vehicle under offboard velocity control, per channel
    (horizontal, vertical): v' = (gain * u(t - dead_time) + bias - v) / tau, plus the feedback gains
    designed for it (``kp`` 1/s on the predicted position error, ``kd`` - on the predicted velocity
    error, ``bias_tc`` s time constant of the disturbance observer, ``obs_tau`` s the observer's own
    time constant (a faster one than ``tau`` divides the innovation less: more robust))."""

    name: str
    dead_time: tuple[float, float]  # s
    tau: tuple[float, float]  # s
    gain: tuple[float, float]  # -
    kp: tuple[float, float]  # 1/s
    kd: tuple[float, float]  # -
    bias_tc: float  # s
    obs_tau: tuple[float, float]  # s

    def axes(self, pair: tuple[float, float]) -> np.ndarray:
        """(horizontal, vertical) -> per ENU axis (3,)."""
        return np.array([pair[0], pair[0], pair[1]], dtype=float)


#: ``px4``: fitted to the default model's 1-4 m/s steps (``identify_response``: horizontal dead time
#: 0.36-0.45 s, fast gain 0.78-0.86, tau 0.38-0.49 s (1.5-2 s windows), then the drag creep, left to the observer;
#: the prediction uses the 4 m/s step's dead time, what a catch-up commands);
#: the control law uses a slower tau (0.7 s) than the fit, which is more robust on a vehicle faster
#: than modelled (SIH_KDV 0.2). Vertical: dead 0.28 s, tau 0.18 s, gain 0.95. Gains tuned on the
#: PX4-calibrated model (seeds 0-4, straight / turn+climb / mixed-speed plans) and checked on
#: SIH_KDV 0.2 and the instant vehicle; the model is never the exact simulator.
#: ``ideal``: the velocity follows the command at once (``--vehicle ideal``).
RESPONSE_MODELS = (
    ResponseModel("px4", dead_time=(0.45, 0.28), tau=(0.7, 0.18), gain=(0.8, 0.95), kp=(5.0, 2.0),
                  kd=(0.0, 0.0), bias_tc=0.1, obs_tau=(0.4, 0.18)),
    ResponseModel("ideal", dead_time=(0.0, 0.0), tau=(1e-3, 1e-3), gain=(1.0, 1.0), kp=(1.5, 1.5),
                  kd=(0.0, 0.0), bias_tc=0.5, obs_tau=(1e-3, 1e-3)),
)


def identify_response(t: np.ndarray, v: np.ndarray, amplitude: float, t_max: float = 2.0
                      ) -> tuple[float, float, float]:
    """Least-squares first-order-plus-dead-time fit of a velocity step response (t s, v m/s, step
    ``amplitude`` m/s) over ``t <= t_max``: returns (dead_time s, tau s, gain). Grid search over
    dead time (10 ms) and tau (10 ms), the gain solved in closed form."""
    t = np.asarray(t, float)
    y = np.asarray(v, float) / amplitude
    m = t <= t_max
    t, y = t[m], y[m]
    best = (math.inf, 0.0, 0.0, 0.0)
    taus = np.arange(0.05, 2.0, 0.01)
    for th in np.arange(0.0, 0.8, 0.01):
        x = np.where(t[None, :] > th, 1.0 - np.exp(-(t[None, :] - th) / taus[:, None]), 0.0)
        xx = np.einsum("ij,ij->i", x, x)
        g = np.where(xx > 0, x @ y / np.maximum(xx, 1e-12), 0.0)
        err = np.sum((g[:, None] * x - y[None, :]) ** 2, axis=1)
        k = int(np.argmin(err))
        if err[k] < best[0]:
            best = (float(err[k]), float(th), float(taus[k]), float(g[k]))
    return best[1], best[2], best[3]


def _bounded(v: np.ndarray, limit: float) -> np.ndarray:
    """``v`` scaled down to norm <= limit (direction kept)."""
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v


DEFAULT_OVERDRIVE = 0.25  # -, predictive follower's largest setpoint excess over max_speed (fraction)
END_BRAKING = 0.5  # m/s^2, predictive follower's approach to the final waypoint after the plan's end


class PredictiveFollower(_CurveFollower):
    """Model-predictive 4D follower: Smith-like prediction over the dead time with the commands
    already sent, a disturbance observer, and a first-order-inverting tracking law.

    Every call (plan clock ``t`` s, measured ENU position m and velocity m/s):

    1. observer: for every model of ``models``, the one-step velocity prediction from the last call
       (with the command in effect then, i.e. sent one dead time earlier) is compared with the
       measured velocity; the innovation, divided by the step's model response, updates that
       model's velocity bias (time constant ``bias_tc``; it absorbs PX4's drag creep, wind and the
       turbulence) and its score (squared innovation, smoothed over ``score_tc`` s);
    2. model choice (``adapt``): the model with the lowest score, when below ``switch_ratio`` x the
       active one's;
    3. prediction: from the measured state, the active model is run over its horizontal dead time
       H with the commands still in the pipeline -> predicted position p_H and velocity v_H;
    4. law, at time t + H on the curve (closest point q of p_H, tangent T along the chord to
       ``chord`` m further): u_ff = T * scheduled speed at t + H + tau (first-order inversion: the
       velocity a lag tau later), e = T * (s_ref - s_H) + (q - p_H),
       u = (u_ff + kp * e + kd * (T * v_ref - v_H) - bias) / gain, capped at max_speed (direction
       kept). Past the end (or t + H past the plan's end): onto the final waypoint and hold, at no
       less than the speed that still arrives there on time while the plan lasts.

    Robustness: the feedback part (kp, kd terms) is bounded to ``max_correction`` m/s unless the
    drone is more than ``catch_up`` m behind schedule (large swings meet PX4's acceleration and
    jerk limits, lag the model lacks: a limit cycle on the lightly damped SIH_KDV 0.2 vehicle); the
    observer adapts the bias only near a steady state (weight 1 / (1 + (|g u - v| / bias_gate)^2));
    over max_speed the along-track part is shortened first (``cross_first``), so a drone catching
    up at full speed still corrects sideways. Speed: the drone flies at most max_speed; while it
    is slower and the command saturated, the setpoint may exceed max_speed by ``overdrive`` (25 %)
    to cancel PX4's drag creep (:meth:`_speed_limit`), which halves the catch-up from rest.
    """

    name = "predictive"
    CROSS_SHARE = 0.5  # -, largest share of max_speed the cross-track part may take at the cap
    # s between calls beyond which the vehicle is taken not to have followed the commands (a link
    # loss: PX4 holds position after COM_OF_LOSS_T; a stalled loop): the observer restarts
    OBSERVER_GAP = 0.5

    def __init__(self, waypoints, max_speed, lookahead=None, *, models=RESPONSE_MODELS,
                 adapt: bool = True, score_tc: float = 2.0, switch_ratio: float = 0.5,
                 bias_limit: float = 1.5, bias_gate: float = 0.5, max_correction: float = 0.6,
                 catch_up: float = 1.0, cross_first: bool = True, chord: float = 1.5,
                 rate_hz: float = 20.0, overdrive: float = DEFAULT_OVERDRIVE, overdrive_kp: float = 1.0,
                 **kw):
        super().__init__(waypoints, max_speed, lookahead, **kw)
        self.overdrive = float(overdrive)  # -, largest setpoint excess as a fraction of max_speed
        self.overdrive_kp = float(overdrive_kp)  # -, setpoint excess per m/s of speed shortfall
        if not models:
            raise ValueError("at least one response model")
        self.models = tuple(models)
        self.adapt = bool(adapt)
        self.score_tc = float(score_tc)  # s
        self.switch_ratio = float(switch_ratio)
        self.bias_limit = float(bias_limit)  # m/s per axis
        self.max_correction = float(max_correction)  # m/s, bound of the feedback part (0: none)
        self.catch_up = float(catch_up)  # m behind schedule beyond which the bound is lifted
        self.cross_first = bool(cross_first)  # speed cap shortens the along-track part first
        self.bias_gate = float(bias_gate)  # m/s, |command - velocity| that halves the bias adaptation
        self.chord = float(chord)  # m
        self.rate_hz = float(rate_hz)  # Hz, only for the very first call
        self._state = [dict(theta=m.axes(m.dead_time), tau=m.axes(m.tau), gain=m.axes(m.gain),
                            kp=m.axes(m.kp), kd=m.axes(m.kd), obs_tau=m.axes(m.obs_tau),
                            tc=float(m.bias_tc), bias=np.zeros(3), score=0.0) for m in self.models]
        self.active = 0
        self._sent_t: list[float] = []  # plan clock s of every command sent (recent ones)
        self._sent_u: list[np.ndarray] = []  # the commands, ENU m/s
        self._prev: tuple[float, np.ndarray] | None = None
        self._observe_from = -math.inf  # plan clock s before which the observer only watches
        self.predicted_position = np.full(3, np.nan)  # ENU m, telemetry: p_H of the last call
        self.pred_tracker = CurveTracker(self.curve, window=max(self.lookahead, 1.0))
        self._pred_anchored = False

    @property
    def model(self) -> str:
        """Name of the response model in use."""
        return self.models[self.active].name

    @property
    def bias(self) -> np.ndarray:
        """The active model's velocity-bias estimate (ENU m/s)."""
        return self._state[self.active]["bias"].copy()

    def _on_new_plan(self) -> None:
        self.pred_tracker = CurveTracker(self.curve, window=max(self.lookahead, 1.0))
        self._pred_anchored = False

    def _cap_cross_first(self, u: np.ndarray, tangent: np.ndarray, limit: float) -> np.ndarray:
        """Over ``limit`` (m/s): keep the cross-track part, shorten the along-track part (a drone
        catching up at full speed still corrects sideways; a plain rescale would not). The cross
        part takes at most CROSS_SHARE of the limit, so the drone always keeps moving along."""
        n = float(np.linalg.norm(u))
        if n <= limit:
            return u
        along = float(u @ tangent)
        cross = _bounded(u - tangent * along, self.CROSS_SHARE * limit)
        nc = float(np.linalg.norm(cross))
        return cross + tangent * math.copysign(math.sqrt(limit ** 2 - nc * nc), along)

    def _speed_limit(self, u: np.ndarray, v: np.ndarray) -> float:
        """Speed limit (m/s) of the velocity *setpoint* for this call.

        PX4's velocity loop under drag reaches a commanded speed only slowly (its integrator creeps:
        1.6-1.8 m/s after 5 s of a 2 m/s setpoint on SITL), so a drone catching up at a setpoint
        capped at max_speed flies at 3.3-3.5 of 4 m/s for seconds. max_speed bounds how fast the
        drone flies, so the setpoint may exceed it by an overdrive of at most ``overdrive`` x
        max_speed, ``overdrive_kp`` x the measured speed's shortfall from max_speed, while the
        command is saturated; as the drone's speed reaches max_speed it returns to max_speed (the
        flown speed stays within max_speed: tests/test_follower.py). ``overdrive`` 0: the plain cap."""
        if self.overdrive <= 0 or float(np.linalg.norm(u)) <= self.max_speed:
            return self.max_speed
        gap = self.max_speed - float(np.linalg.norm(v))  # m/s, > 0 = slower than max_speed
        return self.max_speed + float(np.clip(self.overdrive_kp * gap, 0.0, self.overdrive * self.max_speed))

    def _sent_at(self, tq: np.ndarray) -> np.ndarray:
        """Per axis, the command sent at or before time tq[axis] (zero before the first)."""
        out = np.zeros(3)
        for i in range(3):
            k = bisect.bisect_right(self._sent_t, float(tq[i]) + 1e-9) - 1
            if k >= 0:
                out[i] = self._sent_u[k][i]
        return out

    def _observe(self, t: float, v: np.ndarray) -> float:
        """Step 1 and 2; returns the time since the last call (s)."""
        if self._prev is None:
            return 1.0 / self.rate_hz
        t0, v0 = self._prev
        dt = t - t0
        if dt <= 1e-6:
            return 1.0 / self.rate_hz
        if dt > self.OBSERVER_GAP:
            # a gap (link loss): what the vehicle did meanwhile says nothing of its response to our
            # commands, and read as a bias it would saturate the estimate (1.5 m/s against the
            # drone's catch-up). Keep the bias and scores, forget the commands in the pipeline (the
            # vehicle was holding), and adapt again once a dead time of new commands is in effect.
            self._sent_t.clear()
            self._sent_u.clear()
            theta_max = max(float(np.max(m["theta"])) for m in self._state)
            self._observe_from = t + theta_max + 1.0 / self.rate_hz
            return 1.0 / self.rate_hz
        if t < self._observe_from:
            return dt
        lam = math.exp(-dt / self.score_tc)
        for m in self._state:
            a = 1.0 - np.exp(-dt / m["obs_tau"])
            u_eff = self._sent_at(t0 - m["theta"])
            inn = v - (v0 + (m["gain"] * u_eff + m["bias"] - v0) * a)
            m["score"] = lam * m["score"] + (1.0 - lam) * float(inn @ inn)
            # adapt on what the model cannot explain near a steady state only: in a large
            # transient (effective command far from the velocity) a faster or slower vehicle than
            # modelled would show up as a bias and wind it up
            w = 1.0 / (1.0 + ((u_eff * m["gain"] - v0) / self.bias_gate) ** 2) if self.bias_gate > 0 else 1.0
            m["bias"] = np.clip(m["bias"] + w * inn / a * (1.0 - math.exp(-dt / m["tc"])),
                                -self.bias_limit, self.bias_limit)
        if self.adapt:
            best = min(range(len(self._state)), key=lambda i: self._state[i]["score"])
            if best != self.active and self._state[best]["score"] < self.switch_ratio * self._state[self.active]["score"]:
                self.active = best
        return dt  # <= OBSERVER_GAP

    def command(self, t: float, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        p = np.asarray(position, dtype=float)
        v = np.asarray(velocity, dtype=float)
        c = self.curve
        self._track(t, p)  # telemetry on the measured state
        dt = self._observe(t, v)
        self._prev = (t, v.copy())
        m = self._state[self.active]
        theta, tau, gain = m["theta"], m["tau"], m["gain"]
        # 3. prediction over the horizontal dead time with the commands still in the pipeline
        horizon = float(theta[0])
        n = int(round(horizon / dt))
        p_h, v_h = p.copy(), v.copy()
        if n > 0:
            h = horizon / n
            a = 1.0 - np.exp(-h / tau)
            last = self._sent_u[-1] if self._sent_u else np.zeros(3)
            for k in range(n):
                tk = t + k * h
                # past commands where known; the vertical channel's shorter dead time reaches the
                # command about to be sent: the last one stands in for it
                u_eff = np.where(tk - theta < t - 1e-9, self._sent_at(tk - theta), last)
                v_next = v_h + (gain * u_eff + m["bias"] - v_h) * a
                p_h = p_h + 0.5 * (v_h + v_next) * h
                v_h = v_next
        self.predicted_position = p_h
        if not self._pred_anchored:
            self.pred_tracker.s = self.s
            self._pred_anchored = True
        s_h = self.pred_tracker.update(p_h)
        t_h = t + horizon
        # 4. tracking law at the predicted time
        if s_h >= c.length - 1e-6 or t_h >= c.t_end:
            v_ref = np.zeros(3)
            u_ff = np.zeros(3)
            err = c.points[-1] - p_h
            e_along = 0.0
            tangent = None
        else:
            q = c.position_at_s(s_h)
            ahead = c.position_at_s(min(s_h + self.chord, c.length))
            tangent = ahead - q
            tangent = tangent / max(float(np.linalg.norm(tangent)), 1e-9)
            s_ref = float(c.s_at_time(t_h))
            v_ref = tangent * c.speed_at_s(s_ref)
            # the final stop is not anticipated (that would arrive late): up to the plan's end the
            # scheduled speed, then the end law below
            t_lead = min(t_h + float(tau[0]), c.t_end - 1e-6)
            u_ff = tangent * c.speed_at_s(float(c.s_at_time(t_lead)))
            e_along = s_ref - s_h
            err = tangent * e_along + (q - p_h)
        fb = m["kp"] * err + m["kd"] * (v_ref - v_h)
        if tangent is None:
            # past the plan's end: converge onto the final waypoint and hold there. A braking
            # profile (speed sqrt(2 a d), at most kp d) on the predicted position: a drone still
            # far away (it was held up, e.g. by a link loss) comes in at up to max_speed instead of
            # crawling at the bounded correction, and slows down smoothly without overshoot.
            d_end = float(np.linalg.norm(err))
            speed = min(float(m["kp"][0]) * d_end, math.sqrt(2.0 * END_BRAKING * d_end))
            fb = err * (speed / d_end) if d_end > 1e-9 else np.zeros(3)
        elif self.max_correction > 0:
            # bounded correction: big swings meet PX4's acceleration and jerk limits, which add
            # lag the model does not have (a limit cycle on a lightly damped, low-drag vehicle);
            # the along-track part is unbounded only to catch up, more than ``catch_up`` m behind
            if tangent is not None and e_along > self.catch_up:
                fb_al = tangent * float(fb @ tangent)
                fb = fb_al + _bounded(fb - fb_al, self.max_correction)
            else:
                fb = _bounded(fb, self.max_correction)
        u = (u_ff + fb - m["bias"]) / gain
        at_end = s_h >= c.length - 1e-6 or t_h >= c.t_end
        left = c.t_end - t
        if at_end and left > dt:  # plan time left: at least the speed that arrives on time
            to_end = c.points[-1] - p
            d_now = float(np.linalg.norm(to_end))
            need = d_now / left
            if d_now > 1e-6 and need > float(np.linalg.norm(u)):
                u = to_end * (need / d_now)
        limit = self._speed_limit(u, v)
        if tangent is not None and self.cross_first:
            u = self._cap_cross_first(u, tangent, limit)
        out = cap_velocity(u, limit, self.max_up, self.max_down)
        self._sent_t.append(t)
        self._sent_u.append(out.copy())
        if len(self._sent_t) > 400:  # keep the last seconds (a dead time is < 1 s)
            del self._sent_t[:200], self._sent_u[:200]
        return out


class TrajectoryFollower(_CurveFollower):
    """4D trajectory setpoints: the plan's scheduled position, velocity and acceleration, smoothed
    in time, sent to PX4 together so that PX4's own position loop closes the loop on board.

    Why (measured on real PX4 SITL): PX4's velocity loop tracks the EKF's velocity estimate, which
    drifts from its position estimate's rate by 0.15-0.34 m/s for seconds, so a velocity follower
    closing its loop over the link drifts 0.13-0.45 m off the plan. Every call (plan clock ``t``
    s, the measured ENU position m and velocity m/s) sends, for time t + ``lead`` (the link's
    latency plus half a period: the age of a setpoint PX4 holds between calls):

    * position setpoint: the plan's scheduled position averaged over a ``window`` s time window
      (identical to the plan on a constant-speed leg, a corner of bounded acceleration at a
      waypoint), moved by ``k_pos`` x the measured error (one more position gain over PX4's
      MPC_XY_P) and by an integral of the measured error against the plan *now* (``k_int`` 1/s,
      only errors under ``int_zone`` m, bounded ``int_limit`` m): PX4's P-only loop on its drifting
      estimate otherwise settles off the setpoint;
    * velocity feed-forward: the exact derivative of that average, plus the velocity estimate's
      drift d = v - dp/dt fitted over the last ``drift_window`` s (0.5 s: on real PX4's logs the
      fit's error against the drift is then about 0.6x a 2 s fit's, which lags the drift by 1 s;
      ``sitl/drift_fit.py``). The fit runs in corners too: ``drift_gate`` m/s^2 pauses it while
      the reference accelerates more than that, off by default (pausing made the fit's error in
      corners 1.6-1.8x larger);
    * acceleration feed-forward: the average's derivative plus ``drag`` (1/s) x the velocity
      feed-forward (PX4's velocity integrator otherwise creeps to the drag over seconds; 1/s is
      SIH_KDV / SIH_MASS of PX4's SIH quadrotor, another airframe needs its own).

    PX4 turns that into a velocity setpoint v_ff + MPC_XY_P (p_sp - p). To keep the *flown* speed
    within max_speed, the position part is shortened (``pos_gain`` = PX4's MPC_XY_P / MPC_Z_P) so
    that the velocity PX4 will demand, estimated at the measured position, stays within max_speed
    and the climb / descent limits; the feed-forward itself never exceeds them (no overdrive).

    Flying start (``start_acc`` m/s^2 > 0): before t0 the follower backs off along the first leg
    (at BACK_OFF_SPEED), waits START_WAIT s and runs up so as to pass the first waypoint at t0 at
    the scheduled speed (``prestart`` s before t0 in all; ``utm4d fly`` and ``tracking.simulate``
    run it from then on). A revision before the start keeps it, onto the revised plan.
    """

    name = "trajectory"
    PRESTART_HOLD = batch.PRESTART_HOLD  # s it holds the first waypoint itself before t0 without a flying start
    BACK_OFF_SPEED = batch.BACK_OFF_SPEED  # m/s, the flying start's move back along the first segment
    START_WAIT = batch.START_WAIT  # s held at the back-off point before the run-up

    def __init__(self, waypoints, max_speed, lookahead=None, *, lead: float = 0.1, window: float = 1.2,
                 drag: float = 1.0, k_int: float = 0.3, int_limit: float = 1.5,
                 pos_gain: tuple[float, float] = (0.95, 1.0), acceleration: bool = True,
                 rate_hz: float = 20.0, samples: int = 9, k_pos: float = 1.0, int_zone: float = 0.5,
                 drift_window: float = 0.5, drift_limit: float = 0.5, drift_gate: float = math.inf,
                 start_acc: float = 1.5, **kw):
        super().__init__(waypoints, max_speed, lookahead, **kw)
        # the law itself: the batch core with this one drone (utm4d simulate flies thousands)
        self.core = batch.TrajectoryBatch(
            [self.curve.waypoints], self.max_speed, smooth=self.smooth, spacing=self.spacing, max_up=self.max_up, max_down=self.max_down, lead=lead, window=window,
            drag=drag, k_int=k_int, int_limit=int_limit, pos_gain=pos_gain, acceleration=acceleration,
            rate_hz=rate_hz, samples=samples, k_pos=k_pos, int_zone=int_zone, drift_window=drift_window,
            drift_limit=drift_limit, drift_gate=drift_gate, start_acc=start_acc)
        self.drag = float(self.core.drag[0])
        for name in ("lead", "window", "k_pos", "k_int", "int_limit", "int_zone", "drift_window",
                     "drift_limit", "drift_gate", "start_acc", "pos_gain", "acceleration", "rate_hz"):
            setattr(self, name, getattr(self.core, name))
        self.position_setpoint: np.ndarray | None = None  # ENU m of the last call
        self.acceleration_setpoint: np.ndarray | None = None  # ENU m/s^2 of the last call

    @property
    def _drift(self) -> np.ndarray:
        """m/s, the last estimate of the velocity estimate's drift (ENU)."""
        return self.core.drift[0]

    @property
    def prestart(self) -> float:
        """s before t0 that the follower flies itself (``utm4d fly`` and ``tracking.simulate`` run it
        from t0 - prestart on): a short hold, or the flying start's back-off, wait and run-up."""
        return float(self.core.prestart[0])

    def reference(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Smoothed position (ENU m), velocity (m/s), acceleration (m/s^2) to track at time t (s)."""
        p, v, a = self.core.reference(t)
        return p[0], v[0], a[0]

    def _on_new_plan(self) -> None:
        if hasattr(self, "core"):
            self.core.set_plans({0: self.curve.waypoints})

    def command(self, t: float, position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        p = np.asarray(position, dtype=float)
        self._track(t, p)
        v_ff, p_sp, acc = self.core.command(t, p, np.asarray(velocity, dtype=float))
        self.position_setpoint = p_sp[0]
        self.acceleration_setpoint = acc[0] if self.acceleration else None
        return v_ff[0]


_CLASSES = {"carrot": CarrotFollower, "feedforward": FeedforwardFollower, "constant": ConstantSpeedFollower,
            "predictive": PredictiveFollower, "trajectory": TrajectoryFollower}
_TAKES_RATE = (FeedforwardFollower, PredictiveFollower, TrajectoryFollower)


def parse_follower_options(name: str, items: list[str] | None) -> dict[str, float]:
    """``NAME=VALUE`` texts (``--follower-option``) as keyword arguments of follower ``name``: its
    numeric options only (e.g. ``drag=0.5`` for another airframe), ValueError naming the text."""
    import inspect

    cls = _CLASSES.get(name)
    if cls is None:
        raise ValueError(f"unknown follower {name!r} (choose from {', '.join(FOLLOWERS)})")
    known = {k for c in (cls, _CurveFollower) for k, p in inspect.signature(c.__init__).parameters.items()
             if p.kind is p.KEYWORD_ONLY and type(p.default) in (int, float)} - {"rate_hz", "spacing"}
    opts = ", ".join(sorted(known))
    return parse_number_options("--follower-option", items,
                                lambda key: None if key in known else f"{name} has no option {key!r} (options: {opts})")


def make_follower(name: str, waypoints: np.ndarray, max_speed: float, lookahead: float | None = None,
                  **kw) -> Follower:
    """A follower by name (one of :data:`FOLLOWERS`) for ``waypoints`` (n, 4) ENU m / s."""
    try:
        cls = _CLASSES[name]
    except KeyError:
        raise ValueError(f"unknown follower {name!r} (choose from {', '.join(FOLLOWERS)})") from None
    if not issubclass(cls, _TAKES_RATE):
        kw.pop("rate_hz", None)
    return cls(np.asarray(waypoints, dtype=float), max_speed, lookahead, **kw)
