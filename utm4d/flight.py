"""``utm4d fly``: one drone flies one 4D plan through MAVSDK offboard velocity control.

Sequence (paper Fig. 4, air segment): wait for a healthy, armable vehicle; arm; take off; fly to
the first waypoint in offboard position mode; wait for the plan's start (``start`` in the plan or
``--start-at``, a shared wall clock for several drones); run the 4D follower at 20 Hz on the
vehicle's NED telemetry converted to the plan's ENU frame, sending ``set_velocity_ned``; hold and
land at the end. The log and the metrics are those of ``utm4d track`` (:mod:`utm4d.tracking`).

Hooks for the hub (``--hub``, through :func:`utm4d.hub_client.flight_link`): ``plan_updates`` is an ``asyncio.Queue`` of
revised waypoint arrays (n, 4) in the plan's ENU frame, applied mid-flight with
``Follower.set_plan``; ``on_sample`` is called (synchronously, must not block) with every
:class:`FlightSample`.

Stopping: setting ``stop`` (the CLI sets it on SIGINT / SIGTERM) leaves offboard into hold and
lands. Link loss: said once, then retried for ``link_loss_timeout_s``; on reconnection the flight
resumes (the vehicle is taken back from its failsafe hold) or, if the plan is over, lands.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from typing import Any, Callable

import numpy as np

from .follower import DEFAULT_FOLLOWER, make_follower, parse_follower_options
from .tracking import SETTLE_TIME, FlightLog, metrics
from .vehicle_link import DEFAULT_CONNECT, LinkLost, VehicleError, VehicleLink, VehicleTimeout

log = logging.getLogger("utm4d.fly")

FOLLOWER_RATE_HZ = 20.0
TELEMETRY_STALE_S = 1.0  # s without position telemetry = link lost
# m, "at the first waypoint" before the plan may start. PX4 holding a position wanders +-0.5-1 m
# (the mock: vehicle_model HOLD_DRIFT_MAX 1 m per axis), so a tighter radius can stay unmet for
# tens of seconds; the follower starts from wherever the drone is within it.
ARRIVE_RADIUS_M = 2.0
MIN_TAKEOFF_ALT_M = 2.0  # m above home
RECOVERY_WINDOW_S = 3.0  # s after a link loss in which a non-offboard mode is the vehicle's failsafe
# fly --hub (the hub-clearance part): exit code when the hub did not clear the plan, and the plan's
# start when none is given (a take-off away: the hub clears a plan at its times)
EXIT_NO_CLEARANCE = 4
HUB_START_LEAD_S = 30.0

__all__ = ["fly", "FlightResult", "FlightSample", "parse_start_at", "VehicleTimeout", "VehicleError"]


@dataclass
class FlightSample:
    """One follower step: plan clock ``t`` (s), ENU position (m), velocity and command (m/s),
    the follower's ``time_error`` (scheduled time of the closest point minus now, s; negative =
    behind schedule) and ``epoch`` (UNIX time of plan t = 0, s)."""

    plan_id: str
    t: float
    position: np.ndarray
    velocity: np.ndarray
    command: np.ndarray
    time_error: float
    epoch: float


@dataclass
class FlightResult:
    """``status``: completed | interrupted | link_lost | aborted."""

    plan_id: str
    status: str
    log: FlightLog
    waypoints: np.ndarray
    metrics: dict[str, Any] | None = None
    message: str = ""
    events: list[str] = field(default_factory=list)

    @property
    def exit_code(self) -> int:
        return 0 if self.status in ("completed", "interrupted") else 1


def parse_start_at(text: str | None, now: datetime | None = None) -> datetime | None:
    """``+SECONDS`` (from now) or an ISO 8601 instant (``Z`` or an offset; naive = UTC)."""
    if text is None:
        return None
    now = now or datetime.now(timezone.utc)
    s = text.strip()
    if s.startswith("+"):
        try:
            sec = float(s[1:])
        except ValueError:
            raise ValueError(f"--start-at: expected +SECONDS or an ISO time, got {text!r}") from None
        if not math.isfinite(sec) or sec < 0:
            raise ValueError(f"--start-at: seconds must be finite and >= 0, got {text!r}")
        return now + timedelta(seconds=sec)
    try:
        dt = datetime.fromisoformat(s.replace("Z", "+00:00"))
    except ValueError:
        raise ValueError(f"--start-at: expected +SECONDS or an ISO time, got {text!r}") from None
    return dt if dt.tzinfo is not None else dt.replace(tzinfo=timezone.utc)


def _wall_to_loop(when: datetime, loop: asyncio.AbstractEventLoop) -> float:
    """A wall-clock instant as event-loop time (s)."""
    return loop.time() + (when.timestamp() - time.time())


class _Flight:
    """State of one flight; :func:`fly` owns it."""

    def __init__(self, plan: Any, link: VehicleLink, *, follower: str, lookahead: float | None,
                 start: datetime | None, rate_hz: float, settle_s: float,
                 plan_updates: "asyncio.Queue[np.ndarray] | None",
                 on_sample: Callable[[FlightSample], Any] | None, link_loss_timeout_s: float,
                 follower_options: dict[str, Any] | None = None,
                 on_event: Callable[[str], Any] | None = None):
        self.plan = plan
        self.on_event = on_event
        self.follower_options = dict(follower_options or {})
        self.link = link
        self.waypoints = np.asarray(plan.waypoints, dtype=float)
        self.follower_name = follower
        self.lookahead = lookahead
        self.start = start
        self.rate_hz = rate_hz
        self.settle_s = settle_s
        self.plan_updates = plan_updates
        self.on_sample = on_sample
        self.link_loss_timeout_s = link_loss_timeout_s
        self.rows: list[tuple[float, ...]] = []
        self.events: list[str] = []
        self.frame = None
        self.airborne = False
        self.follower = None

    def event(self, text: str, level: int = logging.INFO) -> None:
        log.log(level, "%s: %s", self.link.name, text)
        self.events.append(text)
        if self.on_event is not None:  # e.g. utm4d.progress.FlightStatus (must not block)
            self.on_event(text)

    # ------------------------------------------------------------------ phases
    async def run(self) -> str:
        link, wp = self.link, self.waypoints
        loop = asyncio.get_running_loop()
        self.frame = link.frame(self.plan.origin)
        t0, t_end = float(wp[0, 3]), float(wp[-1, 3])
        start_loop = _wall_to_loop(self.start, loop) if self.start is not None else None
        if start_loop is not None and start_loop + t_end < loop.time():
            raise VehicleError(f"{link.name}: plan {self.plan.id} ended at "
                               f"{(self.start + timedelta(seconds=t_end)).isoformat()}, before now")
        first_ned = self.frame.enu_to_ned(wp[0, :3])
        alt = max(MIN_TAKEOFF_ALT_M, float(link.home_down() - first_ned[2]))  # m above home
        await link.arm()
        self.airborne = True
        self.event("armed")
        await link.takeoff(alt)
        self.event(f"took off to {alt:.1f} m")
        here = link.telemetry.position_ned.copy()
        await link.start_offboard_position(here)
        await link.set_position_ned(first_ned)
        dist = float(np.linalg.norm(first_ned - here))
        self.event(f"offboard: to the first waypoint ({dist:.1f} m away)")
        t = link.telemetry
        await link.wait_for(lambda: t.position_ned is not None
                            and np.linalg.norm(t.position_ned - first_ned) < ARRIVE_RADIUS_M
                            and np.linalg.norm(t.velocity_ned) < 0.5, 30.0 + dist / 1.0,
                            "arrival at the first waypoint")
        kw: dict[str, Any] = {"rate_hz": self.rate_hz}  # make_follower drops it for those without
        kw.update(self.follower_options)
        self.follower = make_follower(self.follower_name, wp, self.plan.max_speed, self.lookahead, **kw)
        # a follower with a ``prestart`` (s) holds the first waypoint itself that long before t0
        # (its own hold is tighter than PX4's, and its reference may start moving before t0)
        prestart = float(getattr(self.follower, "prestart", 0.0))
        if start_loop is None:  # no start given: the plan starts now (after the follower's prestart)
            start_loop = loop.time() + prestart - t0
        wait = start_loop + t0 - loop.time()
        over_for = loop.time() - (start_loop + t_end)  # s since the schedule ended
        if over_for > 0:  # take-off outlasted the whole schedule
            raise VehicleError(f"{link.name}: plan {self.plan.id} ended {over_for:.1f} s before the drone "
                               f"reached its first waypoint: not flown (start it later)")
        if wait > 0:
            self.event(f"at the first waypoint; plan {self.plan.id} starts in {wait:.1f} s")
            await asyncio.sleep(max(0.0, wait - prestart))
        elif wait < -0.5:
            self.event(f"at the first waypoint {-wait:.1f} s late", logging.WARNING)
        self.event(f"following plan {self.plan.id} with {self.follower_name} at {self.rate_hz:g} Hz")
        status = await self._follow(start_loop, t_end, t0)
        return status

    async def _follow(self, start_loop: float, t_end: float, t0: float) -> str:
        """The follower loop until the plan's end + settle; logs and reports samples from t0 on."""
        link, frame, f = self.link, self.frame, self.follower
        assert frame is not None and f is not None
        loop = asyncio.get_running_loop()
        period = 1.0 / self.rate_hz
        # ticks on the plan clock's grid (t = k / rate): drones sharing a clock sample together
        tick = start_loop + math.ceil((loop.time() - start_loop) / period - 1e-9) * period
        tel = link.telemetry
        lost_since: float | None = None
        recovering_until = -math.inf
        epoch = time.time() - (loop.time() - start_loop)
        left_offboard_since: float | None = None
        while True:
            now = loop.time()
            t = now - start_loop
            # -- link health
            age = now - tel.stamp
            if age > TELEMETRY_STALE_S:
                if lost_since is None:
                    lost_since = now - age
                    self.event(f"link lost: no telemetry for {age:.1f} s; retrying for up to "
                               f"{self.link_loss_timeout_s:g} s", logging.WARNING)
                if now - lost_since > self.link_loss_timeout_s:
                    raise LinkLost(f"{link.name}: link lost for more than {self.link_loss_timeout_s:g} s")
            elif lost_since is not None:
                self.event(f"link back after {now - lost_since:.1f} s")
                lost_since = None
                if t > t_end + self.settle_s:
                    self.event("plan over: landing")
                    return "completed"
                # the mode arrives with the next 1 Hz HEARTBEAT: a failsafe hold seen within
                # RECOVERY_WINDOW_S is ours to undo
                recovering_until = now + RECOVERY_WINDOW_S
                left_offboard_since = None
            if lost_since is None:
                if tel.flight_mode != "OFFBOARD" and now < recovering_until:
                    await self._resume_offboard()
                    recovering_until = -math.inf
                # -- someone else took the vehicle (mode change without a link loss)
                if tel.flight_mode != "OFFBOARD":
                    left_offboard_since = left_offboard_since or now
                    if now - left_offboard_since > 2.5:  # > 2 heartbeats: not a stale report
                        self.event(f"vehicle left offboard (mode {tel.flight_mode}): stopping", logging.WARNING)
                        return "aborted"
                else:
                    left_offboard_since = None
                # -- plan revisions from the hub
                if self.plan_updates is not None:
                    while not self.plan_updates.empty():
                        new = np.asarray(self.plan_updates.get_nowait(), dtype=float)
                        try:
                            f.set_plan(new)
                        except Exception as e:  # a bad revision must not end the flight
                            self.event(f"plan revision refused ({e}): keeping the current plan",
                                       logging.WARNING)
                            continue
                        self.waypoints = new
                        t_end = float(new[-1, 3])
                        self.event(f"plan revised: {new.shape[0]} waypoints, ends at {t_end:g} s")
                # -- one follower step
                p = frame.ned_to_enu(tel.position_ned)
                v = frame.vel_ned_to_enu(tel.velocity_ned)
                cmd = np.asarray(f.command(t, p, v), dtype=float)
                pos_sp = getattr(f, "position_setpoint", None)
                if pos_sp is None:
                    await link.set_velocity_ned(frame.vel_enu_to_ned(cmd))
                else:  # a trajectory setpoint: PX4's position loop closes on board
                    acc = getattr(f, "acceleration_setpoint", None)
                    await link.set_position_velocity_ned(
                        frame.enu_to_ned(pos_sp), frame.vel_enu_to_ned(cmd),
                        None if acc is None else frame.vel_enu_to_ned(acc))
                if t < t0 - 1e-9:  # holding the first waypoint before the plan starts
                    pass
                else:
                    self.rows.append((t, *p, *v, *cmd))
                if self.on_sample is not None and t >= t0 - 1e-9:
                    self.on_sample(FlightSample(self.plan.id, t, p, v, cmd, float(f.time_error), epoch))
                if t >= t_end + self.settle_s:
                    return "completed"
            tick += period
            delay = tick - loop.time()
            if delay < -period:  # fell behind (a stalled loop): skip the missed ticks, no burst
                tick += math.ceil(-delay / period) * period
                delay = tick - loop.time()
            await asyncio.sleep(max(0.0, delay))

    async def _resume_offboard(self) -> None:
        self.event("taking the vehicle back into offboard")
        try:
            await self.link.set_velocity_ned(np.zeros(3))
            await self.link.start_offboard()
        except (VehicleError, asyncio.TimeoutError) as e:
            self.event(f"could not resume offboard: {e}", logging.WARNING)

    def flight_log(self) -> FlightLog:
        meta = {"follower": self.follower_name, "rate_hz": self.rate_hz, "vehicle": "mavsdk",
                "max_speed": self.plan.max_speed,
                "lookahead": getattr(self.follower, "lookahead", self.lookahead)}
        if self.follower_options:
            meta["follower_options"] = dict(self.follower_options)
        if not self.rows:
            z = np.empty((0, 3))
            return FlightLog(np.empty(0), z, z.copy(), z.copy(), meta)
        return FlightLog.from_rows(self.rows, **meta)


