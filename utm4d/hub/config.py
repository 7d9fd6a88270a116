"""The hub's settings (:class:`HubConfig`) and the defaults behind them."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Mapping

from ..deconfliction import DEFAULT_CLEARANCE, DEFAULT_MIN_ALTITUDE
from ..kinematics import MIN_SEGMENT, DynamicLimits

# Tracking margin (m) added to the safety distance when resolving: what must stay >= delta is the
# flown distance. The paper's own flown 4D runs came to 8.8-9.3 m with delta = 10 m (section 4.2),
# i.e. up to 1.2 m lost. Our followers on the PX4-calibrated model (`utm4d track` on flightplans/
# uav0-2 and turn_climb, still air) stay within 0.93 m (feedforward) / 1.70 m (carrot) of the planned
# position at the same instant once past the start-up catch-up; both drones of a pair err, so 2 m
# (about twice the default follower's worst case). Raise it in wind; override with --margin.
DEFAULT_MARGIN = 2.0
DEFAULT_HORIZON = 60.0  # s
DEFAULT_TELEMETRY_PERIOD = 0.5  # s, >= 2 Hz
# speed a drone accepts in a revision, relative to its max_speed (drones built before 2026-12-24 took
# 5 % over; the hub now sends revisions within max_speed itself: utm4d.kinematics)
SPEED_SLACK = 1.05
# fraction of max_speed a segment the hub's splice makes (the return to the plan after the resolver's
# horizon, a retimed knot) may ask: a drone under a revision is often already behind (a take-off, a
# stall of its offboard loop) and its follower is capped at max_speed, so a revision asking all of it
# is never caught up. The ring (issue 25, 2026-12-25): its returns asked 5.07-5.48 m/s of a 5 m/s
# drone, slowed to exactly 5.00; on eight real PX4 ring4 ended 1.9 s behind and 2.9 m off its path
# at its last turn when the machine kept up, 7.3-10.4 m when it stalled for 1.7 s. A revision that
# would no longer separate its drones slowed to this is sent at max_speed (hub/cycle.py)
REVISION_SPEED_HEADROOM = 0.9
SLOT_TOLERANCE = 1.0  # s late on the ground past which a drone waits for a new take-off slot
SLOT_LEAD = 2.0  # s from the hub's decision to the take-off of a new slot
DEFAULT_RETENTION = 300.0  # s a drone that left (landed, disconnected) stays in the hub's memory
DEFAULT_CONFLICTS_KEPT = 10_000  # closed conflict records kept in memory (all of them are journalled)
DEFAULT_MAX_DECLARED_PRIORITY = 0  # cap on a drone's own priority when the authority gives none


@dataclass
class HubConfig:
    safety_distance: float = 50.0  # delta, m
    tau: float = 5.0  # s, monitoring period and waypoint spacing
    horizon: float = DEFAULT_HORIZON  # s
    cell: tuple[float, float, float] | None = None  # m; None: monitoring.cell_size default
    freeze: float | None = None  # s; waypoints closer in time are never moved; None: 2 tau
    margin: float = DEFAULT_MARGIN  # m
    # hysteresis (m): a pair is resolved when predicted below delta + margin - clearance, to
    # delta + margin + clearance, so that tracking noise after a revision causes no new one;
    # None: min(0.5 m, margin / 4), which keeps the trigger well above delta
    clearance: float | None = None
    direction: str = "joint"
    # ENU z band (m) revisions keep moved waypoints in; None: unbounded on that side
    min_altitude: float | None = DEFAULT_MIN_ALTITUDE
    max_altitude: float | None = None
    # "continuous": detect and resolve on the exact closest approach of the interpolated plans
    # (what is flown between waypoints); "waypoint": the paper's waypoint rule only.
    mode: str = "continuous"
    max_iterations: int = 100
    # s of computing the resolver may take per cycle (issue 26: the cycle's deadline; the pairs
    # still in loss then are left for the next cycle, reported); None: 0.6 tau
    cycle_budget: float | None = None
    telemetry_period: float = DEFAULT_TELEMETRY_PERIOD  # s, asked of the drones
    telemetry_stale: float = 2.0  # s; older samples no longer anchor the estimate
    register_timeout: float = 5.0  # s to send `register` after connecting
    send_queue: int = 64  # frames queued per connection before it is dropped as too slow
    journal_telemetry_period: float = 1.0  # s, downsampling of the telemetry journal
    # s the hub waits for the journal's commit before it answers `accepted` or sends revisions;
    # past it (or at once while the journal is failing) it answers / sends unjournalled (see
    # docs/reliability.md, "Journal faults"); None: min(1 s, tau / 4)
    journal_wait: float | None = None
    # -- faults, bad input and security (issue 6)
    lost_after: float = 3.0  # s without telemetry: the drone is lost (never revised, plan extrapolated)
    conformance_distance: float | None = None  # m off its (offset-shifted) plan; None: max(2 margin, delta / 2)
    conformance_offset: float | None = None  # s of |schedule offset|; None: 2 tau
    rate_limit: float = 20.0  # frames/s per connection (token bucket refill)
    rate_burst: int = 40  # bucket size; that many frames dropped in a row closes the link
    max_clock_skew: float = 30.0  # s between a telemetry `time` and the hub clock
    max_plan_lead: float = 86400.0  # s: a plan may start at most this far in the future
    read_token: str | None = None  # bearer token for the read API; None: open (loopback default)
    # -- authority and growth (issue 13)
    # a drone whose tokens entry gives no priority flies at min(declared, this)
    max_declared_priority: int = DEFAULT_MAX_DECLARED_PRIORITY
    retention: float = DEFAULT_RETENTION  # s after it left (plan over and link gone) a drone is forgotten
    conflicts_kept: int = DEFAULT_CONFLICTS_KEPT  # closed conflicts kept in memory for GET /conflicts
    # -- UAS geographical zones (issue 16): revisions keep this far from active prohibited zones
    # (outline, floor, ceiling), m; None: delta + margin
    zone_buffer: float | None = None
    # -- dynamic feasibility of revisions (issue 25): PX4 parameters by name that differ from PX4's
    # defaults (utm4d.kinematics.PX4_LIMIT_PARAMETERS: MPC_ACC_HOR, MPC_ACC_UP_MAX, MPC_ACC_DOWN_MAX,
    # MPC_JERK_AUTO, MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN) for the whole hub (Python API, no CLI option);
    # a drone's own, from the tokens file (`px4:`, hub.auth), go over these
    px4_limits: dict[str, float] = field(default_factory=dict)

    def dynamic_limits(self, max_speed: float, px4: Mapping[str, float] | None = None) -> DynamicLimits:
        """What a revision may ask of a drone of this max_speed (m/s): PX4's limits (utm4d.kinematics),
        the hub's ``px4_limits`` and then the drone's own ``px4`` (the authority's tokens file) over
        PX4's defaults; no segment shorter than a second, or than tau where the plans are sampled faster;
        a segment the revision makes within REVISION_SPEED_HEADROOM of max_speed."""
        params = {**self.px4_limits, **dict(px4 or {})}
        return replace(DynamicLimits.from_px4_params(max_speed, params), min_segment=min(MIN_SEGMENT, self.tau),
                       speed_headroom=REVISION_SPEED_HEADROOM)

    @property
    def cycle_budget_s(self) -> float:
        return 0.6 * self.tau if self.cycle_budget is None else float(self.cycle_budget)

    @property
    def clearance_m(self) -> float:
        return min(DEFAULT_CLEARANCE, 0.25 * self.margin) if self.clearance is None else float(self.clearance)

    @property
    def trigger_m(self) -> float:
        """The predicted distance (m) below which a pair is resolved (continuous mode)."""
        return self.safety_distance + self.margin - (self.clearance_m if self.mode == "continuous" else 0.0)

    @property
    def zone_buffer_m(self) -> float:
        return self.safety_distance + self.margin if self.zone_buffer is None else float(self.zone_buffer)

    @property
    def freeze_s(self) -> float:
        return 2.0 * self.tau if self.freeze is None else float(self.freeze)

    @property
    def conformance_distance_m(self) -> float:
        if self.conformance_distance is not None:
            return float(self.conformance_distance)
        return max(2.0 * self.margin, 0.5 * self.safety_distance)

    @property
    def conformance_offset_s(self) -> float:
        return 2.0 * self.tau if self.conformance_offset is None else float(self.conformance_offset)

    @property
    def journal_wait_s(self) -> float:
        return min(1.0, self.tau / 4.0) if self.journal_wait is None else float(self.journal_wait)
