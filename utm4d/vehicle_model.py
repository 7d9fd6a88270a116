"""PX4-like multicopter under offboard velocity control (ENU metres, seconds; x east, y north, z up).

Shared by the offline tracker (``utm4d track``) and the mocked MAVLink PX4 (``utm4d sim``), so a
follower meets the same vehicle offline and over the link. Pure numerics, no I/O. Structure, each
stage named after what PX4 (mc_pos_control) or its SIH simulator does:

    setpoint --dead time--> position P loop (MPC_XY_P, MPC_Z_P) + velocity feed-forward
      --speed limits (MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP/_DN)--> velocity PID (MPC_*_VEL_P/I/D_ACC)
      on a latent velocity estimate --acc limits (tilt MPC_TILTMAX_AIR, MPC_ACC_UP/DOWN_MAX; and
      MPC_ACC_HOR_MAX under position control) + jerk limit (MPC_JERK_MAX under position control,
      the attitude rate MC_ROLLRATE_MAX offboard), tracking anti-windup (horizontally against the
      acceleration the thrust produces: a thrust below hover shortens it)--> attitude / thrust lag
      --> rigid body: linear drag SIH_KDV/SIH_MASS against the air (mean wind + gusts)
      + a random disturbance acceleration --> ground at z = 0.

Gravity is taken as perfectly compensated (hover thrust known), so accelerations are relative to
hover. Integration: fixed internal steps of at most ``MAX_SUBSTEP`` (5 ms, i.e. 200 Hz).

Calibration (default parameters) to the real PX4 SITL (the prebuilt SIH build, default
parameters), re-identified on 2026-12-15: velocity steps flown through MAVSDK
(``python sitl/px4_steps.py``; ``python -m utm4d.calibration`` prints the model's figures next to
PX4's, :data:`utm4d.calibration.SITL_FIGURES`, ``tests/test_vehicle_model.py`` asserts them), the
EKF's velocity-estimate drift from its position estimate's rate (``sitl/ulog_estimate.py`` on
PX4's .ulg: the EKF_VEL_BIAS_* terms; PX4's velocity loop tracks that estimate, so the drone's
position drifts), and whole flights of every follower (``sitl/px4_flights.py``: the in-flight
disturbance DRIFT_ACC_XY, the faster offboard vertical channel; issue 12c: the drift is twice as
large east as north on PX4 SITL, whichever way the drone flies, and with it DRIFT_ACC_XY 0.35 ->
0.15 m/s^2: the model within 0.7-1.5x of every follower but ``predictive`` on the flights; 2026-12-23:
the drift a second-order process, shape and level fitted on identification flights,
``sitl/drift_process.py``: the model / PX4 ratios nearer 1, ``predictive``'s most; docs/sitl.md
section 9). Offboard velocity setpoints reach
PX4's velocity controller without the MPC_ACC_HOR_MAX / MPC_JERK_MAX shaping of its auto modes
(PX4-Autopilot #27612, #18033); a trajectory setpoint (position + velocity) is stale by the
link's latency only (SETPOINT_LATENCY), the rest of the dead time being PX4's response. The plain
carrot's errors on PX4 (:data:`utm4d.calibration.SITL_CARROT`) are a second check.
"""

from __future__ import annotations

import math
import sys
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from .options import parse_number_options

G = 9.80665  # m/s^2
SETPOINT_LATENCY = 0.05  # s, MAVSDK -> PX4 of a setpoint (the rest of the dead time is PX4's response)