async def fly(plan: Any, connect: str = DEFAULT_CONNECT, *, follower: str = DEFAULT_FOLLOWER,
              lookahead: float | None = None, start_at: datetime | str | None = None,
              rate_hz: float = FOLLOWER_RATE_HZ, settle_s: float = SETTLE_TIME,
              connect_timeout_s: float = 30.0, link_loss_timeout_s: float = 30.0,
              stop: asyncio.Event | None = None,
              plan_updates: "asyncio.Queue[np.ndarray] | None" = None,
              on_sample: Callable[[FlightSample], Any] | None = None,
              drones_in_process: int = 1, name: str | None = None,
              follower_options: dict[str, Any] | None = None,
              on_event: Callable[[str], Any] | None = None) -> FlightResult:
    """Fly ``plan`` (a :class:`utm4d.plans.Plan`) on the vehicle at ``connect``.

    Raises :class:`VehicleTimeout` when no healthy, armable vehicle shows up within
    ``connect_timeout_s`` and :class:`VehicleError` when the vehicle refuses a step before the
    plan begins; otherwise returns a :class:`FlightResult` (also after ``stop`` or a link loss).
    ``start_at``: datetime or ``+SECONDS`` / ISO text; default ``plan.start``, else as soon as
    the drone is at the first waypoint. Several flights may run at once in one event loop
    (pass ``drones_in_process`` so MAVSDK's executor is sized for them). ``follower_options``: extra
    keyword arguments of the follower (e.g. ``{"cruise_speed": 2.7}`` for ``constant``).
    ``on_event``: called with the text of every flight event (armed, took off, ..., landed).
    """
    start = parse_start_at(start_at) if isinstance(start_at, str) else start_at
    if start is None:
        start = plan.start
    if start is not None and start.tzinfo is None:
        start = start.replace(tzinfo=timezone.utc)
    stop = stop or asyncio.Event()
    link = VehicleLink(connect, name=name or f"fly {plan.id}")
    flight = _Flight(plan, link, follower=follower, lookahead=lookahead, start=start, rate_hz=rate_hz,
                     settle_s=settle_s, plan_updates=plan_updates, on_sample=on_sample,
                     link_loss_timeout_s=link_loss_timeout_s, follower_options=follower_options,
                     on_event=on_event)
    status, message = "completed", ""
    try:
        connect_task = asyncio.create_task(link.connect(connect_timeout_s, drones_in_process=drones_in_process))
        if not await _race(connect_task, stop):
            return FlightResult(plan.id, "interrupted", flight.flight_log(), flight.waypoints,
                                message="interrupted before the vehicle was found")
        mission = asyncio.create_task(flight.run(), name=f"fly-{plan.id}")
        try:
            if await _race(mission, stop):
                status = mission.result()
            else:
                status = "interrupted"
                flight.event("stop requested: hold, land")
        except LinkLost as e:
            status, message = "link_lost", str(e)
            flight.event(message, logging.ERROR)
        except (VehicleError, asyncio.TimeoutError) as e:
            message = str(e) or f"{link.name}: the vehicle did not get there in time"
            flight.event(message, logging.ERROR)
            if flight.airborne:
                await _hold_and_land(flight)
            if not flight.rows:  # failed before the plan began: the caller gets the error
                raise VehicleError(message) from None
            status = "aborted"
        except Exception:  # a bug: still bring the vehicle down before reporting it
            log.exception("%s: flight failed", link.name)
            if flight.airborne:
                await _hold_and_land(flight)
            raise
        if status in ("completed", "interrupted") and flight.airborne:
            await _hold_and_land(flight)
        log_ = flight.flight_log()
        m = metrics(log_, flight.waypoints) if log_.t.shape[0] >= 2 else None
        return FlightResult(plan.id, status, log_, flight.waypoints, m, message, flight.events)
    finally:
        await link.close()


