"""PX4-like multicopter under offboard velocity control (ENU metres, seconds).

Shared by the offline tracker (``utm4d track``) and the mocked MAVLink PX4 (``utm4d sim``).
Structure, each stage named after what PX4 / its SIH simulator does:

    setpoint --dead time--> position P loop (MPC_XY_P, MPC_Z_P) --speed limits--> velocity PID
    (MPC_*_VEL_P/I/D_ACC) --acc/jerk limits--> attitude / thrust first-order lag --> rigid body with
    linear drag (SIH_KDV / SIH_MASS) against the air (mean wind + gusts) + slow hover drift --> ground.

Calibrated to a real PX4 SITL (SIH quad, default parameters) flown from MAVSDK with offboard
velocity-NED steps; see :func:`step_metrics` and ``tests/test_vehicle_model.py``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace

import numpy as np

G = 9.80665  # m/s^2


@dataclass
class PX4Params:
    """PX4 parameters (named and defaulted as in PX4) plus documented model-only terms."""

    # --- PX4 multicopter position control (mc_pos_control), PX4 defaults ---
    MPC_XY_VEL_MAX: float = 12.0  # m/s, horizontal speed limit
    MPC_Z_VEL_MAX_UP: float = 3.0  # m/s, climb speed limit
    MPC_Z_VEL_MAX_DN: float = 1.5  # m/s, descent speed limit
    MPC_ACC_HOR_MAX: float = 5.0  # m/s^2, horizontal acceleration limit
    MPC_ACC_UP_MAX: float = 4.0  # m/s^2, upward acceleration limit
    MPC_ACC_DOWN_MAX: float = 3.0  # m/s^2, downward acceleration limit
    MPC_JERK_MAX: float = 8.0  # m/s^3, jerk limit on the acceleration setpoint
    MPC_XY_P: float = 0.95  # 1/s, horizontal position gain
    MPC_Z_P: float = 1.0  # 1/s, vertical position gain
    MPC_XY_VEL_P_ACC: float = 1.8  # 1/s, horizontal velocity P
    MPC_XY_VEL_I_ACC: float = 0.4  # 1/s^2, horizontal velocity I
    MPC_XY_VEL_D_ACC: float = 0.2  # -, horizontal velocity D
    MPC_Z_VEL_P_ACC: float = 4.0  # 1/s, vertical velocity P
    MPC_Z_VEL_I_ACC: float = 2.0  # 1/s^2, vertical velocity I
    MPC_Z_VEL_D_ACC: float = 0.0  # -, vertical velocity D
    MPC_TILTMAX_AIR: float = 45.0  # deg, tilt limit (caps horizontal acceleration at g*tan)
    MPC_LAND_SPEED: float = 0.7  # m/s, descent speed when landing
    MPC_TKO_SPEED: float = 1.5  # m/s, climb speed when taking off
    MIS_TAKEOFF_ALT: float = 2.5  # m, takeoff altitude
    COM_OF_LOSS_T: float = 1.0  # s, offboard setpoint loss timeout (used by the mock)
    # --- PX4 SIH simulator ---
    SIH_KDV: float = 1.0  # N/(m/s), linear translational drag
    SIH_MASS: float = 1.0  # kg
    # --- model-only terms (not PX4 parameters) ---
    DEAD_TIME_XY: float = 0.25  # s, command-to-response transport delay, horizontal
    DEAD_TIME_Z: float = 0.12  # s, command-to-response transport delay, vertical
    ATT_TAU_XY: float = 0.12  # s, attitude (tilt) first-order lag: acc setpoint -> achieved acc
    THR_TAU_Z: float = 0.05  # s, thrust first-order lag, vertical
    EST_DELAY: float = 0.0  # s, in-loop latency of the velocity estimate the controller sees
    DRIFT_ACC_XY: float = 0.3  # m/s^2, std of the slow random hover disturbance, horizontal
    DRIFT_ACC_Z: float = 0.2  # m/s^2, same, vertical
    DRIFT_TC: float = 4.0  # s, correlation time of the hover disturbance
    GUST_INTENSITY: float = 0.3  # -, gust std as a fraction of the mean wind speed
    GUST_TC: float = 2.0  # s, gust correlation time
    GNSS_TC: float = 1.0  # s, correlation time of the (EKF-smoothed) GNSS position error
    GNSS_VEL_RATIO: float = 0.2  # 1/s, velocity-noise std per metre of position-noise std


def _ou_step(state: np.ndarray, std: float | np.ndarray, tc: float, dt: float,
             rng: np.random.Generator) -> np.ndarray:
    """Exact Ornstein-Uhlenbeck update with stationary std ``std`` and correlation time ``tc`` (s)."""
    a = np.exp(-dt / tc)
    return a * state + np.sqrt(1.0 - a * a) * std * rng.standard_normal(state.shape)


class VehicleModel:
    """Multicopter under PX4 offboard velocity control, ENU frame (x east, y north, z up), metres."""

    MAX_SUBSTEP = 0.005  # s, internal integration step (step() subdivides longer dt)

    def __init__(self, params: PX4Params | None = None, *, position=(0.0, 0.0, 0.0),
                 wind_mps: float = 0.0, noise_m: float = 0.0, seed: int | None = None,
                 ideal: bool = False, wind_dir_deg: float | None = None):
        """``wind_mps``: mean horizontal wind speed (m/s), blowing *towards* ``wind_dir_deg``
        (ENU heading, 0 = east, 90 = north; drawn from the seed when None), with gusts.
        ``noise_m``: std of the GNSS position error (m) in :meth:`measured_position`."""
        self.params = params or PX4Params()
        self.ideal = ideal
        self.noise_m = float(noise_m)
        self.rng = np.random.default_rng(seed)
        self.position = np.array(position, dtype=float).reshape(3)
        self.position[2] = max(self.position[2], 0.0)
        self.velocity = np.zeros(3)
        self.time = 0.0
        self.on_ground = self.position[2] <= 0.0
        self._acc = np.zeros(3)  # achieved acceleration from thrust/tilt (excl. drag), m/s^2
        self._acc_sp = np.zeros(3)  # jerk-limited acceleration setpoint, m/s^2
        self._vel_int = np.zeros(3)  # velocity-PID integrator, m/s^2
        self._vdot = np.zeros(3)  # last velocity derivative, m/s^2 (for the D term)
        self._vhist: deque = deque([(-np.inf, np.zeros(3), np.zeros(3))])  # (t, v, vdot) for EST_DELAY
        self._drift = np.zeros(3)  # hover disturbance acceleration, m/s^2
        self._gust = np.zeros(3)  # gust wind, m/s
        self._gnss = np.zeros(3)  # GNSS position error, m
        self._gnss_v = np.zeros(3)  # GNSS velocity error, m/s
        direction = (np.deg2rad(wind_dir_deg) if wind_dir_deg is not None
                     else self.rng.uniform(0.0, 2.0 * np.pi))
        self.wind_mean = float(wind_mps) * np.array([np.cos(direction), np.sin(direction), 0.0])
        self._wind_std = self.params.GUST_INTENSITY * abs(float(wind_mps)) * np.array([1.0, 1.0, 0.3])
        # dead-time buffer of (time, velocity_sp | None, position_sp | None)
        self._hold = self.position.copy()
        self._cmds: deque = deque([(-np.inf, None, self._hold.copy())])

    # ---------------------------------------------------------------- public API
    @property
    def wind(self) -> np.ndarray:
        """Current air velocity (mean + gusts), ENU m/s."""
        return self.wind_mean + self._gust

    def measured_position(self) -> np.ndarray:
        """Position as GNSS/EKF reports it: true + correlated error of std ``noise_m``, ENU m."""
        return self.position + self._gnss

    def measured_velocity(self) -> np.ndarray:
        """Velocity as the EKF reports it, ENU m/s."""
        return self.velocity + self._gnss_v

    def step(self, dt: float, velocity_sp: np.ndarray | None = None,
             position_sp: np.ndarray | None = None) -> None:
        """Advance by dt seconds under a velocity setpoint (ENU m/s) or a position setpoint (ENU m)
        (position hold / takeoff / land use position_sp; None for both = hold current position).
        Both given = position setpoint with velocity feed-forward, as PX4 does."""
        if dt <= 0:
            return
        self._command(velocity_sp, position_sp)
        n = max(1, int(np.ceil(dt / self.MAX_SUBSTEP - 1e-9)))
        h = dt / n
        for _ in range(n):
            self._substep(h)

    def advance(self, duration: float, velocity_sp=None, position_sp=None, dt: float = 0.005) -> None:
        """Fixed internal steps (integration faster than real time)."""
        n = int(round(duration / dt))
        for _ in range(n):
            self.step(dt, velocity_sp, position_sp)

    # ---------------------------------------------------------------- internals
    def _command(self, velocity_sp, position_sp) -> None:
        v = None if velocity_sp is None else np.asarray(velocity_sp, dtype=float).reshape(3)
        p = None if position_sp is None else np.asarray(position_sp, dtype=float).reshape(3)
        if v is None and p is None:  # hold: latch the position where the hold began
            last = self._cmds[-1]
            if not (last[1] is None and last[2] is not None and np.array_equal(last[2], self._hold)):
                self._hold = self.position.copy()
            p = self._hold
        last = self._cmds[-1]
        if _same(last[1], v) and _same(last[2], p):
            return
        self._cmds.append((self.time, v, None if p is None else p.copy()))

    def _delayed(self) -> tuple[tuple, tuple]:
        """The commands in effect now for the horizontal and vertical channels (after dead time)."""
        par = self.params
        d_max = max(par.DEAD_TIME_XY, par.DEAD_TIME_Z) if not self.ideal else 0.0
        while len(self._cmds) > 1 and self._cmds[1][0] <= self.time - d_max:
            self._cmds.popleft()
        if self.ideal:
            return self._cmds[-1], self._cmds[-1]
        out = []
        for d in (par.DEAD_TIME_XY, par.DEAD_TIME_Z):
            cmd = self._cmds[0]
            for c in self._cmds:
                if c[0] <= self.time - d:
                    cmd = c
                else:
                    break
            out.append(cmd)
        return out[0], out[1]

    def _velocity_setpoint(self, cmd_xy, cmd_z) -> np.ndarray:
        """Position P loop + feed-forward, then PX4's speed limits, ENU m/s."""
        par = self.params
        vsp = np.zeros(3)
        for cmd, sl in ((cmd_xy, slice(0, 2)), (cmd_z, slice(2, 3))):
            v, p = cmd[1], cmd[2]
            k = par.MPC_XY_P if sl.start == 0 else par.MPC_Z_P
            if v is not None:
                vsp[sl] = v[sl]
            if p is not None:
                vsp[sl] += k * (p[sl] - self.position[sl])
        vxy = np.hypot(vsp[0], vsp[1])
        if vxy > par.MPC_XY_VEL_MAX:
            vsp[:2] *= par.MPC_XY_VEL_MAX / vxy
        vsp[2] = np.clip(vsp[2], -par.MPC_Z_VEL_MAX_DN, par.MPC_Z_VEL_MAX_UP)
        return vsp

    def _substep(self, h: float) -> None:
        par = self.params
        cmd_xy, cmd_z = self._delayed()
        vsp = self._velocity_setpoint(cmd_xy, cmd_z)
        if self.ideal:
            self.velocity = vsp
        else:
            self._dynamics(h, vsp)
        self.position = self.position + self.velocity * h
        if self.noise_m > 0:
            self._gnss = _ou_step(self._gnss, self.noise_m, par.GNSS_TC, h, self.rng)
            self._gnss_v = _ou_step(self._gnss_v, self.noise_m * par.GNSS_VEL_RATIO, par.GNSS_TC, h,
                                    self.rng)
        # ground at z = 0
        if self.position[2] <= 0.0 and self.velocity[2] <= 0.0:
            self.position[2] = 0.0
            self.velocity = np.zeros(3)
            self._acc = np.zeros(3)
            self._acc_sp[:2] = 0.0
            self._vel_int[:2] = 0.0
            self._acc_sp[2] = max(self._acc_sp[2], 0.0)
            self._vel_int[2] = max(self._vel_int[2], 0.0)
            self.on_ground = True
        else:
            self.on_ground = False
        self.time += h

    def _dynamics(self, h: float, vsp: np.ndarray) -> None:
        par = self.params
        d = par.EST_DELAY
        hist = self._vhist
        hist.append((self.time, self.velocity, self._vdot))
        while len(hist) > 1 and hist[1][0] <= self.time - d:
            hist.popleft()
        _, v_est, vdot_est = hist[0]
        err = vsp - v_est
        kp = np.array([par.MPC_XY_VEL_P_ACC, par.MPC_XY_VEL_P_ACC, par.MPC_Z_VEL_P_ACC])
        ki = np.array([par.MPC_XY_VEL_I_ACC, par.MPC_XY_VEL_I_ACC, par.MPC_Z_VEL_I_ACC])
        kd = np.array([par.MPC_XY_VEL_D_ACC, par.MPC_XY_VEL_D_ACC, par.MPC_Z_VEL_D_ACC])
        acc_des = kp * err + self._vel_int - kd * vdot_est
        # acceleration limits (horizontal norm, vertical up/down), PX4-like anti-windup
        a_hor_max = min(par.MPC_ACC_HOR_MAX, G * np.tan(np.deg2rad(par.MPC_TILTMAX_AIR)))
        axy = np.hypot(acc_des[0], acc_des[1])
        sat_xy = axy > a_hor_max
        if sat_xy:
            acc_des[:2] *= a_hor_max / axy
        az = np.clip(acc_des[2], -par.MPC_ACC_DOWN_MAX, par.MPC_ACC_UP_MAX)
        sat_z = az != acc_des[2]
        acc_des[2] = az
        if not sat_xy:
            self._vel_int[:2] += ki[:2] * err[:2] * h
        if not (sat_z and np.sign(err[2]) == np.sign(acc_des[2])):
            self._vel_int[2] += ki[2] * err[2] * h
        # jerk limit on the acceleration setpoint
        dj = par.MPC_JERK_MAX * h
        self._acc_sp = self._acc_sp + np.clip(acc_des - self._acc_sp, -dj, dj)
        # attitude / thrust lag
        tau = np.array([par.ATT_TAU_XY, par.ATT_TAU_XY, par.THR_TAU_Z])
        self._acc = self._acc + (self._acc_sp - self._acc) * (1.0 - np.exp(-h / tau))
        # rigid body: thrust/tilt acceleration, linear drag against the air, hover disturbance
        if not self.on_ground:
            self._drift = _ou_step(self._drift, np.array([par.DRIFT_ACC_XY, par.DRIFT_ACC_XY,
                                                          par.DRIFT_ACC_Z]), par.DRIFT_TC, h, self.rng)
        if self._wind_std.any():
            self._gust = _ou_step(self._gust, self._wind_std, par.GUST_TC, h, self.rng)
        k_drag = par.SIH_KDV / par.SIH_MASS
        vdot = self._acc - k_drag * (self.velocity - self.wind) + self._drift
        if self.on_ground and vdot[2] <= 0.0:
            vdot[:] = 0.0
        self._vdot = vdot
        self.velocity = self.velocity + vdot * h


