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

The numerics are :class:`utm4d.vehicle_batch.VehicleBatch` (many drones at once); this module's
:class:`VehicleModel` is that core with one row, so ``utm4d track``, the mocked PX4 and
``utm4d simulate`` fly one vehicle model. Gravity is taken as perfectly compensated (hover thrust known), so accelerations are relative to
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

import numpy as np

from .px4_params import G, PX4_PARAMETERS, SETPOINT_LATENCY, PX4Params, quiet, with_params
from .vehicle_batch import VehicleBatch

__all__ = ["G", "PX4_PARAMETERS", "SETPOINT_LATENCY", "PX4Params", "VehicleModel", "quiet", "with_params",
           "replay_commands", "step_response", "step_metrics", "response_lag"]


def _row(x) -> np.ndarray | None:
    return None if x is None else np.asarray(x, dtype=float).reshape(1, 3)


class VehicleModel:
    """Multicopter under PX4 offboard velocity control, ENU frame (x east, y north, z up), metres:
    the batch core (:class:`utm4d.vehicle_batch.VehicleBatch`) with one row.

    ``position`` / ``velocity`` are the true state (numpy (3,) arrays, may be assigned);
    :meth:`measured_position` adds the GNSS error. Gust strength is fixed at creation."""

    MAX_SUBSTEP = VehicleBatch.MAX_SUBSTEP  # s, internal integration step (step() subdivides longer dt)

    def __init__(self, params: PX4Params | None = None, *, position=(0.0, 0.0, 0.0),
                 wind_mps: float = 0.0, noise_m: float = 0.0, seed: int | None = None,
                 ideal: bool = False, wind_dir_deg: float | None = None):
        """``wind_mps``: mean horizontal wind speed (m/s), blowing *towards* ``wind_dir_deg``
        (ENU heading, 0 = east, 90 = north; drawn from the seed when None), with gusts of
        GUST_INTENSITY * wind_mps std. ``noise_m``: std of the GNSS position error (m)."""
        self.batch = VehicleBatch(np.asarray(position, dtype=float).reshape(1, 3), params or PX4Params(),
                                  wind_mps=wind_mps, wind_dir_deg=wind_dir_deg, noise_m=noise_m, seed=seed,
                                  ideal=ideal)
        self.ideal = bool(ideal)
        self.noise_m = float(noise_m)

    # ---------------------------------------------------------------- state
    @property
    def position(self) -> np.ndarray:
        return self.batch.position[0].copy()

    @position.setter
    def position(self, value) -> None:
        self.batch.position = np.asarray(value, dtype=float).reshape(1, 3)

    @property
    def velocity(self) -> np.ndarray:
        return self.batch.velocity[0].copy()

    @velocity.setter
    def velocity(self, value) -> None:
        self.batch.velocity = np.asarray(value, dtype=float).reshape(1, 3)

    @property
    def time(self) -> float:
        """s of model time since creation."""
        return self.batch.time

    @property
    def on_ground(self) -> bool:
        return bool(self.batch.on_ground[0])

    @property
    def params(self) -> PX4Params:
        """The PX4 parameters; assigning a new PX4Params (e.g. on PARAM_SET) takes effect at once."""
        return self.batch.params[0]

    @params.setter
    def params(self, value: PX4Params) -> None:
        self.batch.set_params(value)

    @property
    def wind_mean(self) -> np.ndarray:
        return self.batch.wind_mean[0].copy()

    @property
    def wind(self) -> np.ndarray:
        """Current air velocity (mean + gusts), ENU m/s."""
        return self.batch.wind[0]

    def measured_position(self) -> np.ndarray:
        """Position as GNSS/EKF reports it: true + correlated error of std ``noise_m``, ENU m."""
        return self.batch.measured_position()[0]

    @property
    def velocity_estimate_drift(self) -> np.ndarray:
        """The EKF velocity estimate's drift from the position estimate's rate now (EKF_VEL_BIAS_*),
        ENU m/s: what :meth:`measured_velocity` adds to the true velocity besides the GNSS error."""
        return self.batch.velocity_estimate_drift[0]

    def measured_velocity(self) -> np.ndarray:
        """Velocity as the EKF reports it: true + its drift from the position estimate's rate
        (EKF_VEL_BIAS_*, what PX4's velocity loop tracks) + the GNSS error, ENU m/s."""
        return self.batch.measured_velocity()[0]

    # ---------------------------------------------------------------- stepping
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
        self.batch.step(dt, _row(velocity_sp), _row(position_sp), _row(acceleration_sp), offboard)

    def advance(self, duration: float, velocity_sp=None, position_sp=None, dt: float = 0.005,
                acceleration_sp=None, offboard: bool | None = None) -> None:
        """Fixed internal steps (integration faster than real time)."""
        for _ in range(int(round(duration / dt))):
            self.step(dt, velocity_sp, position_sp, acceleration_sp, offboard)


# ---------------------------------------------------------------- characterisation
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
