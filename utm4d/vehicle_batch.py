"""PX4-like multicopters under offboard control, many at once: column i of every array is drone i.

The one implementation of the vehicle model (ENU m, s; x east, y north, z up): the one-drone
:class:`utm4d.vehicle_model.VehicleModel` (``utm4d track``, the mocked PX4 of ``utm4d sim``) is
this core with one drone, and ``utm4d simulate`` steps thousands per call. The stages are those of
:mod:`utm4d.vehicle_model`'s docstring (dead time, PX4's position P loop and speed limits,
velocity PID on a latent, drifting velocity estimate, acceleration / tilt / jerk limits with
anti-windup, attitude and thrust lag, drag against mean wind and gusts, random disturbance, ground
at z = 0); every parameter may differ per drone (:class:`utm4d.px4_params.PX4Params`, one per
drone). Pure numerics, no I/O, no Python loop over drones.

Layout: states are (3, n) arrays inside (an axis is one contiguous row: the horizontal norms and
per-axis limits are cheap); the public ``position`` / ``velocity`` are (n, 3) views.

Random processes (hover disturbance, hold wander, gusts, GNSS error, the EKF's velocity drift; all
correlated over 1-10 s) advance with their exact discretisation: by default at every physics
substep, 18 standard normals per drone and substep from the batch's one generator (the scheme the
one-drone model was calibrated with: a batch of one draws exactly what it always drew); with
``noise_period`` (s, e.g. :data:`NOISE_PERIOD`, what ``utm4d simulate`` uses) every that many
seconds, one stream per process, held between updates: 10-20x fewer normals for a large batch,
the same statistics (over 20 seeds each follower's mean errors within 1 % of the per-substep
scheme's at 0.02 s; at 0.05 s, the follower period, ``predictive``'s were 7-11 % larger).
"""

from __future__ import annotations

import bisect
import math
from typing import Sequence

import numpy as np

from .px4_params import G, SETPOINT_LATENCY, PX4Params

NOISE_PERIOD = 0.02  # s between updates of the random processes in a large batch (shortest correlation 1 s)
_LEGACY_BLOCK = 512  # substeps of normals drawn per generator call in the per-substep scheme
_SLICES = {"hold": slice(0, 3), "drift": slice(3, 6), "gust": slice(6, 9), "gnss": slice(9, 12),
           "gnss_v": slice(12, 15), "ekf": slice(15, 18)}  # the per-substep scheme's 18 columns
_GROUPS = ("drift", "gust", "gnss", "gnss_v", "ekf", "hold")  # the random processes, one stream each
_NOISE_BLOCK = 4096  # standard normals per drone drawn per generator call (per process group)


class _Ring:
    """Time-stamped (3, n) rows of per-drone arrays, oldest first (all drones share the stamps): the
    latest row at or before a time, per drone, else the oldest (a dead-time or latency buffer)."""

    def __init__(self, n: int, fields: dict[str, tuple[tuple[int, ...], type]], capacity: int = 16):
        self.n = n
        self.t = np.full(capacity, np.inf)
        self.times = [math.inf] * capacity  # the same stamps as a list (bisect is cheaper on few rows)
        self.data = {k: np.zeros((capacity, *shape, n), dtype=dt) for k, (shape, dt) in fields.items()}
        self.lo = self.hi = 0
        self.version = 0  # bumped when rows move (a shift or a growth): cached indices are stale

    def push(self, t: float, **values: np.ndarray) -> None:
        if self.hi == self.t.shape[0]:
            if self.lo > 0:  # shift the live rows to the front
                k = self.hi - self.lo
                self.t[:k] = self.t[self.lo:self.hi]
                self.t[k:] = np.inf
                self.times[:k] = self.times[self.lo:self.hi]
                self.times[k:] = [math.inf] * (len(self.times) - k)
                for a in self.data.values():
                    a[:k] = a[self.lo:self.hi]
                self.lo, self.hi = 0, k
            else:  # all still needed: grow
                cap = 2 * self.t.shape[0]
                self.times += [math.inf] * (cap - self.t.shape[0])
                self.t = np.concatenate([self.t, np.full(cap - self.t.shape[0], np.inf)])
                self.data = {k: np.concatenate([a, np.zeros_like(a)]) for k, a in self.data.items()}
            self.version += 1
        i = self.hi
        self.t[i] = t
        self.times[i] = t
        for k, v in values.items():
            self.data[k][i] = v
        self.hi += 1

    def prune(self, t_min: float) -> None:
        """Forget rows no lookup at or after ``t_min`` needs (keeps the latest one at or before it)."""
        j = bisect.bisect_right(self.times, t_min, self.lo, self.hi) - 1
        if j > self.lo:
            self.lo = j

    def at(self, t: np.ndarray) -> np.ndarray:
        """Index (per drone, (n,)) of the latest row stamped at or before ``t`` ((n,) s)."""
        i = np.searchsorted(self.t[self.lo:self.hi], t, side="right") - 1
        return np.maximum(i, 0) + self.lo

    def at_one(self, t: float) -> int:
        """:meth:`at` for one time shared by all drones."""
        return max(bisect.bisect_right(self.times, t, self.lo, self.hi) - 1, self.lo)

    def last(self) -> int:
        return self.hi - 1


