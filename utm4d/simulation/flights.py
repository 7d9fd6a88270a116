"""Many drones flown at once in fast time: one follower law and one vehicle model, stepped together.

The flight loop of ``utm4d track`` (one drone, any follower) and of ``utm4d simulate`` (thousands,
the default ``trajectory`` follower's batch law :class:`utm4d.follower_batch.TrajectoryBatch`):
every drone appears holding its first waypoint ``hold`` s before its follower starts (as ``utm4d
fly`` does after arriving there), its follower flies its own prestart (a flying start) and then
the plan, and it is done once the plan is over, ``settle`` s have passed and it has arrived (or
``MAX_OVERTIME`` s later). Or (``entry="inflight"``, ``utm4d simulate``'s traffic already in the
air, as a fast-time simulator creates it) every drone enters at its plan's start (or late by its
take-off delay) at its first waypoint, already cruising along its first segment, and leaves once
past its last waypoint: no hold, flying start or settling outside the plans. Ticks lie on the plan clock's grid, t = k / rate_hz, as in ``utm4d
fly``: drones sharing a clock sample together. Positions are the vehicles' true ENU m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from ..follower import DEFAULT_FOLLOWER, DEFAULT_LOOKAHEAD, make_follower
from ..follower_batch import TrajectoryBatch
from ..generator import DEFAULT_SPACING
from ..px4_params import PX4Params
from ..vehicle_batch import VehicleBatch

ARRIVAL_TOLERANCE = 0.05  # m short of the final waypoint, along the last leg, that counts as arrived
ARRIVAL_RADIUS = 10.0  # m, and no further from it than this
REACHED_RADIUS = 1.0  # m from its final waypoint: a drone has arrived (its arrival time, against the schedule)
SETTLE_TIME = 5.0  # s flown after the last waypoint time (to see the finish and the hold)
LOG_MAX_DT = 0.1  # s, the log is at least 10 Hz whatever the follower rate
MAX_OVERTIME = 60.0  # s, extra flight allowed past the settle time for a drone not yet arrived
MIN_TIMING_SPEED = 0.5  # m/s: a plan slower than this tells nothing of lateness
PRESTART_HOLD = 4.0  # s each drone holds its first waypoint before its follower starts (as utm4d fly)

WAITING, HOLDING, FLYING, DONE = 0, 1, 2, 3  # phases
ENTRIES = ("hover", "inflight")  # how a drone enters: holding its first waypoint, or already flying


@dataclass
class Log:
    """One drone's flight: plan clock t (N,) s, true ENU position / velocity (N, 3), command (N, 3)."""

    t: list = field(default_factory=list)
    pos: list = field(default_factory=list)
    vel: list = field(default_factory=list)
    cmd: list = field(default_factory=list)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return (np.array(self.t, dtype=float), np.array(self.pos, dtype=float).reshape(-1, 3),
                np.array(self.vel, dtype=float).reshape(-1, 3), np.array(self.cmd, dtype=float).reshape(-1, 3))


def _last_leg(wp: np.ndarray) -> np.ndarray:
    """Unit direction (3,) of a plan's last leg of non-zero length (zeros if it has none)."""
    d = np.diff(wp[:, :3], axis=0)
    n = np.linalg.norm(d, axis=1)
    moving = np.flatnonzero(n > 1e-9)
    return d[moving[-1]] / n[moving[-1]] if moving.size else np.zeros(3)