async def _race(task: asyncio.Task, stop: asyncio.Event) -> bool:
    """Await ``task`` unless ``stop`` is set first (then cancel and await it). True = finished;
    the task's exception, if any, propagates."""
    stopper = asyncio.create_task(stop.wait())
    try:
        await asyncio.wait({task, stopper}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        stopper.cancel()
        try:
            await stopper
        except asyncio.CancelledError:
            pass
    if task.done():
        task.result()  # re-raise
        return True
    task.cancel()
    try:
        await task
    except asyncio.CancelledError:
        pass
    return False


async def _hold_and_land(flight: _Flight) -> None:
    link = flight.link
    try:
        await link.hold()
        flight.event("hold; landing")
        await link.land()
        flight.event("landed and disarmed")
    except (VehicleError, asyncio.TimeoutError) as e:
        flight.event(f"landing not confirmed: {e}", logging.WARNING)


# ---------------------------------------------------------------------------------------------- CLI


def setup_logging(level: str = "info") -> None:
    """Timestamped one-line log records on stderr (stdout stays for the metrics / JSON)."""
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), stream=sys.stderr,
                        format="%(asctime)s %(name)s %(message)s", datefmt="%H:%M:%S")
    from mavsdk import logging as mavsdk_logging

    levels = {0: logging.DEBUG, 1: logging.INFO, 2: logging.WARNING, 3: logging.ERROR}
    mavsdk_log = logging.getLogger("mavsdk")

    def route(lvl, message, file, line) -> bool:  # called on MAVSDK's threads
        mavsdk_log.log(levels.get(int(lvl), logging.INFO), "%s", message)
        return True  # instead of MAVSDK's own coloured stderr lines

    mavsdk_logging.log_subscribe(route)