@dataclass
class PX4Params:
    """PX4 parameters (named and defaulted as in PX4 v1.14+) plus documented model-only terms.

    The model-only terms are what the PX4 parameters cannot say about a real (SITL) vehicle:
    transport and estimator delays, attitude/thrust lag, anti-windup, the random disturbances that
    make a PX4 wander in hold, gusts and the GNSS error. They are calibrated, not free knobs:
    change them and the step figures in the module docstring no longer hold."""

    # --- PX4 multicopter position control (mc_pos_control), PX4 defaults ---
    MPC_XY_VEL_MAX: float = 12.0  # m/s, horizontal speed limit
    MPC_Z_VEL_MAX_UP: float = 3.0  # m/s, climb speed limit
    MPC_Z_VEL_MAX_DN: float = 1.5  # m/s, descent speed limit
    MPC_ACC_HOR_MAX: float = 5.0  # m/s^2, horizontal acceleration limit (on the P+D transient)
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
    MC_ROLLRATE_MAX: float = 220.0  # deg/s, roll/pitch rate limit (bounds how fast tilt can change)
    MIS_TAKEOFF_ALT: float = 2.5  # m, takeoff altitude
    COM_OF_LOSS_T: float = 1.0  # s, offboard setpoint loss timeout (used by the mock)
    # --- PX4 SIH simulator ---
    SIH_KDV: float = 1.0  # N/(m/s), linear translational drag
    SIH_MASS: float = 1.0  # kg
    # --- model-only terms (not PX4 parameters) ---
    DEAD_TIME_XY: float = 0.22  # s, command-to-response transport delay, horizontal
    DEAD_TIME_Z: float = 0.0  # s, command-to-response transport delay, vertical
    ATT_TAU_XY: float = 0.18  # s, attitude (tilt) first-order lag: acc setpoint -> achieved acc
    THR_TAU_Z: float = 0.05  # s, thrust first-order lag, vertical
    EST_DELAY_XY: float = 0.18  # s, in-loop latency of the velocity estimate the controller sees
    EST_DELAY_Z: float = 0.1  # s, same, vertical
    ARW_GAIN_XY: float = 2.0  # -, tracking anti-windup: the integrator sees the error minus
    ARW_GAIN_Z: float = 1.0  # -   (ARW_GAIN / P) * the acceleration cut by the acc/jerk limits
    DRIFT_ACC_XY: float = 0.15  # m/s^2, std of the random disturbance acceleration (turbulence,
    DRIFT_ACC_Z: float = 0.2  # m/s^2   unmodelled aerodynamics), horizontal / vertical
    DRIFT_TC: float = 4.0  # s, correlation time of that disturbance
    HOLD_DRIFT_XY: float = 0.25  # m, std of the slow wander of the held point while under position
    HOLD_DRIFT_Z: float = 0.4  # m   control (hold, takeoff, land; PX4 SITL wanders +-0.5-1 m)
    HOLD_DRIFT_TC: float = 10.0  # s, correlation time of that wander (starts at 0 on each hold)
    HOLD_DRIFT_MAX: float = 1.0  # m, bound of the wander per axis
    GUST_INTENSITY: float = 0.3  # -, gust std as a fraction of the mean wind speed
    GUST_TC: float = 2.0  # s, gust correlation time
    GNSS_TC: float = 1.0  # s, correlation time of the (EKF-smoothed) GNSS position error
    GNSS_VEL_RATIO: float = 0.2  # 1/s, velocity-noise std per metre of position-noise std
    EKF_VEL_BIAS_E: float = 0.35  # m/s, std of the EKF velocity estimate's drift from the position
    EKF_VEL_BIAS_N: float = 0.16  # m/s  estimate's rate, east / north / up, on flights soon after
    EKF_VEL_BIAS_Z: float = 0.15  # m/s  PX4's boot (sitl/drift_process.py --fit --level; issue 12c:
    #                                    0.3 / 0.15 / 0.13 first order, from the std over 1 s alone)
    EKF_VEL_BIAS_TC: float = 4.0  # s, decay time of its correlation (envelope, second order)
    EKF_VEL_BIAS_PERIOD: float = 18.0  # s, 0: the drift is first order (Gauss-Markov, EKF_VEL_BIAS_TC);
    #   > 0: second order, a randomly driven damped oscillation of this period whose envelope
    #   decays in EKF_VEL_BIAS_TC (the EKF's velocity/position error loop closed by GNSS fusion).
    #   Fitted 2026-12-23 on flown logs, the same estimator on both sides (sitl/drift_process.py):
    #   PX4's drift is smoother than a first-order one (autocorrelation 0.87-0.89 at 1 s) and
    #   swings back (-0.30 at 8 s)


#: The :class:`PX4Params` fields that are PX4 parameters (PX4's name, unit and default; a real PX4
#: SITL reports these values, tests/test_px4.py checks it). The other fields are the model's own
#: terms: PX4 has no such parameter, so the mock does not list them.
PX4_PARAMETERS: frozenset[str] = frozenset((
    "MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN", "MPC_ACC_HOR_MAX", "MPC_ACC_UP_MAX",
    "MPC_ACC_DOWN_MAX", "MPC_JERK_MAX", "MPC_XY_P", "MPC_Z_P", "MPC_XY_VEL_P_ACC", "MPC_XY_VEL_I_ACC",
    "MPC_XY_VEL_D_ACC", "MPC_Z_VEL_P_ACC", "MPC_Z_VEL_I_ACC", "MPC_Z_VEL_D_ACC", "MPC_TILTMAX_AIR",
    "MPC_LAND_SPEED", "MPC_TKO_SPEED", "MC_ROLLRATE_MAX", "MIS_TAKEOFF_ALT", "COM_OF_LOSS_T",
    "SIH_KDV", "SIH_MASS"))