class FlightBatch:
    """``plans`` (list of (m_i, 4) ENU m / s waypoints on one plan clock) flown together.

    ``max_speed`` (n,) m/s; ``follower`` by name (``trajectory``: the batch law, the others one
    object per drone); ``start_delay`` (n,) s a drone starts late (its follower then catches up on
    the plan clock); the vehicle: ``params`` (one PX4Params or one per drone), ``wind_mps``,
    ``wind_dir_deg``, ``noise_m`` (each scalar or (n,)), ``seed``, ``vehicle`` ("px4" or "ideal"),
    ``max_substep`` (s, the physics step), ``noise_period`` (s; None: the random processes at every
    substep, as the one-drone model; see :mod:`utm4d.vehicle_batch`); ``hold`` (s, or (n,)) each
    drone holds its first waypoint before its follower starts; ``entry`` "hover" (that hold and a
    flying start, as ``utm4d fly``) or "inflight" (see above). ``log``: keep every drone's full log (``utm4d track``);
    else the caller samples :attr:`position` as it goes."""

    def __init__(self, plans: Sequence[np.ndarray], max_speed: np.ndarray | float, *,
                 follower: str = DEFAULT_FOLLOWER, lookahead: float | None = None, rate_hz: float = 20.0,
                 params: PX4Params | Sequence[PX4Params] | None = None, wind_mps: Any = 0.0,
                 wind_dir_deg: Any = None, noise_m: Any = 0.0, seed: int | None = 0, vehicle: str = "px4",
                 hold: Any = PRESTART_HOLD, settle: float = SETTLE_TIME, start_delay: Any = 0.0,
                 max_substep: float | None = None, noise_period: float | None = None, log: bool = False,
                 entry: str = "hover", **follower_kw: Any):
        if vehicle not in ("px4", "ideal"):
            raise ValueError(f"unknown vehicle {vehicle!r} (px4 or ideal)")
        if entry not in ENTRIES:
            raise ValueError(f"unknown entry {entry!r} ({' or '.join(ENTRIES)})")
        self.entry = entry
        inflight = entry == "inflight"
        if inflight:
            if follower != "trajectory":
                raise ValueError("entry inflight needs the trajectory follower")
            hold, settle = 0.0, 0.0
            follower_kw = {**follower_kw, "inflight": True}
        if not rate_hz > 0:
            raise ValueError("rate_hz must be positive")
        self.plans = [np.asarray(w, dtype=float) for w in plans]
        n = self.n = len(self.plans)
        if n == 0:
            raise ValueError("no plans to fly")
        self.max_speed = np.broadcast_to(np.asarray(max_speed, dtype=float), (n,)).copy()
        self.follower = follower
        self.rate_hz = float(rate_hz)
        self.period = 1.0 / self.rate_hz
        if follower == "trajectory":
            kw = {k: v for k, v in follower_kw.items() if k not in ("spacing", "hold_gain")}
            self.law: TrajectoryBatch | None = TrajectoryBatch(self.plans, self.max_speed, rate_hz=self.rate_hz,
                                                               spacing=follower_kw.get("spacing", DEFAULT_SPACING), **kw)
            self.followers: list | None = None
            prestart = self.law.prestart
            if lookahead is not None and not lookahead > 0:
                raise ValueError("lookahead must be positive")
            self.lookahead = DEFAULT_LOOKAHEAD["trajectory"] if lookahead is None else float(lookahead)
        else:
            kw = dict(follower_kw)
            kw.setdefault("rate_hz", self.rate_hz)
            self.law = None
            self.followers = [make_follower(follower, w, float(v), lookahead, **kw)
                              for w, v in zip(self.plans, self.max_speed)]
            prestart = np.array([float(getattr(f, "prestart", 0.0)) for f in self.followers])
            self.lookahead = self.followers[0].lookahead
        delay = np.broadcast_to(np.asarray(start_delay, dtype=float), (n,))
        self.t0 = np.array([w[0, 3] for w in self.plans])
        self.t_end = np.array([w[-1, 3] for w in self.plans])
        p = self.period
        # the schedule on the plan clock's grid: follower from k_fly (its prestart), logged from
        # k_main (t >= t0), done after k_end (t >= t_end + settle) once arrived, at k_last at most
        # a late drone (start_delay > 0) is ready at its first waypoint that long after t0: no
        # flying start, it catches up from rest
        start = np.where(delay > 0, self.t0 + delay, self.t0 - prestart)
        self.k_fly = np.ceil(start / p - 1e-9).astype(np.int64)
        hold_s = np.broadcast_to(np.asarray(hold, dtype=float), (n,))
        self.k_hold = self.k_fly - np.round(np.maximum(hold_s, 0.0) / p).astype(np.int64)
        self.k_main = np.maximum(np.ceil(self.t0 / p - 1e-9).astype(np.int64), self.k_fly)
        n_steps = np.ceil((self.t_end + settle - self.t0) / p - 1e-9).astype(np.int64)
        self.k_end = self.k_main + n_steps
        self.k_last = self.k_end + int(math.ceil(MAX_OVERTIME / p))
        self.k = int(self.k_hold.min())
        self.hold_at = np.array([w[0, :3] for w in self.plans])
        self._goal = np.array([w[-1, :3] for w in self.plans])
        self._leg = np.array([_last_leg(w) for w in self.plans])
        self.vehicle = VehicleBatch(self.hold_at, params, wind_mps=wind_mps, wind_dir_deg=wind_dir_deg,
                                    noise_m=noise_m, seed=seed, ideal=(vehicle == "ideal"), noise_period=noise_period)
        if max_substep is not None:
            self.vehicle.MAX_SUBSTEP = float(max_substep)
        self.phase = np.full(n, WAITING, dtype=np.int8)
        self.finished_at = np.full(n, np.nan)  # plan clock s each drone was done
        self.arrived_at = np.full(n, np.nan)  # plan clock s each drone first came within REACHED_RADIUS of its goal
        self.last_command = np.zeros((n, 3))  # ENU m/s, each drone's last velocity command
        self.logs = [Log() for _ in range(n)] if log else None
        self.sub = max(1, int(math.ceil(self.period / LOG_MAX_DT - 1e-9)))
        self.meta = {"follower": follower, "rate_hz": self.rate_hz, "vehicle": vehicle, "seed": seed}

    # ---------------------------------------------------------------- state
    @property
    def t(self) -> float:
        """Plan clock (s) of the next tick."""
        return self.k * self.period

    @property
    def finished(self) -> bool:
        return bool((self.phase == DONE).all())

    @property
    def airborne(self) -> np.ndarray:
        """(n,) bool: drones that exist now (holding their start, flying their plan, not yet done)."""
        return (self.phase == HOLDING) | (self.phase == FLYING)

    @property
    def position(self) -> np.ndarray:
        """True positions (n, 3) ENU m."""
        return self.vehicle.position

    def revise(self, revised: dict[int, np.ndarray]) -> None:
        """New plans for some drones from the next tick on (a hub's revision, a swap)."""
        if not revised:
            return
        for i, w in revised.items():
            w = np.asarray(w, dtype=float)
            self.plans[i] = w
            if self.phase[i] == WAITING:  # not yet there: it will appear at the revised plan's start,
                self.hold_at[i] = w[0, :3]  # and (entering in flight) then, a ground hold moving it
                if self.entry == "inflight":
                    t0 = float(w[0, 3])
                    self.k_fly[i] = max(self.k_fly[i], int(math.ceil(t0 / self.period - 1e-9)))
                    self.k_hold[i] = self.k_fly[i]
                    self.k_main[i] = max(int(math.ceil(t0 / self.period - 1e-9)), self.k_fly[i])
                    self.t0[i] = t0
            self._goal[i] = w[-1, :3]
            self._leg[i] = _last_leg(w)
            # a revision may end later (a delay): the settling and the overtime move with its end
            later = int(math.ceil((float(w[-1, 3]) - self.t_end[i]) / self.period - 1e-9))
            self.t_end[i] = float(w[-1, 3])
            self.k_end[i] += later
            self.k_last[i] += later
        if self.law is not None:
            self.law.set_plans({i: self.plans[i] for i in revised})
        else:
            for i in revised:
                self.followers[i].set_plan(self.plans[i])

    def cancel(self, rows: np.ndarray) -> None:
        """Drones that will not fly (no clearance): done before they appear, never airborne."""
        rows = rows[self.phase[rows] == WAITING]
        self.phase[rows] = DONE

    def lateness(self, t: float, position: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """(m,) s each drone in ``rows`` is behind its plan at plan time ``t`` (> 0 late: the
        ``schedule_offset`` of the telemetry), from its ``position`` (m, 3) ENU m: the along-track
        error against the plan's reference over its scheduled speed (0 before the plan starts or
        where the plan hovers: nothing to tell)."""
        if self.law is None:
            return np.array([-float(self.followers[i].time_error) for i in rows])
        p_ref, v_ref, _ = self.law.reference(t, rows)
        speed = np.linalg.norm(v_ref, axis=1)
        moving = (speed > MIN_TIMING_SPEED) & (t >= self.t0[rows])
        along = ((position - p_ref) * v_ref).sum(axis=1) / np.where(moving, speed, 1.0)
        return np.where(moving, -along / np.where(moving, speed, 1.0), 0.0)

    # ---------------------------------------------------------------- one tick
    def tick(self) -> None:
        """Command every drone at plan time t and advance the vehicles one period."""
        k, t, n = self.k, self.t, self.n
        phase = self.phase
        phase[(phase == WAITING) & (self.k_hold <= k)] = HOLDING
        starting = (phase == HOLDING) & (self.k_fly <= k)
        phase[starting] = FLYING
        if self.entry == "inflight" and starting.any():
            rows = np.flatnonzero(starting)
            u, v, _ = self.law.start
            vel = u[rows] * v[rows][:, None]
            ff = self.law.drag[rows][:, None] * vel if self.law.acceleration else None  # as the law will send
            self.vehicle.enter(rows, self.hold_at[rows], vel, ff)
        fly = np.flatnonzero(phase == FLYING)
        v_sp = np.full((n, 3), np.nan)  # NaN rows: no velocity setpoint (a position hold)
        p_sp = self.hold_at.copy()
        a_sp = np.zeros((n, 3))
        if fly.size:
            mp, mv = self.vehicle.measured_position()[fly], self.vehicle.measured_velocity()[fly]
            if self.law is not None:
                v, p, a = self.law.command(t, mp, mv, fly)
                v_sp[fly], p_sp[fly] = v, p
                a_sp[fly] = np.nan_to_num(a, nan=0.0)
            else:
                for j, i in enumerate(fly):
                    f = self.followers[i]
                    v_sp[i] = np.asarray(f.command(t, mp[j], mv[j]), dtype=float)
                    ps = getattr(f, "position_setpoint", None)
                    acc = getattr(f, "acceleration_setpoint", None)
                    p_sp[i] = np.nan if ps is None else ps
                    a_sp[i] = 0.0 if acc is None else acc
            self.last_command[fly] = v_sp[fly]
        self.vehicle.command(v_sp, p_sp, a_sp, offboard=True)
        logged = np.flatnonzero((phase == FLYING) & (self.k_main <= k)) if self.logs is not None else ()
        h = self.period / self.sub
        for j in range(self.sub):
            for i in logged:
                lg = self.logs[i]
                lg.t.append(t + j * h)
                lg.pos.append(self.vehicle.position[i].copy())
                lg.vel.append(self.vehicle.velocity[i].copy())
                lg.cmd.append(self.last_command[i].copy())
            self.vehicle.run(h)
        self.k = k + 1
        # done: the plan over, settled and arrived, or out of overtime
        if fly.size:
            pos = self.vehicle.position[fly]
            to_go = ((self._goal[fly] - pos) * self._leg[fly]).sum(axis=1)
            gap = np.linalg.norm(self._goal[fly] - pos, axis=1)
            first = (gap <= REACHED_RADIUS) & np.isnan(self.arrived_at[fly]) & (self.k_main[fly] < self.k)
            self.arrived_at[fly[first]] = self.t
            near = gap <= ARRIVAL_RADIUS
            arrived = near & (to_go <= ARRIVAL_TOLERANCE)
            done = ((self.k_end[fly] <= self.k) & arrived) | (self.k_last[fly] <= self.k)
            if done.any():
                d = fly[done]
                phase[d] = DONE
                self.finished_at[d] = self.t
                self.hold_at[d] = self.vehicle.position[d]
                if self.logs is not None:  # the last state, as a flight log ends
                    for i in d:
                        if self.k_main[i] < self.k:
                            lg = self.logs[i]
                            lg.t.append(self.t)
                            lg.pos.append(self.vehicle.position[i].copy())
                            lg.vel.append(self.vehicle.velocity[i].copy())
                            lg.cmd.append(self.last_command[i].copy())

    def run(self, until: float | None = None) -> None:
        """Tick until every drone is done (or the plan clock reaches ``until`` s)."""
        while not self.finished and (until is None or self.t < until - 1e-9):
            self.tick()
