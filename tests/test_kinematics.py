"""Dynamic feasibility of revisions (issue 25): ``utm4d.kinematics`` and the hub's splice on the ring.

Fast and deterministic: pure numpy, and the hub's own cycle (``monitoring_cycle``) run every tau on
the ring of ``flightplans/ring.yaml`` with drones that fly their plans with a seeded tracking error.
"""

from __future__ import annotations

import numpy as np
import pytest

from utm4d.hub.config import HubConfig
from utm4d.hub.cycle import DroneSnapshot, monitoring_cycle
from utm4d.kinematics import DynamicLimits, Infeasible, make_feasible, profile, traffic_over_limits, violations
from utm4d.monitoring import detect_continuous
from utm4d.plans import Traffic, position_at
from utm4d.scenarios import ring_plans

pytestmark = pytest.mark.cpu(2)

LIM = DynamicLimits(max_speed=5.0)


def line(points, times) -> np.ndarray:
    return np.column_stack([np.asarray(points, dtype=float), np.asarray(times, dtype=float)])


def test_profile_is_the_finite_difference_of_the_segments():
    wp = line([[0, 0, 0], [10, 0, 0], [10, 10, 0], [10, 10, 5]], [0, 2, 4, 9])
    pr = profile(wp)
    np.testing.assert_allclose(pr.speed, [5, 5, 1])
    np.testing.assert_allclose(pr.acc[0], [-2.5, 2.5, 0])  # (0,5,0) - (5,0,0) over 2 s
    np.testing.assert_allclose(pr.acc[1], [0, -5 / 3.5, 1 / 3.5])
    assert pr.jerk[0] == pytest.approx(np.linalg.norm(pr.acc[1] - pr.acc[0]) / 2)


def test_defaults_are_px4s_and_a_drone_may_set_its_own():
    assert (LIM.max_acc_hor, LIM.max_acc_up, LIM.max_acc_down, LIM.max_jerk) == (3.0, 4.0, 3.0, 4.0)
    own = DynamicLimits.from_px4_params(8.0, {"MPC_ACC_HOR": 2.0, "MPC_JERK_AUTO": 1.5})
    assert (own.max_speed, own.max_acc_hor, own.max_jerk, own.max_acc_up) == (8.0, 2.0, 1.5, 4.0)
    with pytest.raises(ValueError, match="max_acc_hor"):
        DynamicLimits(5.0, max_acc_hor=0.0)


def test_over_speed_is_slowed_and_the_delay_caught_up_as_soon_as_it_can_be():
    # 6 m/s for 5 s after t_from (max 5): 1 s late at t = 10; the next segment (2 m/s) has room
    wp = line([[0, 0, 0], [10, 0, 0], [40, 0, 0], [50, 0, 0], [100, 0, 0]], [0, 5, 10, 15, 25])
    out = make_feasible(wp, 5.0, LIM)
    np.testing.assert_allclose(out[:, :3], wp[:, :3])
    np.testing.assert_allclose(out[:, 3], [0, 5, 11, 15, 25])  # 30 m at 5 m/s, then back on time
    assert profile(out).speed.max() <= 5.0 + 1e-9
    assert violations(out, LIM, 5.0) == []


def test_the_plan_up_to_t_from_is_kept_exactly_even_when_it_is_fast():
    wp = line([[0, 0, 0], [30, 0, 0], [40, 0, 0], [50, 0, 0]], [0, 5, 10, 15])  # 6 m/s before t_from
    out = make_feasible(wp, 5.0, LIM)
    np.testing.assert_array_equal(out[:2], wp[:2])


def test_slivers_after_t_from_are_merged_but_the_plans_own_knots_stay():
    ref = line([[0, 0, 0], [20, 0, 0], [40, 0, 0], [60, 0, 0]], [0, 5, 10, 15])
    # a splice sample 0.2 s after the plan knot at 10 s (the old splice made such 0.08-0.33 s segments)
    rev = line([[0, 0, 0], [20, 0, 0], [40, 2, 0], [40.8, 2.1, 0], [60, 0, 0]], [0, 5, 10, 10.2, 15])
    assert any("lasts 0.20 s" in v for v in violations(rev, LIM, 5.0, ref))
    out = make_feasible(rev, 5.0, LIM, reference=ref)
    assert 10.0 in out[:, 3] and 10.2 not in out[:, 3]
    assert np.diff(out[:, 3]).min() >= 1.0
    assert violations(out, LIM, 5.0, ref) == []