def cli_fly(args: Any, plan: Any) -> int:
    """``utm4d fly``: options already parsed; raises ValueError for bad option values."""
    from . import tracking

    if args.lookahead is not None and not args.lookahead > 0:
        raise ValueError(f"--lookahead: must be positive, got {args.lookahead:g}")
    if not args.connect_timeout > 0:
        raise ValueError(f"--connect-timeout: must be positive, got {args.connect_timeout:g}")
    options = parse_follower_options(args.follower, getattr(args, "follower_option", None))
    token = getattr(args, "token", None) or os.environ.get("UTM4D_TOKEN")
    if args.hub is not None:
        from .hub_client import drone_link_url

        drone_link_url(args.hub)  # ValueError on a bad URL
        if not token:
            raise ValueError("--hub: needs --token TOKEN or UTM4D_TOKEN (the operator runs "
                             "`utm4d serve --add-drone ID` to make one)")
    from .hub_client import DEFAULT_CLEARANCE_TIMEOUT, NoClearance

    start = parse_start_at(args.start_at)
    clearance_timeout = getattr(args, "clearance_timeout", None)
    clearance_timeout = DEFAULT_CLEARANCE_TIMEOUT if clearance_timeout is None else clearance_timeout
    if not clearance_timeout > 0:
        raise ValueError(f"--clearance-timeout: must be positive, got {clearance_timeout:g}")
    if args.hub is not None and start is None and plan.start is None:
        # the hub clears a plan at its times, before take-off: give it a start a take-off away
        start = datetime.now(timezone.utc) + timedelta(seconds=HUB_START_LEAD_S)
        log.info("--hub: no start given: plan %s starts at %s (in %g s; --start-at to choose)", plan.id,
                 start.isoformat(timespec="seconds"), HUB_START_LEAD_S)
    setup_logging(args.log_level)
    from . import progress

    known_start = start or plan.start
    status = progress.FlightStatus(plan.id, float(plan.waypoints[-1, 3]),
                                   known_start.timestamp() if known_start is not None else None)
    line = progress.StatusLine(sys.stderr, every=getattr(args, "status_every", None) or progress.DEFAULT_EVERY)
    progress.route_logging(line)

    async def main() -> FlightResult:
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        try:
            async with progress.ticker(line, status.text):
                if args.hub is None:
                    return await fly(plan, args.connect, follower=args.follower, lookahead=args.lookahead,
                                     start_at=start, connect_timeout_s=args.connect_timeout, stop=stop,
                                     on_sample=status.on_sample, on_event=status.on_event,
                                     follower_options=options)
                from .hub_client import flight_link

                # no take-off before the hub has cleared (accepted) the plan: NoClearance otherwise
                async with flight_link(args.hub, plan, token, start, clearance_timeout) as hooks:
                    def on_sample(s: FlightSample) -> None:
                        hooks["on_sample"](s)
                        status.on_sample(s)

                    return await fly(plan, args.connect, follower=args.follower, lookahead=args.lookahead,
                                     start_at=start, connect_timeout_s=args.connect_timeout, stop=stop,
                                     plan_updates=hooks["plan_updates"], on_sample=on_sample,
                                     on_event=status.on_event, follower_options=options)
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)

    try:
        result = asyncio.run(main())
    except NoClearance as e:
        print(f"utm4d: error: {e}", file=sys.stderr)
        return EXIT_NO_CLEARANCE
    except VehicleTimeout as e:
        print(f"utm4d: error: {e}", file=sys.stderr)
        return 3
    except VehicleError as e:
        print(f"utm4d: error: {e}", file=sys.stderr)
        return 1
    m = dict(result.metrics or {})
    if args.log and result.log.t.shape[0]:
        tracking.write_log_csv(result.log, args.log)
    if args.plot and result.log.t.shape[0] >= 2:
        tracking.plot_flight(result.log, result.waypoints, args.plot, prefix=plan.id)
    if args.json:
        json.dump({"plan": plan.id, "status": result.status, "message": result.message, **m}, sys.stdout,
                  separators=(",", ":"))
        sys.stdout.write("\n")
    else:
        print(f"plan {plan.id}: {result.status}" + (f" ({result.message})" if result.message else "")
              + f"; follower {args.follower}, connect {args.connect}")
        if m:
            print(tracking.format_metrics(m))
    if result.status == "link_lost":
        print(f"utm4d: error: {result.message}", file=sys.stderr)
    return result.exit_code
