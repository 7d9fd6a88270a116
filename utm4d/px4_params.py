"""PX4's parameters, as the vehicle model uses them (ENU m, s): the PX4 multicopter position
control and SIH ones, named and defaulted as in PX4 v1.14+, plus the model's own calibrated terms.

Shared by the batch core (:mod:`utm4d.vehicle_batch`), the one-drone model
(:mod:`utm4d.vehicle_model`) and the mocked PX4 (:mod:`utm4d.mock_vehicle`). No I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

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


def with_params(items, params: PX4Params | None = None) -> PX4Params:
    """``params`` (default PX4's defaults) with ``NAME=VALUE`` texts applied (the sitl tools'
    ``--param``, parsed as every ``NAME=VALUE`` option is: :func:`utm4d.options.parse_number_options`);
    ValueError naming the text when it is not NAME=VALUE, NAME not a field or VALUE not a finite
    number."""
    values = parse_number_options("--param", items, lambda name: None if name in PX4Params.__dataclass_fields__
                                  else "not a utm4d.vehicle_model.PX4Params field")
    return replace(params if params is not None else PX4Params(), **values)


def quiet(params: PX4Params) -> PX4Params:
    """``params`` with the random terms off (disturbance, hold wander, EKF velocity drift): for
    step and replay tests, which compare the deterministic response."""
    return replace(params, DRIFT_ACC_XY=0.0, DRIFT_ACC_Z=0.0, HOLD_DRIFT_XY=0.0, HOLD_DRIFT_Z=0.0,
                   EKF_VEL_BIAS_E=0.0, EKF_VEL_BIAS_N=0.0, EKF_VEL_BIAS_Z=0.0)