def test_a_sharp_knot_is_smoothed_and_what_cannot_be_is_infeasible_with_the_reason():
    ref = line([[0, 0, 0], [20, 0, 0], [40, 0, 0], [60, 0, 0], [80, 0, 0]], [0, 5, 10, 15, 20])
    spike = ref.copy()
    spike[2, 1] = 12.0  # 12 m aside at one knot, 5 s segments: 0.96 m/s^2 at its peak, within
    assert violations(spike, LIM, 5.0, ref) == []
    fast = line([[0, 0, 0], [4, 0, 0], [4, 4, 0], [4, 6, 0], [4, 8, 0], [4, 30, 0]], [0, 1, 2, 3, 4, 10])
    assert violations(fast, LIM, 1.0)  # 90 degrees at 4 m/s in 1 s segments: 5.7 m/s^2
    with pytest.raises(Infeasible, match=r"knot 1 \(1.00 s\)"):  # the splice knot itself cannot move
        make_feasible(fast, 1.0, LIM)
    zig = ref.copy()
    zig[2:4, 1] = [8.0, -8.0]
    zig[:, 3] = [0, 5, 7, 9, 20]  # 16 m across in 2 s between two movable knots
    assert violations(zig, LIM, 5.0, ref)
    out = make_feasible(zig, 5.0, LIM, reference=ref)
    assert violations(out, LIM, 5.0, ref) == []
    np.testing.assert_array_equal(out[:2], zig[:2])


# --------------------------------------------------------------------- the hub's splice on the ring


def fly_ring_through_cycles(seed: int, cfg: HubConfig):
    """The hub's cycle every tau on the ring: each drone registers before the start and flies its
    current plan with a schedule offset and a position error (seeded). Returns every revision
    (hub time, drone, the plan it replaced, the revision), each drone's last plan as flown (hub
    time: shifted by its offset) and every pair a cycle reported unresolved (drone indices)."""
    rng = np.random.default_rng(seed)
    plans = [p.waypoints.copy() for p in ring_plans()]
    offset = rng.uniform(-0.5, 0.5, len(plans))
    revisions, reported = [], set()
    for step in range(-4, 12):
        now = 5.0 * step
        snaps = []
        for k, wp in enumerate(plans):
            flying = now >= wp[0, 3] + offset[k]
            anchor = position_at(wp, now - offset[k]) + rng.normal(0.0, 0.5, 3) if flying else None
            snaps.append(DroneSnapshot(f"ring{k}", k, 5.0, wp, float(offset[k]), anchor, True))
        res = monitoring_cycle(snaps, now, cfg)
        for k, wp in res.revised.items():
            revisions.append((now, snaps[k].id, plans[k], wp))
            plans[k] = wp
        assert res.over_limits == []  # every revision within PX4's limits (none sent over them)
        reported.update(res.unresolved)
        reported.update((a, b) for a, b, _, _ in res.continuous)
    return revisions, [wp + np.array([0.0, 0.0, 0.0, o]) for wp, o in zip(plans, offset)], reported