class _Noise:
    """Seeded standard normals drawn in blocks (one generator call per 512 substeps)."""

    def __init__(self, rng: np.random.Generator, width: int):
        self.rng, self.width, self.block, self.i = rng, width, np.empty((0, width)), 0

    def row(self) -> list[float]:
        if self.i >= len(self.block):
            self.block, self.i = self.rng.standard_normal((512, self.width)).tolist(), 0
        self.i += 1
        return self.block[self.i - 1]


class VehicleModel:
    """Multicopter under PX4 offboard velocity control, ENU frame (x east, y north, z up), metres.

    ``position`` / ``velocity`` are the true state (numpy (3,) arrays, may be assigned);
    :meth:`measured_position` adds the GNSS error. Gust strength is fixed at creation."""

    MAX_SUBSTEP = 0.005  # s, internal integration step (step() subdivides longer dt)

    def __init__(self, params: PX4Params | None = None, *, position=(0.0, 0.0, 0.0),
                 wind_mps: float = 0.0, noise_m: float = 0.0, seed: int | None = None,
                 ideal: bool = False, wind_dir_deg: float | None = None):
        """``wind_mps``: mean horizontal wind speed (m/s), blowing *towards* ``wind_dir_deg``
        (ENU heading, 0 = east, 90 = north; drawn from the seed when None), with gusts of
        GUST_INTENSITY * wind_mps std. ``noise_m``: std of the GNSS position error (m)."""
        self.params = par = params or PX4Params()
        self.ideal = ideal
        self.noise_m = float(noise_m)
        self.rng = np.random.default_rng(seed)
        self.position = np.array(position, dtype=float).reshape(3)
        self.position[2] = max(self.position[2], 0.0)
        self.velocity = np.zeros(3)
        self.time = 0.0
        self.on_ground = bool(self.position[2] <= 0.0)
        direction = (math.radians(wind_dir_deg) if wind_dir_deg is not None
                     else float(self.rng.uniform(0.0, 2.0 * math.pi)))
        self.wind_mean = float(wind_mps) * np.array([math.cos(direction), math.sin(direction), 0.0])
        g = par.GUST_INTENSITY * abs(float(wind_mps))
        self._gust_std = (g, g, 0.3 * g)
        self._noise = _Noise(self.rng, 18)
        self._acc = [0.0, 0.0, 0.0]  # achieved thrust/tilt acceleration (excl. drag), m/s^2
        self._acc_sp = [0.0, 0.0, 0.0]  # jerk-limited acceleration setpoint, m/s^2
        self._vel_int = [0.0, 0.0, 0.0]  # velocity-PID integrator, m/s^2
        self._vdot = [0.0, 0.0, 0.0]  # velocity derivative, m/s^2 (for the D term)
        self._drift = [0.0, 0.0, 0.0]  # random disturbance acceleration, m/s^2
        self._hold_off = [0.0, 0.0, 0.0]  # wander of the held point, m
        self._gust = [0.0, 0.0, 0.0]  # gust wind, m/s
        self._gnss = np.zeros(3)  # GNSS position error, m
        self._gnss_v = np.zeros(3)  # GNSS velocity error, m/s
        self._vbias = [0.0, 0.0, 0.0]  # EKF velocity-estimate drift, m/s (what PX4 controls on)
        self._vbias_rate = [0.0, 0.0, 0.0]  # its rate, m/s^2 (second-order drift only)
        # (t, velocity, vdot) history for the in-loop estimate latency EST_DELAY_*
        self._vhist: deque = deque([(-math.inf, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))])
        # dead-time buffer of (time, velocity_sp | None, position_sp | None), tuples of floats
        self._hold = tuple(self.position.tolist())
        self._holding = True
        self._cmds: deque = deque([(-math.inf, None, self._hold, None, False)])

    # ---------------------------------------------------------------- public API
    @property
    def params(self) -> PX4Params:
        """The PX4 parameters; assigning a new PX4Params (e.g. on PARAM_SET) takes effect at once."""
        return self._params

    @params.setter
    def params(self, value: PX4Params) -> None:
        self._params = value
        self._coef = {}

    @property
    def wind(self) -> np.ndarray:
        """Current air velocity (mean + gusts), ENU m/s."""
        return self.wind_mean + np.array(self._gust)

    def measured_position(self) -> np.ndarray:
        """Position as GNSS/EKF reports it: true + correlated error of std ``noise_m``, ENU m."""
        return self.position + self._gnss

    @property
    def velocity_estimate_drift(self) -> np.ndarray:
        """The EKF velocity estimate's drift from the position estimate's rate now (EKF_VEL_BIAS_*),
        ENU m/s: what :meth:`measured_velocity` adds to the true velocity besides the GNSS error."""
        return np.array(self._vbias)

    def measured_velocity(self) -> np.ndarray:
        """Velocity as the EKF reports it: true + its drift from the position estimate's rate
        (EKF_VEL_BIAS_*, what PX4's velocity loop tracks) + the GNSS error, ENU m/s."""
        return self.velocity + np.array(self._vbias) + self._gnss_v

    def step(self, dt: float, velocity_sp: np.ndarray | None = None,
             position_sp: np.ndarray | None = None, acceleration_sp: np.ndarray | None = None,
             offboard: bool | None = None) -> None:
        """Advance by dt seconds under a velocity setpoint (ENU m/s) or a position setpoint (ENU m)
        (position hold / takeoff / land use position_sp; None for both = hold current position).
        Both given = position setpoint with velocity feed-forward, as PX4 does; a NaN component
        means "not set" as in MAVLink (no position control on that channel / no feed-forward).
        ``acceleration_sp`` (ENU m/s^2): feed-forward added to the velocity controller's output.
        ``offboard``: an offboard setpoint, which PX4 does not pass through its auto modes' smoothing
        (MPC_ACC_HOR_MAX / MPC_JERK_MAX); default: True for velocity-only setpoints, False with a
        position (hold, take-off, land)."""
        if dt <= 0:
            return
        self._command(velocity_sp, position_sp, acceleration_sp,
                      position_sp is None if offboard is None else bool(offboard))
        n = max(1, math.ceil(dt / self.MAX_SUBSTEP - 1e-9))
        h = dt / n
        for _ in range(n):
            self._substep(h)

    def advance(self, duration: float, velocity_sp=None, position_sp=None, dt: float = 0.005,
                acceleration_sp=None, offboard: bool | None = None) -> None:
        """Fixed internal steps (integration faster than real time)."""
        for _ in range(int(round(duration / dt))):
            self.step(dt, velocity_sp, position_sp, acceleration_sp, offboard)

    # ---------------------------------------------------------------- internals
    def _command(self, velocity_sp, position_sp, acceleration_sp=None, offboard=True) -> None:
        # plain floats, not numpy: this runs on every physics step of every mocked vehicle
        v = None if velocity_sp is None else _floats3(velocity_sp, nan_to_zero=True)  # NaN = no feed-forward
        p = None if position_sp is None else _floats3(position_sp)
        a = None if acceleration_sp is None else _floats3(acceleration_sp, nan_to_zero=True)
        if v is None and p is None:  # hold: latch the position where the hold began
            if not self._holding:
                self._hold = tuple(self.position.tolist())
            self._holding = True
            p, offboard = self._hold, False
        else:
            self._holding = False
        last = self._cmds[-1]
        if last[1] != v or last[2] != p or last[3] != a or last[4] != offboard:
            self._cmds.append((self.time, v, p, a, offboard))

    def _coefficients(self, h: float) -> tuple:
        """Per-substep constants (cached per step length h)."""
        c = self._coef.get(h)
        if c is None:
            par = self.params

            def ou(tc: float) -> tuple[float, float]:
                a = math.exp(-h / tc)
                return a, math.sqrt(1.0 - a * a)

            if par.EKF_VEL_BIAS_PERIOD > 0:  # d'' + 2a d' + w0^2 d = q w, var(d) = q^2 / (4 a w0^2)
                a = 1.0 / par.EKF_VEL_BIAS_TC
                w0sq = (2.0 * math.pi / par.EKF_VEL_BIAS_PERIOD) ** 2 + a * a
                vb = (-2.0 * a * h, -w0sq * h, 2.0 * math.sqrt(a * w0sq * h))
            else:
                vb = ou(par.EKF_VEL_BIAS_TC)
            c = (ou(par.DRIFT_TC), ou(par.HOLD_DRIFT_TC), ou(par.GUST_TC), ou(par.GNSS_TC),
                 1.0 - math.exp(-h / par.ATT_TAU_XY), 1.0 - math.exp(-h / par.THR_TAU_Z), vb)
            self._coef[h] = c
        return c

    def _delayed(self) -> tuple[tuple, tuple]:
        """The commands in effect now for the horizontal and vertical channels (after dead time)."""
        par, cmds = self.params, self._cmds
        if self.ideal:
            while len(cmds) > 1:
                cmds.popleft()
            return cmds[0], cmds[0]
        t_xy, t_z = self.time - par.DEAD_TIME_XY, self.time - par.DEAD_TIME_Z
        t_min = min(t_xy, t_z)
        while len(cmds) > 1 and cmds[1][0] <= t_min:
            cmds.popleft()
        return _latest(cmds, t_xy), _latest(cmds, t_z)

    def _substep(self, h: float) -> None:
        par = self.params
        (a_dr, b_dr), (a_ho, b_ho), (a_gu, b_gu), (a_gn, b_gn), f_xy, f_z, c_vb = self._coefficients(h)
        nz = self._noise.row()
        cmd_xy, cmd_z = self._delayed()
        px, py, pz = self.position.tolist()
        vx, vy, vz = self.velocity.tolist()
        ground = self.on_ground
        # wander of the held point: only under position control, in the air, from 0 on each hold
        ho = self._hold_off
        p_xy, p_z = cmd_xy[2], cmd_z[2]  # NaN components = that channel not position-controlled
        pos_xy = p_xy is not None and p_xy[0] == p_xy[0] and p_xy[1] == p_xy[1]
        pos_z = p_z is not None and p_z[2] == p_z[2]
        offboard = bool(cmd_xy[4])
        if self.ideal or ground or not (pos_xy or pos_z) or offboard:  # (offboard: no auto-mode hold)
            ho[0] = ho[1] = ho[2] = 0.0
        else:
            m = par.HOLD_DRIFT_MAX
            for i, on, std in ((0, pos_xy, par.HOLD_DRIFT_XY), (1, pos_xy, par.HOLD_DRIFT_XY),
                               (2, pos_z, par.HOLD_DRIFT_Z)):
                ho[i] = min(m, max(-m, a_ho * ho[i] + b_ho * std * nz[i])) if on else 0.0
        # velocity setpoint: feed-forward + position P loop, then PX4's speed limits
        sx = sy = sz = 0.0
        v = cmd_xy[1]
        if v is not None:
            sx, sy = v[0], v[1]
        # a trajectory setpoint (position + velocity, offboard) reaches PX4 after the link's latency
        # only: the rest of the dead time is in PX4's response, which does not make the position
        # target stale (the target moved on with its velocity meanwhile)
        lead_xy = par.DEAD_TIME_XY - SETPOINT_LATENCY if (offboard and cmd_xy[1] is not None) else 0.0
        lead_z = par.DEAD_TIME_Z - SETPOINT_LATENCY if (offboard and cmd_z[1] is not None) else 0.0
        if pos_xy:
            vf = cmd_xy[1] or (0.0, 0.0, 0.0)
            sx += par.MPC_XY_P * (p_xy[0] + vf[0] * max(lead_xy, 0.0) + ho[0] - px)
            sy += par.MPC_XY_P * (p_xy[1] + vf[1] * max(lead_xy, 0.0) + ho[1] - py)
        v = cmd_z[1]
        if v is not None:
            sz = v[2]
        if pos_z:
            vf = cmd_z[1] or (0.0, 0.0, 0.0)
            sz += par.MPC_Z_P * (p_z[2] + vf[2] * max(lead_z, 0.0) + ho[2] - pz)
        n = math.hypot(sx, sy)
        if n > par.MPC_XY_VEL_MAX:
            sx, sy = sx * par.MPC_XY_VEL_MAX / n, sy * par.MPC_XY_VEL_MAX / n
        sz = min(par.MPC_Z_VEL_MAX_UP, max(-par.MPC_Z_VEL_MAX_DN, sz))
        if self.ideal:
            vx, vy, vz = sx, sy, sz
        else:
            vb = self._vbias
            if not ground:
                stds = (par.EKF_VEL_BIAS_E, par.EKF_VEL_BIAS_N, par.EKF_VEL_BIAS_Z)
                if par.EKF_VEL_BIAS_PERIOD > 0:  # second order (semi-implicit Euler: the rate first)
                    damp, spring, q = c_vb
                    vr = self._vbias_rate
                    for i in range(3):
                        vr[i] += damp * vr[i] + spring * vb[i] + q * stds[i] * nz[15 + i]
                        vb[i] += h * vr[i]
                else:
                    a_vb, b_vb = c_vb
                    for i in range(3):
                        vb[i] = a_vb * vb[i] + b_vb * stds[i] * nz[15 + i]
            a_ff = (cmd_xy[3][0], cmd_xy[3][1], 0.0) if cmd_xy[3] is not None else (0.0, 0.0, 0.0)
            if cmd_z[3] is not None:
                a_ff = (a_ff[0], a_ff[1], cmd_z[3][2])
            vx, vy, vz = self._dynamics(h, (sx, sy, sz), (vx, vy, vz), nz, a_dr, b_dr, a_gu, b_gu,
                                        f_xy, f_z, offboard=offboard, a_ff=a_ff)
        px, py, pz = px + vx * h, py + vy * h, pz + vz * h
        # ground at z = 0: cannot go below, no sliding, integrators of a landed PX4 reset
        if pz <= 0.0 and vz <= 0.0:
            pz, vx, vy, vz = 0.0, 0.0, 0.0, 0.0
            self._acc = [0.0, 0.0, 0.0]
            self._acc_sp = [0.0, 0.0, max(self._acc_sp[2], 0.0)]
            self._vel_int = [0.0, 0.0, max(self._vel_int[2], 0.0)]
            self.on_ground = True
        else:
            self.on_ground = False
        self.position = np.array((px, py, pz))
        self.velocity = np.array((vx, vy, vz))
        if self.noise_m > 0.0:
            sp, sv = self.noise_m, self.noise_m * par.GNSS_VEL_RATIO
            self._gnss = a_gn * self._gnss + b_gn * sp * np.array(nz[9:12])
            self._gnss_v = a_gn * self._gnss_v + b_gn * sv * np.array(nz[12:15])
        self.time += h

    def _dynamics(self, h, vsp, vel, nz, a_dr, b_dr, a_gu, b_gu, f_xy, f_z, offboard=False,
                  a_ff=(0.0, 0.0, 0.0)):
        """Velocity PID -> acc/jerk limits -> attitude/thrust lag -> rigid body with drag.
        ``offboard``: the horizontal channel follows an offboard velocity setpoint (no position
        control), which PX4 does not pass through MPC_ACC_HOR_MAX / MPC_JERK_MAX.
        Returns the new true velocity (ENU m/s)."""
        par = self.params
        # the controller sees the velocity (and its derivative) EST_DELAY_* late
        hist = self._vhist
        vb = self._vbias  # the controller tracks the EKF's velocity estimate
        hist.append((self.time, (vel[0] + vb[0], vel[1] + vb[1], vel[2] + vb[2]), tuple(self._vdot)))
        t_xy, t_z = self.time - par.EST_DELAY_XY, self.time - par.EST_DELAY_Z
        t_min = min(t_xy, t_z)
        while len(hist) > 1 and hist[1][0] <= t_min:
            hist.popleft()
        e_xy, e_z = _latest(hist, t_xy), _latest(hist, t_z)
        ve = (e_xy[1][0], e_xy[1][1], e_z[1][2])
        de = (e_xy[2][0], e_xy[2][1], e_z[2][2])
        kp = (par.MPC_XY_VEL_P_ACC, par.MPC_XY_VEL_P_ACC, par.MPC_Z_VEL_P_ACC)
        ki = (par.MPC_XY_VEL_I_ACC, par.MPC_XY_VEL_I_ACC, par.MPC_Z_VEL_I_ACC)
        kd = (par.MPC_XY_VEL_D_ACC, par.MPC_XY_VEL_D_ACC, par.MPC_Z_VEL_D_ACC)
        vi = self._vel_int
        err = [vsp[i] - ve[i] for i in range(3)]
        acc_des = [kp[i] * err[i] + vi[i] - kd[i] * de[i] + a_ff[i] for i in range(3)]
        # Under position control (hold, takeoff, land: PX4's auto flight tasks) MPC_ACC_HOR_MAX caps
        # the transient (P + D) part horizontally and MPC_JERK_MAX its rate; PX4 feeds *offboard*
        # velocity setpoints straight to the velocity controller, with neither (PX4-Autopilot
        # #27612, #18033; PR #20323 to add one was not merged): there only the tilt limit and the
        # attitude rate limit bound the acceleration. The integrator, which holds the trim against
        # drag and wind, may use up to the tilt limit g*tan(MPC_TILTMAX_AIR), so top speed in still
        # air is g*tan(tilt) / (SIH_KDV/SIH_MASS) as in SIH.
        tx, ty = acc_des[0] - vi[0], acc_des[1] - vi[1]
        n = math.hypot(tx, ty)
        if n > par.MPC_ACC_HOR_MAX and not offboard:
            tx, ty = tx * par.MPC_ACC_HOR_MAX / n, ty * par.MPC_ACC_HOR_MAX / n
        cap = [vi[0] + tx, vi[1] + ty, acc_des[2]]  # after the P-part cap, before the limits
        a_tilt = G * math.tan(math.radians(par.MPC_TILTMAX_AIR))
        lim = list(cap)
        n = math.hypot(lim[0], lim[1])
        if n > a_tilt:
            lim[0], lim[1] = lim[0] * a_tilt / n, lim[1] * a_tilt / n
        lim[2] = min(par.MPC_ACC_UP_MAX, max(-par.MPC_ACC_DOWN_MAX, lim[2]))
        # jerk limit on the acceleration setpoint; offboard, horizontally, only how fast the tilt
        # can change (MC_ROLLRATE_MAX: d(g tan(tilt))/dt ~ g * rate near hover)
        dj = par.MPC_JERK_MAX * h
        dj_xy = G * math.radians(par.MC_ROLLRATE_MAX) * h if offboard else dj
        dj_z = math.inf if offboard else dj  # offboard thrust is not jerk-limited (SITL z steps: 63 % in 0.26-0.37 s)
        asp = self._acc_sp
        for i, d in ((0, dj_xy), (1, dj_xy), (2, dj_z)):
            asp[i] += min(d, max(-d, lim[i] - asp[i]))
        # anti-windup: the integrator sees the error the capped P part stands for, minus PX4's
        # tracking term (ARW_GAIN / P) * the acceleration the tilt/thrust and jerk limits cut off;
        # the trim stays within the limits
        # Horizontally PX4 compares the desired acceleration with the one its thrust produces,
        # tilt times collective thrust: (1 + a_up / g) times the tilt's share, since with the
        # vertical acceleration decoupled from the tilt (MPC_ACC_DECOUPLE) a thrust below hover
        # (a_up < 0) also cuts the horizontal acceleration. It winds back only when the produced
        # one is the smaller (PositionControl::_velocityControl), so a jittery vertical setpoint
        # bleeds the horizontal trim one way: a cruise below the setpoint (PX4 SITL, 3.5 m/s with
        # +-0.5 m/s vertical jitter: 0.19-0.38 m/s slower, sitl/px4_cruise_steps.py; `predictive`
        # sends such jitter).
        lift = 1.0 + asp[2] / G
        prod = (asp[0] * lift, asp[1] * lift)
        short = math.hypot(cap[0], cap[1]) > math.hypot(prod[0], prod[1])
        cut = (cap[0] - prod[0] if short else 0.0, cap[1] - prod[1] if short else 0.0, cap[2] - asp[2])
        arw = (par.ARW_GAIN_XY, par.ARW_GAIN_XY, par.ARW_GAIN_Z)
        for i in range(3):
            vi[i] += ki[i] * (err[i] - ((acc_des[i] - cap[i]) + arw[i] * cut[i]) / kp[i]) * h
        n = math.hypot(vi[0], vi[1])
        if n > a_tilt:
            vi[0], vi[1] = vi[0] * a_tilt / n, vi[1] * a_tilt / n
        vi[2] = min(par.MPC_ACC_UP_MAX, max(-par.MPC_ACC_DOWN_MAX, vi[2]))
        # attitude / thrust first-order lag
        acc = self._acc
        acc[0] += (asp[0] - acc[0]) * f_xy
        acc[1] += (asp[1] - acc[1]) * f_xy
        acc[2] += (asp[2] - acc[2]) * f_z
        # disturbances: random hover disturbance (in the air), gusts on the mean wind
        dr, gu = self._drift, self._gust
        ground = self.on_ground
        for i, std in ((0, par.DRIFT_ACC_XY), (1, par.DRIFT_ACC_XY), (2, par.DRIFT_ACC_Z)):
            dr[i] = 0.0 if ground else a_dr * dr[i] + b_dr * std * nz[3 + i]
            gu[i] = a_gu * gu[i] + b_gu * self._gust_std[i] * nz[6 + i]
        # rigid body: thrust/tilt acceleration + linear drag against the air (SIH) + disturbance
        k = par.SIH_KDV / par.SIH_MASS
        w = self.wind_mean
        lift = 1.0 + acc[2] / G  # thrust along the tilted body axis: the vertical share scales the horizontal
        vdot = [acc[0] * lift - k * (vel[0] - w[0] - gu[0]) + dr[0], acc[1] * lift - k * (vel[1] - w[1] - gu[1]) + dr[1],
                acc[2] - k * (vel[2] - w[2] - gu[2]) + dr[2]]
        if ground and acc[2] <= 0.0:  # landed: only thrust above hover lifts it off (not gusts)
            vdot = [0.0, 0.0, 0.0]
        self._vdot = vdot
        return tuple(vel[i] + vdot[i] * h for i in range(3))


