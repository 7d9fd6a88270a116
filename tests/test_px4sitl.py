"""utm4d.px4sitl without a PX4: build folder checks, the shadow folder for a copy that lost PX4's
links, instance numbers claimed by lock files; and the sitl/ Python tools' command lines."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from utm4d import px4sitl

ROOT = Path(__file__).resolve().parents[1]


def _build(tmp_path: Path, links: bool) -> Path:
    b = tmp_path / "build"
    (b / "bin").mkdir(parents=True)
    (b / "etc" / "init.d-posix").mkdir(parents=True)
    (b / "etc" / "init.d-posix" / "rcS").write_text("# rcS\n")
    px4 = b / "bin" / "px4"
    px4.write_text("#!/bin/sh\n")
    px4.chmod(0o755)
    for name in ("px4-param", "px4-commander"):
        if links:
            (b / "bin" / name).symlink_to("px4")
        else:  # what a copy that flattens links leaves: the link's text, no exec bit
            (b / "bin" / name).write_text("px4")
            (b / "bin" / name).chmod(0o444)
    (b / "bin" / "px4-alias.sh").write_text("# alias\n")
    return b


def test_check_build_names_what_is_missing(tmp_path):
    with pytest.raises(px4sitl.Px4Error, match="no PX4 SITL binary bin/px4"):
        px4sitl.check_build(tmp_path)
    b = _build(tmp_path, links=True)
    (b / "etc" / "init.d-posix" / "rcS").unlink()
    with pytest.raises(px4sitl.Px4Error, match="no etc/init.d-posix/rcS"):
        px4sitl.check_build(b)


def test_an_intact_build_is_used_as_it_is(tmp_path):
    b = _build(tmp_path, links=True)
    assert px4sitl.usable_build(b) == b.resolve()


def test_a_copy_without_px4s_links_runs_from_a_shadow_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("TMPDIR", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", None)  # re-read TMPDIR
    b = _build(tmp_path, links=False)
    shadow = px4sitl.usable_build(b)
    assert shadow != b and shadow.parent == tmp_path / "tmp"
    assert os.readlink(shadow / "bin" / "px4") == str(b.resolve() / "bin" / "px4")
    assert os.readlink(shadow / "bin" / "px4-param") == "px4"
    assert os.readlink(shadow / "bin" / "px4-alias.sh") == str(b.resolve() / "bin" / "px4-alias.sh")
    assert (shadow / "etc" / "init.d-posix" / "rcS").is_file()
    assert px4sitl.usable_build(b) == shadow  # made once


def test_instance_numbers_are_claimed_once_each(tmp_path, monkeypatch):
    monkeypatch.setenv("UTM4D_PX4_LOCK_DIR", str(tmp_path))
    monkeypatch.setattr(px4sitl, "_px4_lock_free", lambda n: True)
    monkeypatch.setattr(px4sitl, "_ports_free", lambda n: True)
    claims = [px4sitl.claim_instance() for _ in range(10)]
    try:
        assert sorted(n for n, _ in claims) == list(range(10))
        with pytest.raises(px4sitl.Px4Error, match="all in use"):
            px4sitl.claim_instance()
        # another process sees the same locks (flock is per open file, across processes)
        code = ("import os, sys; sys.path.insert(0, %r); from utm4d import px4sitl; "
                "os.environ['UTM4D_PX4_LOCK_DIR'] = %r; px4sitl._px4_lock_free = lambda n: True; "
                "px4sitl._ports_free = lambda n: True\n"
                "try:\n    px4sitl.claim_instance(3)\nexcept px4sitl.Px4Error: sys.exit(7)") % (str(ROOT), str(tmp_path))
        assert subprocess.run([sys.executable, "-c", code]).returncode == 7
    finally:
        for _, fd in claims:
            os.close(fd)
    n, fd = px4sitl.claim_instance(3)  # released: free again
    os.close(fd)
    assert n == 3


@pytest.mark.parametrize("tool", ["px4_flights.py", "px4_steps.py", "px4_cruise_steps.py", "command_replay.py",
                                  "ulog_estimate.py", "drift_process.py", "drift_fit.py", "revision_transient.py",
                                  "demo_errors.py"])
def test_sitl_python_tools_have_a_command_line(tool):
    r = subprocess.run([sys.executable, str(ROOT / "sitl" / tool), "--help"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and "usage:" in r.stdout, r.stderr


def test_revision_transient_judges_a_flight_against_the_revision_it_flew():
    """sitl/revision_transient.py's figures on the model's own flight: the hub's splice (the plan
    kept for the freeze window, then 12.5 m aside), a peak inside the manoeuvre, no stop."""
    sys.path.insert(0, str(ROOT / "sitl"))
    import revision_transient as rt
    from utm4d.tracking import simulate

    rev, change = rt.revision("lateral", 10.0)
    base = rt.base_plan()
    kept = base[:, 3] <= change
    np.testing.assert_array_equal(rev[kept], base[kept])
    assert np.abs(rev[:, 1]).max() == pytest.approx(rt.PUSH)
    fig = rt.figures(simulate(base, rt.MAX_SPEED, swap=(10.0, rev), seed=0), rev, change)
    # the manoeuvre: 3 tau aside and back (20 s), its diagonals (4.72 m/s) slowed to 90 % of the 5 m/s
    # max speed by the splice's headroom: 0.48 s more
    assert 0.0 < fig["steady_max_m"] < fig["peak_m"] < 1.5 and fig["manoeuvre_s"] == pytest.approx(20.48, abs=0.01)
    assert fig["min_speed"] > 3.0
    # against the plan it did not fly (the unrevised one) the same flight is 12.5 m off
    assert rt.figures(simulate(base, rt.MAX_SPEED, swap=(10.0, rev), seed=0), base, change)["peak_m"] > 10.0


def test_px4_flights_report_of_no_flights_is_the_header(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "sitl" / "px4_flights.py"), "--report", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith("| plan | follower | flights |"), r.stderr


def test_command_replay_finds_no_bias_on_a_log_the_model_flew_itself(tmp_path):
    """sitl/command_replay.py on a log whose 'PX4' velocity is the noise-free model's own response to
    its commands: the model - PX4 velocity along the command is about 0 in every bin; with the model's
    response slowed (twice the drag) the same log shows the model faster than it."""
    from dataclasses import replace

    from utm4d.vehicle_model import PX4Params, VehicleModel, quiet

    m = VehicleModel(quiet(replace(PX4Params(), SIH_KDV=2.0)), position=(0.0, 0.0, 10.0), seed=0)
    rows = []
    for k in range(400):  # 20 s at 20 Hz: speed changes and a jittery stretch
        t = 0.05 * k
        cmd = np.array([3.5 if t < 8 else 1.5, 0.5 * (-1) ** k if 10 < t < 15 else 0.0, 0.0])
        rows.append((t, *m.position, *m.velocity, *cmd))
        m.step(0.05, velocity_sp=cmd)
    log = tmp_path / "x_carrot_0.csv"
    np.savetxt(log, np.array(rows), delimiter=",", header="t,x,y,z,vx,vy,vz,cmd_vx,cmd_vy,cmd_vz", comments="",
               fmt="%.6f")
    sys.path.insert(0, str(ROOT / "sitl"))
    from command_replay import along_bias

    same = along_bias([log], quiet(replace(PX4Params(), SIH_KDV=2.0)))
    assert all(abs(b) < 0.01 for b, n in same.values() if n), same  # the CSV's rounded times shift a step by a substep
    faster = along_bias([log])  # the default model: half the drag, so faster than the 'PX4' of the log
    assert faster["speed 3-3.9"][0] > 0.2 and faster["speed 3-3.9"][1] > 50, faster


def test_model_table_noise_ceiling_counts_what_noise_alone_takes_out():
    """sitl/model_table.py --noise: rows whose seeds agree are always within the band; rows whose
    seeds spread 10x fall out of it in some draws; every draw counts 2 figures per row at most."""
    sys.path.insert(0, str(ROOT / "sitl"))
    from model_table import noise_ceiling

    steady = [np.full((8, 2), 0.2) for _ in range(5)]
    assert (noise_ceiling(steady, draws=20) == 10).all()
    spread = np.column_stack([np.geomspace(0.02, 0.2, 8), np.full(8, 0.1)])
    c = noise_ceiling(steady + [spread], draws=50)
    assert c.max() == 12 and c.min() == 11  # the spread row's space figure is in in some draws, out in others


def test_drift_process_measures_a_known_drift_on_a_log(tmp_path):
    """sitl/drift_process.py on a log whose velocity estimate runs ahead of its position's rate by a
    known drift: east a 16 s sine of amplitude 0.3 m/s (std 0.21, autocorrelation -1 at 8 s), north
    nothing but a slow straight leg. The statistics found are the drift's, not the flight's."""
    sys.path.insert(0, str(ROOT / "sitl"))
    from drift_process import LAGS, log_stats, summary

    t = np.arange(0.0, 45.0, 0.05)
    drift_e = 0.3 * np.sin(2 * np.pi * t / 16.0)
    p = np.column_stack([2.0 * t, 0.5 * t, np.full_like(t, 10.0)])  # the true (and estimated) position
    v = np.column_stack([2.0 + drift_e, np.full_like(t, 0.5), np.zeros_like(t)])
    log = tmp_path / "mixed_speed_carrot_0.csv"  # named after a shipped plan (45 s): the tool's window
    np.savetxt(log, np.column_stack([t, p, v, v]), delimiter=",", header="t,x,y,z,vx,vy,vz,cmd_vx,cmd_vy,cmd_vz",
               comments="", fmt="%.6f")
    stats, dt = log_stats([log], 40.0)
    assert len(stats) == 1 and dt == pytest.approx(0.05)
    s = summary(stats)
    assert s[0, 0] == pytest.approx(0.3 / np.sqrt(2), rel=0.05)  # east std, through the 1 s slope
    assert s[0, 1] < 1e-3  # north: no drift
    lag8 = 1 + LAGS.index(8.0)
    assert s[lag8, 0] < -0.8  # half a period: swung back
    assert s[1 + LAGS.index(1.0), 0] > 0.85
