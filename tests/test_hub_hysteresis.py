"""Issue 11: the hub resolves to delta + margin + clearance and re-resolves only below delta + margin -
clearance, so a revised drone running a little late does not cause a new revision."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from utm4d.hub import DroneSnapshot, HubConfig, monitoring_cycle
from utm4d.monitoring import detect_continuous
from utm4d.plans import load_plans, position_at

ROOT = Path(__file__).resolve().parents[1]


def paper_crossing():
    """uav0 (priority 0) east along y = 0 and uav1 (priority 1) north along x = 40 meet at (40, 0)
    at t = 15 s (the paper's Fig. 14; hub time = plan time)."""
    return load_plans([ROOT / "utm4d" / "data" / "inflight" / f"uav{i}.yaml" for i in (0, 1)]).plans


def revise_then_fly_late(cfg: HubConfig, lateness: float) -> tuple[np.ndarray, list]:
    uav0, uav1 = paper_crossing()
    snaps = [DroneSnapshot(p.id, p.priority, p.max_speed, p.waypoints, 0.0, None, True) for p in (uav0, uav1)]
    first = monitoring_cycle(snaps, -5.0, cfg)  # before take-off: the conflict is found and uav0 revised
    assert list(first.revised) == [0] and first.unresolved == []
    revised = first.revised[0]
    now = 4.0  # in flight; uav0 is `lateness` s behind its revised plan, uav1 on time
    snaps = [
        DroneSnapshot("uav0", 0, uav0.max_speed, revised, lateness, position_at(revised, now - lateness), True),
        DroneSnapshot("uav1", 1, uav1.max_speed, uav1.waypoints, 0.0, position_at(uav1.waypoints, now), True),
    ]
    return revised, monitoring_cycle(snaps, now, cfg).events


@pytest.mark.parametrize("lateness", [0.1, 0.2, 0.3])
def test_a_slightly_late_revised_drone_causes_no_new_revision(lateness):
    cfg = HubConfig(safety_distance=10.0, tau=5.0, horizon=60.0, margin=2.0)
    assert cfg.clearance_m == 0.5
    revised, events = revise_then_fly_late(cfg, lateness)
    assert events == []
    # the first revision aimed beyond delta + margin: at least delta + margin + clearance on schedule
    uav1 = paper_crossing()[1]
    t = np.arange(0.0, 37.5, 0.005)
    flown = np.linalg.norm(position_at(revised, t) - position_at(uav1.waypoints, t), axis=1)
    assert flown.min() >= 12.5 - 1e-3


def test_without_the_clearance_the_same_lateness_re_revises():
    """The check above can fail: with no clearance the revision lands on delta + margin and a
    0.3 s lateness brings the prediction under it."""
    cfg = HubConfig(safety_distance=10.0, tau=5.0, horizon=60.0, margin=2.0, clearance=0.0)
    _, events = revise_then_fly_late(cfg, 0.3)
    assert [(e.a, e.b) for e in events] == [(0, 1)] and events[0].distance < 12.0


def test_the_hub_revision_keeps_the_flown_paths_apart():
    cfg = HubConfig(safety_distance=10.0, tau=5.0, horizon=60.0, margin=2.0)
    revised, _ = revise_then_fly_late(cfg, 0.0)
    uav0, uav1 = paper_crossing()
    pts = np.vstack([revised, uav1.waypoints])
    owner = np.repeat([0, 1], [revised.shape[0], uav1.waypoints.shape[0]])
    offsets = np.array([0, revised.shape[0], pts.shape[0]])
    assert len(detect_continuous(pts, owner, offsets, 12.5 - 1e-3, 5.0)) == 0


def test_a_drone_that_cannot_swerve_is_slowed_down_after_the_freeze_window():
    """lo flies at its max speed (no room to swerve within it) across hi's path: the hub's revision
    delays it (the speed/time stage) instead of leaving the loss, never inside the freeze window,
    and the flown paths of the revision keep delta + margin."""
    from utm4d.plans import plan_from_dict

    def line(pid, prio, a, b):
        return plan_from_dict({"id": pid, "priority": prio, "max_speed": 4.0,
                               "waypoints": [[*a, 10.0, 0.0], [*b, 10.0, 50.0]]})

    lo, hi = line("lo", 0, (-100.0, 0.0), (100.0, 0.0)), line("hi", 1, (0.0, -100.0), (0.0, 100.0))
    cfg = HubConfig(safety_distance=10.0, tau=5.0, horizon=60.0, margin=2.0)
    snaps = [DroneSnapshot(p.id, p.priority, p.max_speed, p.waypoints, 0.0, None, True) for p in (lo, hi)]
    now = -1.0
    res = monitoring_cycle(snaps, now, cfg)
    assert list(res.revised) == [0] and res.unresolved == []
    new = res.revised[0]
    assert (np.diff(new[:, 3]) > 0).all()
    assert new[-1, 3] > 50.0 + 1.0  # lo arrives later
    early = new[:, 3] <= now + cfg.freeze_s
    np.testing.assert_allclose(position_at(new, new[early, 3]), position_at(lo.waypoints, new[early, 3]), atol=1e-9)
    # it flies the same line (no swerve), and never faster than its max speed
    np.testing.assert_allclose(new[:, 1:3], np.tile([0.0, 10.0], (new.shape[0], 1)), atol=1e-9)
    v = np.linalg.norm(np.diff(new[:, :3], axis=0), axis=1) / np.diff(new[:, 3])
    assert v.max() <= 4.0 * (1 + 1e-6)
    t = np.arange(0.0, new[-1, 3], 0.01)
    flown = np.linalg.norm(position_at(new, t) - position_at(hi.waypoints, np.minimum(t, 50.0)), axis=1)[t <= 50.0]
    assert flown.min() >= 12.0


@pytest.mark.parametrize("value", ["-0.1", "2", "nan"])
def test_serve_refuses_a_clearance_that_would_trigger_at_or_below_delta(tmp_path, capsys, value):
    from utm4d.cli import main

    rc = main(["serve", "--clearance", value, "--margin", "2", "--tokens", str(tmp_path / "t.yaml"),
               "--db", str(tmp_path / "j.sqlite")])
    err = capsys.readouterr().err
    assert rc == 2 and "--clearance" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "j.sqlite").exists() and not (tmp_path / "t.yaml").exists()