@pytest.mark.parametrize("seed", range(8))
def test_every_revision_the_hub_sends_on_the_ring_is_feasible_and_no_loss_goes_unreported(seed):
    """Before 2026-12-24 these revisions asked up to 5.30 m/s of a 5 m/s drone, with 0.08 s
    segments (the splice's samples beside plan knots)."""
    cfg = HubConfig(safety_distance=10.0, tau=5.0, horizon=60.0, margin=2.0)
    revisions, plans, reported = fly_ring_through_cycles(seed, cfg)
    assert len(revisions) >= 7  # every drone but ring7 (the highest priority) gives way
    for now, drone, before, wp in revisions:
        boundary = now + cfg.freeze_s + 0.5  # the freeze window, in plan time (offsets within 0.5 s)
        assert violations(wp, cfg.dynamic_limits(5.0), boundary, before) == [], (seed, now, drone)
        assert profile(wp).speed.max() <= 5.0 * (1 + 1e-6), (seed, now, drone)
        kept = before[:, 3] <= now + cfg.freeze_s - 0.5
        np.testing.assert_array_equal(wp[: int(kept.sum())], before[kept])  # the freeze window holds
    # the plans flown in the end, on the hub clock: every pair closer than delta + margin / 2 is one
    # the hub said it left (on seed 1 the resolver leaves ring3 boxed in by ring4 and ring7 at
    # 9.17 m, as the code before feasible splices did: issue 26's ground, reported, not hidden).
    # The hub sees anchors 0.5 m (sigma) off the plans, so a pair a fraction under its trigger
    # (delta + margin - clearance) may look above it: seed 2 leaves ring0 and ring5 at 11.25 m,
    # 0.25 m under the trigger, since landing points are pinned (2026-12-25)
    tr = Traffic.from_arrays([f"r{k}" for k in range(8)], list(range(8)), [5.0] * 8, plans)
    cc = detect_continuous(tr.points, tr.owner, tr.offsets, cfg.safety_distance + cfg.margin / 2, cfg.tau)
    left = {tuple(sorted(p)) for p in zip(cc.a.tolist(), cc.b.tolist())}
    assert left <= reported, (left, reported)


def test_traffic_over_limits_is_per_plan_and_judges_only_what_resolution_added():
    a = line([[0, 0, 0], [20, 0, 0], [40, 0, 0]], [0, 5, 10])  # 4 m/s
    b = line([[0, 50, 0], [30, 50, 0], [60, 50, 0]], [0, 5, 10])  # 6 m/s, over its 5 m/s as filed
    c = line([[0, 90, 0], [4, 90, 0], [4, 94, 0], [8, 94, 0]], [0, 1, 2, 3])  # 4 m/s, 90-degree corners in 1 s
    ref = Traffic.from_arrays(["a", "b", "c"], [0, 0, 0], [5.0, 5.0, 5.0], [a, b, c])
    speed, dyn = traffic_over_limits(ref.points, ref.offsets, ref.max_speed)
    assert speed.tolist() == [False, True, False] and dyn.tolist() == [False, False, True]
    speed, dyn = traffic_over_limits(ref.points, ref.offsets, ref.max_speed, reference=ref.points)
    assert not speed.any() and not dyn.any()  # nothing added
    moved = ref.points.copy()
    moved[1, 1] = 16.0  # a pushed 16 m aside at its middle knot: sqrt(20^2 + 16^2) / 5 = 5.12 m/s
    speed, dyn = traffic_over_limits(moved, ref.offsets, ref.max_speed, reference=ref.points)
    assert speed.tolist() == [True, False, False] and not dyn.any()


def test_a_catch_up_never_squeezes_a_segment_under_the_shortest_and_a_sliver_is_no_plan_knot():
    """(Found in review.) tau 1 s samples after a slowed descent: the catch-up kept a 0.83 s
    segment and the revision fell back to the raw splice; and a short segment that merely ends on
    a plan knot is not the plan's own."""
    ref = line(np.column_stack([4.0 * np.arange(0, 31, 5.0), np.zeros(7), np.full(7, 10.0)]), np.arange(0, 31, 5.0))
    rev = np.vstack([ref[:3], line([[44, 0, 8.6], [48, 0, 8.6], [52, 0, 10]], [11, 12, 13]), ref[3:]])
    lim = DynamicLimits(8.0)
    out = make_feasible(rev, 10.0, lim, reference=ref)
    seg = np.diff(out[:, 3])[out[1:, 3] > 10.0 + 1e-9]
    assert seg.min() >= 1.0 - 1e-9
    assert violations(out, lim, 10.0, ref) == []
    ref2 = line([[0, 0, 0], [40, 0, 0], [80, 0, 0]], [0, 10, 20])
    rev2 = line([[0, 0, 0], [39.6, 0.3, 0], [40, 0, 0], [80, 0, 0]], [0, 9.9, 10, 20])
    assert any("lasts 0.10 s" in v for v in violations(rev2, lim, reference=ref2))


# -- per-drone limits from the authority (issue 25) -----------------------------------------------