def _same(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return np.array_equal(a, b)


# ---------------------------------------------------------------- characterisation
def step_response(axis: str, amplitude: float, duration: float, params: PX4Params | None = None,
                  *, dt: float = 0.005, seed: int | None = 0, drift: bool = False,
                  wind_mps: float = 0.0, altitude: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Velocity step from hover at ``altitude`` m: command ``amplitude`` m/s on ``axis`` ('x', 'y'
    or 'z', ENU) at t = 0 for ``duration`` s. Returns (t s, velocity on that axis m/s), sampled every
    ``dt``. The hover disturbance is off unless ``drift`` (a step test averages it out)."""
    idx = {"x": 0, "y": 1, "z": 2}[axis]
    par = params or PX4Params()
    if not drift:
        par = replace(par, DRIFT_ACC_XY=0.0, DRIFT_ACC_Z=0.0)
    m = VehicleModel(par, position=(0.0, 0.0, altitude), seed=seed, wind_mps=wind_mps)
    m.advance(2.0)  # settle in hover
    t0 = m.time
    cmd = np.zeros(3)
    cmd[idx] = amplitude
    n = int(round(duration / dt))
    t = np.empty(n + 1)
    v = np.empty(n + 1)
    t[0], v[0] = 0.0, m.velocity[idx]
    for i in range(1, n + 1):
        m.step(dt, velocity_sp=cmd)
        t[i], v[i] = m.time - t0, m.velocity[idx]
    return t, v


def step_metrics(t: np.ndarray, v: np.ndarray, amplitude: float) -> dict[str, float]:
    """Step figures as measured on PX4 SITL: dead time (first 5 % of the final value), times to
    63 % and 90 % of the final value (the mean of the last 0.25 s), overshoot over the final value
    (fraction), final value (m/s)."""
    s = np.sign(amplitude)
    y = s * np.asarray(v)
    final = float(np.mean(y[t >= t[-1] - 0.25]))

    def first(frac: float) -> float:
        i = np.flatnonzero(y >= frac * final)
        return float(t[i[0]]) if i.size else float("nan")

    return {"dead_time": first(0.05), "t63": first(0.63), "t90": first(0.90),
            "overshoot": float(max(0.0, (y.max() - final) / final)), "final": s * final}