def _floats3(x, nan_to_zero: bool = False) -> tuple[float, float, float]:
    """A 3-vector (array, list, tuple) as three floats; if asked, as numpy's nan_to_num(nan=0):
    NaN -> 0, +-inf -> the largest finite float."""
    a, b, c = (float(v) for v in (x.reshape(3) if isinstance(x, np.ndarray) else x))
    if nan_to_zero:
        big = sys.float_info.max
        a, b, c = (0.0 if v != v else (math.copysign(big, v) if math.isinf(v) else v) for v in (a, b, c))
    return a, b, c


def _latest(buf: deque, t: float) -> tuple:
    """Latest entry of a time-ordered buffer stamped at or before time t (else the oldest)."""
    out = buf[0]
    for e in buf:
        if e[0] <= t:
            out = e
        else:
            break
    return out


def with_params(items, params: PX4Params | None = None) -> PX4Params:
    """``params`` (default PX4's defaults) with ``NAME=VALUE`` texts applied (the sitl tools'
    ``--param``, parsed as every ``NAME=VALUE`` option is: :func:`utm4d.options.parse_number_options`);
    ValueError naming the text when it is not NAME=VALUE, NAME not a field or VALUE not a finite
    number."""
    values = parse_number_options("--param", items, lambda name: None if name in PX4Params.__dataclass_fields__
                                  else "not a utm4d.vehicle_model.PX4Params field")
    return replace(params if params is not None else PX4Params(), **values)