def test_a_drone_s_own_px4_limits_come_from_the_tokens_file_and_survive_rewrites(tmp_path):
    from utm4d.hub import add_drone, read_tokens
    from utm4d.hub.auth import Authority, grant

    p = tmp_path / "tokens.yaml"
    p.write_text("slow: {token: 0123456789abcdef, px4: {MPC_Z_VEL_MAX_DN: 0.6, MPC_ACC_HOR: 2}}\n")
    assert read_tokens(p)["slow"].px4 == {"MPC_Z_VEL_MAX_DN": 0.6, "MPC_ACC_HOR": 2.0}
    add_drone(p, "other")  # rewrites the file: the entry keeps its limits
    a = read_tokens(p)["slow"]
    assert a.px4 == {"MPC_Z_VEL_MAX_DN": 0.6, "MPC_ACC_HOR": 2.0} and not a.plain
    assert grant(a, 0, 5.0, 4.0, 0).px4 == {"MPC_Z_VEL_MAX_DN": 0.6, "MPC_ACC_HOR": 2.0}
    assert grant(Authority("0123456789abcdef"), 0, 5.0, 4.0, 0).px4 == {}
    for bad, needle in (("{MPC_FOO: 1}", "px4: not a PX4 limit utm4d uses: MPC_FOO"),
                        ("{MPC_ACC_HOR: -1}", "px4: max_acc_hor must be a positive number"),
                        ("{MPC_ACC_HOR: fast}", "px4: expected a mapping of PX4 parameter names to numbers"),
                        ("3", "px4: expected a mapping")):
        p.write_text(f"slow: {{token: 0123456789abcdef, px4: {bad}}}\n")
        with pytest.raises(ValueError, match=needle.replace("(", r"\(")) as e:
            read_tokens(p)
        assert "0123456789abcdef" not in str(e.value) and "\n" not in str(e.value)
    cfg = HubConfig(px4_limits={"MPC_Z_VEL_MAX_DN": 1.0, "MPC_ACC_HOR": 2.5})
    lim = cfg.dynamic_limits(5.0, {"MPC_Z_VEL_MAX_DN": 0.6})  # the drone's own over the hub's
    assert (lim.max_descent, lim.max_acc_hor, lim.max_climb) == (0.6, 2.5, 3.0)


def test_the_hub_keeps_each_drone_s_revisions_within_its_own_vertical_limits():
    """The ring resolved vertically: ring0's revisions climb and descend; with its own slower
    limits (from the authority) they do so within them, where with PX4's defaults they do not."""
    own = {"MPC_Z_VEL_MAX_UP": 1.0, "MPC_Z_VEL_MAX_DN": 0.6}
    cfg = HubConfig(safety_distance=10.0, tau=5.0, horizon=60.0, margin=2.0, direction="vertical")

    def ring0_rates(px4):
        plans = [p.waypoints.copy() for p in ring_plans()]
        rates = []
        for step in range(-4, 8):
            now = 5.0 * step
            snaps = [DroneSnapshot(f"ring{k}", k, 5.0, wp, 0.0, position_at(wp, now) if now >= wp[0, 3] else None,
                                   True, px4_limits=px4 if k == 0 else None) for k, wp in enumerate(plans)]
            res = monitoring_cycle(snaps, now, cfg)
            for k, wp in res.revised.items():
                if k == 0:
                    after = wp[1:, 3] > now + cfg.freeze_s + 1e-6
                    rates.append((np.diff(wp[:, 2]) / np.diff(wp[:, 3]))[after])
                    assert violations(wp, cfg.dynamic_limits(5.0, px4), now + cfg.freeze_s, plans[k]) == []
                plans[k] = wp
        return np.concatenate(rates) if rates else np.zeros(0)

    default = ring0_rates(None)
    assert default.size and (default.max() > 0.8 * own["MPC_Z_VEL_MAX_UP"] + 1e-6
                             or default.min() < -0.8 * own["MPC_Z_VEL_MAX_DN"] - 1e-6)
    slow = ring0_rates(own)
    assert slow.size and np.abs(slow).max() > 0.05  # it still moves vertically
    assert slow.max() <= own["MPC_Z_VEL_MAX_UP"] * (1 + 1e-6)
    assert slow.min() >= -own["MPC_Z_VEL_MAX_DN"] * (1 + 1e-6)