def _rows(params: Sequence[PX4Params], name: str) -> np.ndarray:
    return np.array([getattr(p, name) for p in params], dtype=float)


def _ou(tc: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation over h (s) of a unit Ornstein-Uhlenbeck process of correlation time tc."""
    a = np.exp(-h / tc)
    return a, np.sqrt(1.0 - a * a)


class VehicleBatch:
    """``n`` multicopters under PX4 offboard control; ``position``/``velocity`` (n, 3) ENU m, m/s
    are the true states, :meth:`measured_position`/:meth:`measured_velocity` what PX4's EKF reports.

    ``params``: one :class:`PX4Params` per drone (a spread of vehicles) or one for all.
    ``wind_mps`` (n,) m/s mean wind, blowing towards ``wind_dir_deg`` (n,) (ENU heading, 0 east;
    NaN or None: drawn from the seed), with gusts of GUST_INTENSITY x the mean; ``noise_m`` (n,) m,
    the GNSS position error's std. ``ideal``: the velocity follows the command at once (all drones).
    ``max_substep`` (s): the physics step (default MAX_SUBSTEP, 5 ms)."""

    MAX_SUBSTEP = 0.005  # s, internal integration step (step() subdivides longer dt)

    def __init__(self, positions: np.ndarray, params: PX4Params | Sequence[PX4Params] | None = None, *,
                 wind_mps: np.ndarray | float = 0.0, wind_dir_deg: np.ndarray | float | None = None,
                 noise_m: np.ndarray | float = 0.0, seed: int | None = None, ideal: bool = False,
                 max_substep: float | None = None, noise_period: float | None = None):
        pos = np.array(positions, dtype=float).reshape(-1, 3).T.copy()
        n = self.n = pos.shape[1]
        if max_substep is not None:
            if not max_substep > 0:
                raise ValueError("max_substep must be positive")
            self.MAX_SUBSTEP = float(max_substep)
        if noise_period is not None and not noise_period > 0:
            raise ValueError("noise_period must be positive (or None: every substep)")
        self.noise_period = noise_period
        self.ideal = bool(ideal)
        self.rng = np.random.default_rng(seed)
        pos[2] = np.maximum(pos[2], 0.0)
        self._pos = pos
        self._vel = np.zeros((3, n))
        self.time = 0.0
        self.on_ground = pos[2] <= 0.0
        self._grounded = bool(self.on_ground.any())
        self.noise_m = np.broadcast_to(np.asarray(noise_m, dtype=float), (n,)).copy()
        wind = np.broadcast_to(np.asarray(wind_mps, dtype=float), (n,)).copy()
        wdir = (np.full(n, np.nan) if wind_dir_deg is None
                else np.broadcast_to(np.asarray(wind_dir_deg, dtype=float), (n,)).copy())
        unset = np.isnan(wdir)
        direction = np.where(unset, self.rng.uniform(0.0, 2.0 * math.pi, size=n) if unset.any() else 0.0,
                             np.radians(np.where(unset, 0.0, wdir)))
        self._wind_mean = wind * np.stack([np.cos(direction), np.sin(direction), np.zeros(n)])
        self._wind_speed = np.abs(wind)
        self._axes = np.arange(3)[:, None]
        self._cols = np.arange(n)[None, :]
        self._xy = np.array([[1.0], [1.0], [0.0]])  # 1 on the horizontal axes
        self._z = np.array([[0.0], [0.0], [1.0]])
        self._zb = np.array([[False], [False], [True]])
        z3 = lambda: np.zeros((3, n))  # noqa: E731
        self._acc, self._acc_sp, self._vel_int, self._vdot = z3(), z3(), z3(), z3()
        self._drift, self._hold_off, self._gust = z3(), z3(), z3()
        self._gnss, self._gnss_v, self._vbias, self._vbias_rate = z3(), z3(), z3(), z3()
        self._wandering = False
        self._noise_t = 0.0  # model time of the last update of the random processes
        self._blocks: dict[str, list] = {}
        self._legacy, self._legacy_i, self._row = np.empty((0, n, 18)), 0, None
        # one stream per process group: turning one on (e.g. GNSS noise) leaves the others' draws alone
        self._streams = dict(zip(_GROUPS, (np.random.default_rng(s) for s in self.rng.bit_generator.seed_seq.spawn(len(_GROUPS)))))
        self.set_params(params)
        # velocity-estimate history (EST_DELAY_*), and the dead-time buffer of commands
        self._vhist = _Ring(n, {"ve": ((3,), float), "vdot": ((3,), float)})
        self._vhist.push(-math.inf, ve=0.0, vdot=0.0)
        self._cmds = _Ring(n, {"v": ((3,), float), "has_v": ((), bool), "p": ((3,), float),
                               "a": ((3,), float), "off": ((), bool)})
        self._hold = pos.copy()
        self._holding = np.ones(n, dtype=bool)
        self._cmds.push(-math.inf, v=0.0, has_v=False, p=pos, a=0.0, off=False)
        self._force = None

    # ---------------------------------------------------------------- parameters
    def set_params(self, params: PX4Params | Sequence[PX4Params] | None, row: int | None = None) -> None:
        """Every drone's parameters (one PX4Params for all, or one per drone), or drone ``row``'s
        alone; takes effect at the next substep."""
        if row is not None:
            rows = list(self._params)
            rows[row] = params or PX4Params()
            params = rows
        if params is None or isinstance(params, PX4Params):
            params = [params or PX4Params()] * self.n
        params = list(params)
        if len(params) != self.n:
            raise ValueError(f"params: {len(params)} given for {self.n} drones")
        self._params = params
        p = {name: _rows(params, name) for name in PX4Params.__dataclass_fields__}
        self._p = p
        n = self.n
        c3 = lambda a, b, c: np.stack([p[a], p[b], p[c]])  # noqa: E731
        self._kp3 = c3("MPC_XY_VEL_P_ACC", "MPC_XY_VEL_P_ACC", "MPC_Z_VEL_P_ACC")
        self._ki3 = c3("MPC_XY_VEL_I_ACC", "MPC_XY_VEL_I_ACC", "MPC_Z_VEL_I_ACC")
        self._kd3 = c3("MPC_XY_VEL_D_ACC", "MPC_XY_VEL_D_ACC", "MPC_Z_VEL_D_ACC")
        self._arw3 = c3("ARW_GAIN_XY", "ARW_GAIN_XY", "ARW_GAIN_Z")
        self._pgain3 = c3("MPC_XY_P", "MPC_XY_P", "MPC_Z_P")
        self._dead3 = c3("DEAD_TIME_XY", "DEAD_TIME_XY", "DEAD_TIME_Z")
        self._hold_std3 = c3("HOLD_DRIFT_XY", "HOLD_DRIFT_XY", "HOLD_DRIFT_Z")
        self._drift_std3 = c3("DRIFT_ACC_XY", "DRIFT_ACC_XY", "DRIFT_ACC_Z")
        self._vb_std3 = c3("EKF_VEL_BIAS_E", "EKF_VEL_BIAS_N", "EKF_VEL_BIAS_Z")
        g = p["GUST_INTENSITY"] * self._wind_speed
        self._gust_std3 = np.stack([g, g, 0.3 * g])
        self._gnss_std3 = np.stack([self.noise_m] * 3)
        self._gnss_vstd3 = self._gnss_std3 * p["GNSS_VEL_RATIO"]
        self._a_tilt = G * np.tan(np.radians(p["MPC_TILTMAX_AIR"]))
        self._k_drag = p["SIH_KDV"] / p["SIH_MASS"]
        self._second_order = p["EKF_VEL_BIAS_PERIOD"] > 0
        self._vmax = p["MPC_XY_VEL_MAX"]
        self._acc_hor = p["MPC_ACC_HOR_MAX"]
        self._vmax2, self._acc_hor2, self._a_tilt2 = self._vmax ** 2, self._acc_hor ** 2, self._a_tilt ** 2
        inf = np.full(n, np.inf)
        self._vel_lo3 = np.stack([-inf, -inf, -p["MPC_Z_VEL_MAX_DN"]])
        self._vel_hi3 = np.stack([inf, inf, p["MPC_Z_VEL_MAX_UP"]])
        self._acc_lo3 = np.stack([-inf, -inf, -p["MPC_ACC_DOWN_MAX"]])
        self._acc_hi3 = np.stack([inf, inf, p["MPC_ACC_UP_MAX"]])
        self._max_delay = float(max(p["DEAD_TIME_XY"].max(), p["DEAD_TIME_Z"].max()))
        self._max_est = float(max(p["EST_DELAY_XY"].max(), p["EST_DELAY_Z"].max()))
        self._uniform = all(q == params[0] for q in params[1:])
        self._dead_xy, self._dead_z = float(p["DEAD_TIME_XY"][0]), float(p["DEAD_TIME_Z"][0])
        self._est_xy, self._est_z = float(p["EST_DELAY_XY"][0]), float(p["EST_DELAY_Z"][0])
        # which random processes run at all (a group with a zero std everywhere draws nothing)
        self._gusty = bool(self._gust_std3.any())
        self._noisy = bool(self.noise_m.any())
        self._drifty = bool(self._drift_std3.any())
        self._biased = bool(self._vb_std3.any())
        self._coef: dict[float, dict] = {}
        self._noise_coef: dict[float, dict] = {}
        self._force = None

    @property
    def params(self) -> list[PX4Params]:
        return list(self._params)

    # ---------------------------------------------------------------- state (n, 3) views
    @property
    def position(self) -> np.ndarray:
        """True positions, (n, 3) ENU m (a view; assign to move drones)."""
        return self._pos.T

    @position.setter
    def position(self, value: np.ndarray) -> None:
        self._pos = np.array(value, dtype=float).reshape(self.n, 3).T.copy()

    @property
    def velocity(self) -> np.ndarray:
        """True velocities, (n, 3) ENU m/s."""
        return self._vel.T

    @velocity.setter
    def velocity(self, value: np.ndarray) -> None:
        self._vel = np.array(value, dtype=float).reshape(self.n, 3).T.copy()

    @property
    def wind_mean(self) -> np.ndarray:
        """Mean wind, (n, 3) ENU m/s."""
        return self._wind_mean.T

    @property
    def wind(self) -> np.ndarray:
        """Current air velocity (mean + gusts), (n, 3) ENU m/s."""
        return (self._wind_mean + self._gust).T

    def measured_position(self) -> np.ndarray:
        """Positions as GNSS/EKF report them: true + correlated error of std ``noise_m``, (n, 3) ENU m."""
        return (self._pos + self._gnss).T

    @property
    def velocity_estimate_drift(self) -> np.ndarray:
        """The EKF velocity estimates' drift from the position estimates' rate (EKF_VEL_BIAS_*), (n, 3) ENU m/s."""
        return self._vbias.T.copy()

    def measured_velocity(self) -> np.ndarray:
        """Velocities as the EKF reports them: true + drift + GNSS error, (n, 3) ENU m/s."""
        return (self._vel + self._vbias + self._gnss_v).T

    # ---------------------------------------------------------------- commands and stepping
    def enter(self, rows: np.ndarray, position: np.ndarray, velocity: np.ndarray,
              feedforward: np.ndarray | None = None) -> None:
        """Drones ``rows`` (m,) at ``position`` (m, 3) ENU m in steady flight at ``velocity`` (m, 3) ENU
        m/s from now on, under an acceleration feed-forward ``feedforward`` (m, 3) m/s^2 (default 0;
        the integrator holds the rest of the thrust against the drag) (a fast-time
        simulation's traffic entering in the air): velocity, its estimate history and the
        controller's integrator, acceleration and its setpoint as after a long cruise at it
        (thrust against the drag of the mean air speed), and a velocity command in force for the
        past dead time (not the hold they were under)."""
        rows = np.asarray(rows, dtype=np.int64)
        if rows.size == 0:
            return
        v = np.asarray(velocity, dtype=float).reshape(-1, 3).T  # (3, m)
        self._pos[:, rows] = np.asarray(position, dtype=float).reshape(-1, 3).T
        a = self._k_drag[rows] * (v - self._wind_mean[:, rows])
        self._vel[:, rows] = v
        self._vdot[:, rows] = 0.0
        for arr in (self._acc_sp, self._acc):
            arr[:, rows] = a
        ff = 0.0 if feedforward is None else np.asarray(feedforward, dtype=float).reshape(-1, 3).T
        self._vel_int[:, rows] = a - ff
        self._vhist.data["ve"][:, :, rows] = v + self._vbias[:, rows]
        self._vhist.data["vdot"][:, :, rows] = 0.0
        d = self._cmds.data
        d["v"][:, :, rows] = v
        d["has_v"][:, rows] = True
        d["p"][:, :, rows] = np.nan
        d["a"][:, :, rows] = 0.0
        d["off"][:, rows] = True
        self._holding[rows] = False
        self._force = None

    def command(self, velocity_sp: np.ndarray | None = None, position_sp: np.ndarray | None = None,
                acceleration_sp: np.ndarray | None = None, offboard: np.ndarray | bool | None = None,
                hold: np.ndarray | None = None) -> None:
        """Set every drone's setpoint from now on (see :meth:`step`); ``hold`` (n,) bool: those
        drones hold the position where their hold began (PX4's hold, not offboard)."""
        n = self.n
        if velocity_sp is None:
            has_v, v = np.zeros(n, dtype=bool), np.zeros((3, n))
        else:  # a drone whose row is all NaN has no velocity setpoint (a position-only one)
            v = np.asarray(velocity_sp, dtype=float).reshape(n, 3).T
            has_v = ~np.isnan(v).all(axis=0)
            v = np.nan_to_num(v, nan=0.0)
        p = np.full((3, n), np.nan) if position_sp is None else np.array(position_sp, dtype=float).reshape(n, 3).T
        a = np.zeros((3, n)) if acceleration_sp is None else np.nan_to_num(
            np.asarray(acceleration_sp, dtype=float).reshape(n, 3).T, nan=0.0)
        if offboard is None:
            offboard = position_sp is None
        off = np.broadcast_to(np.asarray(offboard, dtype=bool), (n,)).copy()
        h = np.zeros(n, dtype=bool) if hold is None else np.asarray(hold, dtype=bool).reshape(n).copy()
        if velocity_sp is None and position_sp is None:
            h[:] = True
        if h.any():  # hold: latch the position where the hold began
            start = h & ~self._holding
            if start.any():
                self._hold = np.where(start, self._pos, self._hold)
            p = np.where(h, self._hold, p)
            v = np.where(h, 0.0, v)
            has_v &= ~h
            off &= ~h
        self._holding = h
        c = self._cmds
        i = c.last()
        d = c.data
        if (np.array_equal(d["has_v"][i], has_v) and np.array_equal(d["v"][i], v)
                and np.array_equal(d["p"][i], p, equal_nan=True) and np.array_equal(d["a"][i], a)
                and np.array_equal(d["off"][i], off)):
            return
        c.push(self.time, v=v, has_v=has_v, p=p, a=a, off=off)

    def step(self, dt: float, velocity_sp: np.ndarray | None = None, position_sp: np.ndarray | None = None,
             acceleration_sp: np.ndarray | None = None, offboard: np.ndarray | bool | None = None,
             hold: np.ndarray | None = None) -> None:
        """Advance by ``dt`` s under velocity setpoints (n, 3) ENU m/s and/or position setpoints
        (n, 3) ENU m (both: position with velocity feed-forward, as PX4 does; a NaN position
        component: that channel not position-controlled; neither: hold). ``acceleration_sp``: feed-
        forward (ENU m/s^2). ``offboard``: offboard setpoints skip PX4's auto-mode smoothing
        (MPC_ACC_HOR_MAX / MPC_JERK_MAX); default True for velocity-only setpoints."""
        if dt <= 0:
            return
        self.command(velocity_sp, position_sp, acceleration_sp, offboard, hold)
        self.run(dt)

    def run(self, dt: float) -> None:
        """Advance by ``dt`` s under the setpoints in force."""
        if dt <= 0:
            return
        k = max(1, math.ceil(dt / self.MAX_SUBSTEP - 1e-9))
        h = dt / k
        for _ in range(k):
            self._substep(h)

    # ---------------------------------------------------------------- internals
    def _coefficients(self, h: float) -> dict[str, np.ndarray]:
        """Physics constants for a substep of h s."""
        c = self._coef.get(h)
        if c is None:
            p = self._p
            f_xy = 1.0 - np.exp(-h / p["ATT_TAU_XY"])
            f_z = 1.0 - np.exp(-h / p["THR_TAU_Z"])
            dj = p["MPC_JERK_MAX"] * h
            roll = G * np.radians(p["MC_ROLLRATE_MAX"]) * h
            # jerk limits: under position control MPC_JERK_MAX; offboard only how fast the tilt can
            # change horizontally (MC_ROLLRATE_MAX), none on thrust
            c = {"f3": np.stack([f_xy, f_xy, f_z]), "dj_on": np.stack([dj, dj, dj]),
                 "dj_off": np.stack([roll, roll, np.full(self.n, np.inf)])}
            self._coef[h] = c
        return c

    def _normals(self, group: str) -> np.ndarray:
        """(3, n) standard normals for one process group: this substep's columns of the per-substep
        scheme, or the group's own stream, drawn in blocks."""
        if self.noise_period is None:
            return self._row[:, _SLICES[group]].T
        b = self._blocks.get(group)
        if b is None or b[1] >= b[0].shape[0]:
            k = max(1, _NOISE_BLOCK // max(1, self.n // 16))
            b = self._blocks[group] = [self._streams[group].standard_normal((k, 3, self.n)), 0]
        b[1] += 1
        return b[0][b[1] - 1]

    def _update_noise(self, dt: float) -> None:
        """Advance the random processes by dt s (exact OU steps; the EKF drift's second-order one
        by semi-implicit Euler). On the ground: no disturbance, the drift frozen."""
        key = round(dt, 9)
        c = self._noise_coef.get(key)
        p = self._p
        if c is None:
            if len(self._noise_coef) > 64:
                self._noise_coef.clear()
            a = 1.0 / p["EKF_VEL_BIAS_TC"]  # d'' + 2a d' + w0^2 d = q w, var(d) = q^2 / (4 a w0^2)
            period = np.where(self._second_order, p["EKF_VEL_BIAS_PERIOD"], 1.0)
            w0sq = (2.0 * math.pi / period) ** 2 + a * a
            (a_dr, b_dr), (a_ho, b_ho), (a_gu, b_gu), (a_gn, b_gn), (a_vb, b_vb) = (
                _ou(p[k], dt) for k in ("DRIFT_TC", "HOLD_DRIFT_TC", "GUST_TC", "GNSS_TC", "EKF_VEL_BIAS_TC"))
            c = self._noise_coef[key] = {
                "a_dr": a_dr, "bs_dr": b_dr * self._drift_std3, "a_ho": a_ho, "bs_ho": b_ho * self._hold_std3,
                "a_gu": a_gu, "bs_gu": b_gu * self._gust_std3, "a_gn": a_gn, "bs_gn": b_gn * self._gnss_std3,
                "bs_gnv": b_gn * self._gnss_vstd3, "damp": -2.0 * a * dt, "spring": -w0sq * dt,
                "qs": 2.0 * np.sqrt(a * w0sq * dt) * self._vb_std3, "a_vb": a_vb, "bs_vb": b_vb * self._vb_std3}
        air = ~self.on_ground
        grounded = self._grounded
        if self._drifty and not self.ideal:
            dr = c["a_dr"] * self._drift + c["bs_dr"] * self._normals("drift")
            self._drift = np.where(air, dr, 0.0) if grounded else dr
        if self._gusty and not self.ideal:
            self._gust = c["a_gu"] * self._gust + c["bs_gu"] * self._normals("gust")
        if self._noisy:
            self._gnss = c["a_gn"] * self._gnss + c["bs_gn"] * self._normals("gnss")
            self._gnss_v = c["a_gn"] * self._gnss_v + c["bs_gnv"] * self._normals("gnss_v")
        if self._biased and not self.ideal:  # (an instant vehicle has no estimator to drift)
            w = self._normals("ekf")
            vb, vr = self._vbias, self._vbias_rate
            so = self._second_order
            vr2 = vr + (c["damp"] * vr + c["spring"] * vb + c["qs"] * w)
            vb2 = np.where(so, vb + dt * vr2, c["a_vb"] * vb + c["bs_vb"] * w)
            if grounded:
                vr2, vb2 = np.where(air, vr2, vr), np.where(air, vb2, vb)
            self._vbias_rate, self._vbias = np.where(so, vr2, vr), vb2
        f = self._force[1] if self._force is not None else None
        if f is not None and not self.ideal and not f["hold_free_all"]:  # the held point wanders
            free = f["hold_free"] | self.on_ground
            m = p["HOLD_DRIFT_MAX"]
            upd = np.clip(c["a_ho"] * self._hold_off + c["bs_ho"] * self._normals("hold"), -m, m)
            self._hold_off = np.where(f["pos3"] & ~free, upd, 0.0)
            self._wandering = True

    def _in_force(self, h: float) -> dict[str, np.ndarray]:
        """The commands in force now (after the dead times), per drone: the horizontal channel's
        row for x, y and the vertical one's for z, and what follows from them (cached until a
        dead time passes another command)."""
        c, p = self._cmds, self._p
        if self.ideal:
            c.prune(self.time)
            i_xy = i_z = c.last()
            key = (c.version, h, i_xy, i_z)
        else:
            c.prune(self.time - self._max_delay)
            if self._uniform:
                i_xy, i_z = c.at_one(self.time - self._dead_xy), c.at_one(self.time - self._dead_z)
                key = (c.version, h, i_xy, i_z)
            else:
                i_xy, i_z = c.at(self.time - p["DEAD_TIME_XY"]), c.at(self.time - p["DEAD_TIME_Z"])
                key = (c.version, h, i_xy.tobytes(), i_z.tobytes())
        got = self._force
        if got is not None and got[0] == key:
            return got[1]
        d = c.data
        if isinstance(i_xy, int):
            i3 = np.array([[i_xy], [i_xy], [i_z]])
        else:
            i3 = np.stack([i_xy, i_xy, i_z])
        ax, cols = self._axes, self._cols
        v3, p3, a3 = d["v"][i3, ax, cols], d["p"][i3, ax, cols], d["a"][i3, ax, cols]
        off = d["off"][i3[0], cols[0]]
        hv3 = d["has_v"][i3, cols]
        set3 = ~np.isnan(p3)
        pos_xy = set3[0] & set3[1]
        pos3 = np.stack([pos_xy, pos_xy, set3[2]])
        # a trajectory setpoint (position + velocity, offboard) reaches PX4 after the link's latency
        # only: the rest of the dead time is in PX4's response, which does not make the position
        # target stale (the target moved on with its velocity meanwhile)
        lead3 = np.maximum(np.where(off & hv3, self._dead3 - SETPOINT_LATENCY, 0.0), 0.0)
        co = self._coefficients(h)
        dj3 = np.where(off, co["dj_off"], co["dj_on"])
        hold_free = ~pos3.any(axis=0) | off
        f = {"v3": v3, "p3": np.where(pos3, p3, 0.0), "a3": a3, "pos3": pos3, "vlead3": v3 * lead3,
             "any_pos": bool(pos3.any()), "hold_free": hold_free, "hold_free_all": bool(hold_free.all()),
             "dj3": dj3, "ndj3": -dj3, "cap_hor": ~off}
        self._force = (key, f)
        return f

    def _substep(self, h: float) -> None:
        f = self._in_force(h)
        if self.noise_period is None:  # every substep, 18 normals a drone
            if self._legacy_i >= self._legacy.shape[0]:
                self._legacy = self.rng.standard_normal((_LEGACY_BLOCK, self.n, 18))
                self._legacy_i = 0
            self._row = self._legacy[self._legacy_i]
            self._legacy_i += 1
            self._update_noise(h)
        elif self.time - self._noise_t >= self.noise_period * (1.0 - 1e-9):
            dt = min(self.time - self._noise_t, 10.0 * self.noise_period)
            self._update_noise(dt)
            self._noise_t = self.time
        co = self._coefficients(h)
        pos, vel = self._pos, self._vel
        # wander of the held point: only under position control, in the air, from 0 on each hold
        ho = self._hold_off
        if self._wandering and (self.ideal or f["hold_free_all"]):
            self._hold_off = ho = np.zeros((3, self.n))
            self._wandering = False
        # velocity setpoint: feed-forward + position P loop, then PX4's speed limits
        s = f["v3"]
        if f["any_pos"]:
            s = s + np.where(f["pos3"], self._pgain3 * (f["p3"] + f["vlead3"] + ho - pos), 0.0)
        over = s[0] * s[0] + s[1] * s[1] > self._vmax2  # squared norms: no hypot on the way
        if over.any():
            nrm = np.hypot(s[0], s[1])
            s = s * (np.where(over, self._vmax / np.where(over, nrm, 1.0), 1.0) * self._xy + self._z)
        s = np.minimum(self._vel_hi3, np.maximum(self._vel_lo3, s))
        if self.ideal:
            vel = s
        else:
            vel = self._dynamics(h, s, vel, co, f)
        pos = pos + vel * h
        # ground at z = 0: cannot go below, no sliding, integrators of a landed PX4 reset
        landed = (pos[2] <= 0.0) & (vel[2] <= 0.0)
        self._grounded = bool(landed.any())
        if self._grounded:
            pos[2] = np.where(landed, 0.0, pos[2])
            vel = np.where(landed, 0.0, vel)
            self._acc = np.where(landed, 0.0, self._acc)
            self._acc_sp = np.where(landed, np.maximum(self._acc_sp, 0.0) * self._z, self._acc_sp)
            self._vel_int = np.where(landed, np.maximum(self._vel_int, 0.0) * self._z, self._vel_int)
        self.on_ground = landed
        self._pos, self._vel = pos, vel
        self.time += h

    def _dynamics(self, h: float, vsp: np.ndarray, vel: np.ndarray, co: dict, f: dict) -> np.ndarray:
        """Velocity PID -> acc/jerk limits -> attitude/thrust lag -> rigid body with drag; the new
        true velocities (3, n) ENU m/s. Offboard setpoints skip MPC_ACC_HOR_MAX / MPC_JERK_MAX."""
        # the controller sees the velocity estimate (and its derivative) EST_DELAY_* late
        hist = self._vhist
        hist.prune(self.time - self._max_est)
        hist.push(self.time, ve=vel + self._vbias, vdot=self._vdot)
        if self._uniform:
            e_xy, e_z = hist.at_one(self.time - self._est_xy), hist.at_one(self.time - self._est_z)
            d = hist.data
            if e_xy == e_z:
                ve, de = d["ve"][e_xy], d["vdot"][e_xy]
            else:
                ve = np.concatenate([d["ve"][e_xy][:2], d["ve"][e_z][2:]])
                de = np.concatenate([d["vdot"][e_xy][:2], d["vdot"][e_z][2:]])
        else:
            e_xy, e_z = hist.at(self.time - self._p["EST_DELAY_XY"]), hist.at(self.time - self._p["EST_DELAY_Z"])
            e3 = np.stack([e_xy, e_xy, e_z])
            ve = hist.data["ve"][e3, self._axes, self._cols]
            de = hist.data["vdot"][e3, self._axes, self._cols]
        vi = self._vel_int
        err = vsp - ve
        acc_des = self._kp3 * err + vi - self._kd3 * de + f["a3"]
        # Under position control (hold, takeoff, land: PX4's auto flight tasks) MPC_ACC_HOR_MAX caps
        # the transient (P + D) part horizontally; offboard setpoints reach the velocity controller
        # without it (PX4-Autopilot #27612, #18033): there only the tilt limit and the attitude rate
        # limit bound the acceleration (see utm4d.vehicle_model)
        t = acc_des - vi
        cut_hor = (t[0] * t[0] + t[1] * t[1] > self._acc_hor2) & f["cap_hor"]
        if cut_hor.any():
            nrm = np.hypot(t[0], t[1])
            t = t * (np.where(cut_hor, self._acc_hor / np.where(cut_hor, nrm, 1.0), 1.0) * self._xy + self._z)
        cap = vi + t  # after the P-part cap, before the limits
        a_tilt = self._a_tilt
        cap2 = cap[0] * cap[0] + cap[1] * cap[1]
        tilt = cap2 > self._a_tilt2
        lim = cap
        if tilt.any():
            nrm = np.sqrt(cap2)
            lim = cap * (np.where(tilt, a_tilt / np.where(tilt, nrm, 1.0), 1.0) * self._xy + self._z)
        lim = np.minimum(self._acc_hi3, np.maximum(self._acc_lo3, lim))
        # jerk limit on the acceleration setpoint
        asp = self._acc_sp + np.minimum(f["dj3"], np.maximum(f["ndj3"], lim - self._acc_sp))
        self._acc_sp = asp
        # anti-windup: the integrator sees the error the capped P part stands for, minus PX4's
        # tracking term (ARW_GAIN / P) * the acceleration the tilt/thrust and jerk limits cut off.
        # Horizontally against the acceleration the thrust produces, tilt x collective thrust
        # (1 + a_up / g): a thrust below hover also cuts it; it winds back only when the produced
        # one is the smaller (PositionControl::_velocityControl)
        lift = (asp[2] / G) * self._xy + 1.0
        prod = asp * lift
        short = cap2 > prod[0] * prod[0] + prod[1] * prod[1]
        cut = np.where(short | self._zb, cap - prod, 0.0)
        vi = vi + self._ki3 * (err - ((acc_des - cap) + self._arw3 * cut) / self._kp3) * h
        tilt = vi[0] * vi[0] + vi[1] * vi[1] > self._a_tilt2
        if tilt.any():
            nrm = np.hypot(vi[0], vi[1])
            vi = vi * (np.where(tilt, a_tilt / np.where(tilt, nrm, 1.0), 1.0) * self._xy + self._z)
        self._vel_int = np.minimum(self._acc_hi3, np.maximum(self._acc_lo3, vi))
        # attitude / thrust first-order lag
        acc = self._acc = self._acc + (asp - self._acc) * co["f3"]
        # rigid body: thrust/tilt acceleration + linear drag against the air (SIH, mean wind +
        # gusts) + the random disturbance
        lift = (acc[2] / G) * self._xy + 1.0
        vdot = acc * lift - self._k_drag * (vel - self._wind_mean - self._gust) + self._drift
        if self._grounded:  # landed: only thrust above hover lifts it off (not gusts)
            vdot = np.where(self.on_ground & (acc[2] <= 0.0), 0.0, vdot)
        self._vdot = vdot
        return vel + vdot * h