# ---------------------------------------------------------------- characterisation
def quiet(params: PX4Params) -> PX4Params:
    """``params`` with the random terms off (disturbance, hold wander, EKF velocity drift): for
    step and replay tests, which compare the deterministic response."""
    return replace(params, DRIFT_ACC_XY=0.0, DRIFT_ACC_Z=0.0, HOLD_DRIFT_XY=0.0, HOLD_DRIFT_Z=0.0,
                   EKF_VEL_BIAS_E=0.0, EKF_VEL_BIAS_N=0.0, EKF_VEL_BIAS_Z=0.0)


def replay_commands(t: np.ndarray, velocity_sp: np.ndarray, params: PX4Params | None = None, *,
                    position=(0.0, 0.0, 10.0), velocity=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The model's true velocity (ENU m/s, noise off) at each time ``t`` (s, n) under the velocity
    setpoints ``velocity_sp`` (ENU m/s, (n, 3)), setpoint i held from t[i] to t[i+1]: a flown
    command log replayed open loop from the given start state."""
    m = VehicleModel(quiet(params or PX4Params()), position=tuple(position), seed=0)
    m.velocity = np.asarray(velocity, float).copy()
    out = np.empty((len(t), 3))
    for i in range(len(t)):
        out[i] = m.velocity
        if i + 1 < len(t):
            m.step(float(t[i + 1] - t[i]), velocity_sp=velocity_sp[i])
    return out


def step_response(axis: str, amplitude: float, duration: float, params: PX4Params | None = None,
                  *, dt: float = 0.005, seed: int | None = 0, drift: bool = False,
                  wind_mps: float = 0.0, altitude: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Velocity step from hover at ``altitude`` m: command ``amplitude`` m/s on ``axis`` ('x', 'y'
    or 'z', ENU) at t = 0 for ``duration`` s. Returns (t s, velocity on that axis m/s), sampled every
    ``dt``. The hover disturbance is off unless ``drift`` (a step test averages it out)."""
    idx = {"x": 0, "y": 1, "z": 2}[axis]
    par = params or PX4Params()
    if not drift:
        par = quiet(par)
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


def response_lag(axis: str, duration: float = 60.0, params: PX4Params | None = None, *,
                 seed: int = 0, dt: float = 0.01, max_lag: float = 2.0) -> float:
    """Lag (s) of the velocity behind a smooth random velocity command on ``axis`` ('x', 'y', 'z'):
    the shift that maximises the correlation between command and response. The command is a
    band-limited random signal (Ornstein-Uhlenbeck, 2 s correlation; std 1.5 m/s horizontally,
    0.7 m/s vertically), like what a trajectory follower sends; hover disturbances off."""
    idx = {"x": 0, "y": 1, "z": 2}[axis]
    par = quiet(params or PX4Params())
    rng = np.random.default_rng(seed)
    m = VehicleModel(par, position=(0.0, 0.0, 100.0), seed=seed)
    n = int(round(duration / dt))
    a = np.exp(-dt / 2.0)
    std = np.array([1.5, 1.5, 0.7])
    noise = rng.standard_normal((n, 3)) * std * np.sqrt(1.0 - a * a)
    cmd = np.zeros((n, 3))
    c = np.zeros(3)
    vel = np.empty(n)
    for i in range(n):
        c = a * c + noise[i]
        cmd[i] = c
        m.step(dt, velocity_sp=c)
        vel[i] = m.velocity[idx]
    u = cmd[:, idx]
    lags = np.arange(int(round(max_lag / dt)) + 1)
    corr = [np.corrcoef(u[: n - k], vel[k:])[0, 1] for k in lags]
    return float(lags[int(np.argmax(corr))] * dt)
