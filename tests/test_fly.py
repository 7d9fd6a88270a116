"""``utm4d fly``: real MAVSDK 4.x <-> real UDP MAVLink <-> the mocked PX4, in-process and via the CLI.

Whole flights run in real time and are marked slow. Tolerance of a flight over the link against
the offline ``utm4d track`` of the same plan and follower (stated here, asserted below): space
error mean within +0.05 m and max within +0.5 m of the offline figures, time error mean within
+0.1 s, finish time within 0.3 s. The link adds what the offline run does not have: the hover
drift at the first waypoint before the start, telemetry at 30 Hz instead of the true state, and
an event loop shared with the mock.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pytest

from utm4d.flight import fly, parse_start_at
from utm4d.mock_vehicle import MockVehicle, fleet_configs
from utm4d.plans import Origin, Plan, load_plans
from utm4d.tracking import metrics, simulate
from utm4d.vehicle_link import VehicleError

from quickmock import QUICK_EXTRA_PARAMS, quick, quick_fleet, quick_sim_args


ROOT = Path(__file__).resolve().parents[1]
PLANS = ROOT / "flightplans"
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
SPACE_MEAN_TOL, SPACE_MAX_TOL, TIME_MEAN_TOL, FINISH_TOL = 0.05, 0.5, 0.1, 0.3


def free_udp_port() -> int:
    """A UDP port free right now on 127.0.0.1 (a second bind would silently steal traffic)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def short_plan(pid: str = "short", origin: Origin | None = Origin(lat=37.41, lon=-6.0, alt=0.0)) -> Plan:
    wp = np.array([[0.0, 0.0, 4.0, 0.0], [12.0, 5.0, 5.0, 6.0]])
    return Plan(pid, 0, 4.0, wp, origin)


def utm4d(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "utm4d.cli", *args], cwd=ROOT, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> tuple[str, str]:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()


# ------------------------------------------------------------------------------------ fast


def test_parse_start_at():
    now = datetime(2026, 1, 2, 3, 4, 5, tzinfo=timezone.utc)
    assert parse_start_at("+12.5", now) == now + timedelta(seconds=12.5)
    assert parse_start_at("2026-01-02T03:05:00Z", now) == datetime(2026, 1, 2, 3, 5, tzinfo=timezone.utc)
    assert parse_start_at("2026-01-02T05:05:00+02:00", now) == datetime(2026, 1, 2, 3, 5, tzinfo=timezone.utc)
    assert parse_start_at("2026-01-02T03:05:00", now).tzinfo is not None  # naive = UTC
    assert parse_start_at(None) is None
    for bad in ("soon", "+x", "+-3", "+nan"):
        with pytest.raises(ValueError, match="--start-at"):
            parse_start_at(bad, now)


def test_absent_vehicle_exits_3_with_a_clear_message():
    port = free_udp_port()
    t0 = time.monotonic()
    proc = utm4d("fly", str(PLANS / "single.yaml"), "--connect", f"udpin://127.0.0.1:{port}",
                 "--connect-timeout", "1.5")
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 3, err
    assert f"utm4d: error: fly single: no vehicle found on udpin://127.0.0.1:{port} within 1.5 s" in err
    assert out == ""
    assert time.monotonic() - t0 < 20


def test_bad_start_at_is_a_usage_error():
    proc = utm4d("fly", str(PLANS / "single.yaml"), "--start-at", "tomorrow")
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 2
    assert err.strip().splitlines()[-1].startswith("utm4d: error: --start-at")


# ------------------------------------------------------------------------------------ slow


async def _fly_with_mock(plan: Plan, params=None, extra_params=None, **kw):
    port = free_udp_port()
    cfg = fleet_configs([plan], base_port=port, armable_after_s=0.0, seed=3, params=params,
                        extra_params=extra_params)[0]
    vehicle = MockVehicle(cfg)
    await vehicle.start()
    try:
        result = await fly(plan, f"udpin://127.0.0.1:{port}", connect_timeout_s=10.0, **kw)
    finally:
        await vehicle.stop()
    return result, vehicle


@pytest.mark.cpu(2)
@pytest.mark.slow
@pytest.mark.parametrize("follower", ["feedforward"])
async def test_single_plan_over_the_link_matches_offline_track(follower):
    plan = load_plans([PLANS / "single.yaml"]).plans[0]
    # the default take-off; the quick landing (tests/quickmock.py) comes after the log ends
    result, vehicle = await _fly_with_mock(plan, params=quick(takeoff=False), extra_params=QUICK_EXTRA_PARAMS,
                                           follower=follower)
    assert result.status == "completed", result.events
    assert not vehicle.armed and vehicle.on_ground  # landed and auto-disarmed
    online = result.metrics
    offline = metrics(simulate(plan.waypoints, plan.max_speed, follower), plan.waypoints)
    for key, tol in (("mean", SPACE_MEAN_TOL), ("max", SPACE_MAX_TOL)):
        assert online["space_error"][key] <= offline["space_error"][key] + tol, (online, offline)
    assert online["time_error"]["mean"] <= offline["time_error"]["mean"] + TIME_MEAN_TOL
    assert online["finish_time"] == pytest.approx(offline["finish_time"], abs=FINISH_TOL)
    # the log: plan clock from t0 at 20 Hz, ENU, through the end + settle time
    t = result.log.t
    assert t[0] == pytest.approx(0.0, abs=0.1) and t[-1] >= plan.waypoints[-1, 3] + 4.9
    assert np.median(np.diff(t)) == pytest.approx(0.05, abs=0.005)
    assert result.log.pos[-1] == pytest.approx(plan.waypoints[-1, :3], abs=0.5)


@pytest.mark.slow
async def test_a_plan_over_before_the_first_waypoint_is_reached_is_an_error_not_completed():
    """The 6 s plan starts now; a slow take-off (0.4 m/s to 4 m: > 10 s) outlasts it, so the
    flight must say so (and land), not report an empty flight as completed."""
    from dataclasses import replace

    from utm4d.vehicle_model import PX4Params

    slow = replace(PX4Params(), MPC_TKO_SPEED=0.4)
    start = datetime.now(timezone.utc)
    with pytest.raises(VehicleError, match=r"plan short ended [0-9.]+ s before the drone reached its first waypoint"):
        await _fly_with_mock(short_plan(), params=quick(slow, takeoff=False), extra_params=QUICK_EXTRA_PARAMS,
                             follower="carrot", start_at=start)


@pytest.mark.slow
async def test_a_hold_wandering_to_its_bound_still_counts_as_at_the_first_waypoint():
    """PX4 wanders +-0.5-1 m while holding: a vehicle whose hold wander sits at the model's bound
    (1 m per axis, up to 1.7 m off) must still start its plan (a 0.5 m gate timed out once on CI)."""
    from dataclasses import replace

    from utm4d.flight import ARRIVE_RADIUS_M
    from utm4d.vehicle_model import PX4Params

    base = PX4Params()
    assert ARRIVE_RADIUS_M >= float(np.sqrt(3.0)) * base.HOLD_DRIFT_MAX
    # a random walk that reaches the 1 m bound within ~1 s of the hold and stays there
    wander = replace(base, HOLD_DRIFT_XY=20.0, HOLD_DRIFT_Z=20.0, HOLD_DRIFT_TC=1000.0)
    result, _ = await _fly_with_mock(short_plan(), params=quick(wander, takeoff=False),
                                     extra_params=QUICK_EXTRA_PARAMS, follower="carrot")
    assert result.status == "completed", result.events
    assert any(e.startswith("following plan") for e in result.events), result.events


@pytest.mark.cpu(2)
@pytest.mark.slow
async def test_three_vehicles_at_once_share_one_clock():
    # the paper's three plans up to t = 22.5 s (4 waypoints; the clock, not the figures, is tested
    # here), flown by mocks with the quick take-off and landing (tests/quickmock.py)
    plans = [p.with_waypoints(p.waypoints[:4])
             for p in load_plans([PLANS / f"uav{i}.yaml" for i in range(3)]).plans]
    assert all(p.waypoints[-1, 3] == 22.5 for p in plans)
    base = free_udp_port()
    configs = quick_fleet(plans, base_port=base, armable_after_s=0.0, seed=5)
    # consecutive ports must all be free; fall back to per-vehicle free ports
    for c in configs[1:]:
        c.target_port = free_udp_port()
    vehicles = [MockVehicle(c) for c in configs]
    # 21 s: the default take-off's 25 s less the ~4 s the quick one saves (same room at the start)
    start = datetime.now(timezone.utc) + timedelta(seconds=21)
    samples: dict[str, int] = {p.id: 0 for p in plans}

    def on_sample(s):
        samples[s.plan_id] += 1

    try:
        for v in vehicles:
            await v.start()
        results = await asyncio.gather(*(
            fly(p, f"udpin://127.0.0.1:{c.port}", start_at=start, drones_in_process=3, on_sample=on_sample,
                connect_timeout_s=10.0, settle_s=3.0)  # a drone a little late on a loaded machine is measured
            for p, c in zip(plans, configs)))
    finally:
        for v in vehicles:
            await v.stop()
    for p, r in zip(plans, results):
        assert r.status == "completed", (p.id, r.events)
        # on schedule: the waypoints passed on time (the median of their arrival errors: the last
        # approach alone came 0.51 s late, once never within the arrival radius before the settle
        # ended, in two fresh-clone CI runs of 2026-12-25 on a loaded machine; alone it passes)
        errors = [a["error"] for a in r.metrics["arrivals"][1:] if a["error"] is not None]
        assert len(errors) >= 2 and abs(float(np.median(errors))) <= 0.5, (p.id, r.metrics["arrivals"])
        assert r.metrics["time_error"]["mean"] < 0.3 and r.metrics["space_error"]["mean"] < 0.3
        assert samples[p.id] == r.log.t.shape[0]
        # one shared clock: plan t = 0 is `start` for every drone (a clock of its own would be off
        # by its connect and take-off time, seconds); the first 20 Hz tick may come late on a loaded
        # machine (0.12 s in a CI dry run with six workers on two cores, 2026-12-23)
        assert r.log.t[0] == pytest.approx(0.0, abs=0.25)
    assert all(not v.armed for v in vehicles)


@pytest.mark.slow
async def test_link_loss_mid_flight_is_survived():
    plan = short_plan()
    port = free_udp_port()
    vehicle = MockVehicle(quick_fleet([plan], base_port=port, armable_after_s=0.0, seed=4)[0])
    await vehicle.start()
    seen: list[float] = []

    def on_sample(s):
        seen.append(s.t)

    async def cut_link():
        while not seen or seen[-1] < 2.0:
            await asyncio.sleep(0.05)
        vehicle.link_up = False
        await asyncio.sleep(2.5)  # > COM_OF_LOSS_T: the vehicle fails safe into hold
        vehicle.link_up = True

    cutter = asyncio.create_task(cut_link())
    try:
        result = await fly(plan, f"udpin://127.0.0.1:{port}", on_sample=on_sample, connect_timeout_s=10.0,
                           link_loss_timeout_s=15.0)
        await cutter
    finally:
        cutter.cancel()
        await vehicle.stop()
    text = "\n".join(result.events)
    # a 2.5 s loss ends within PX4's failsafe delay (COM_FAIL_ACT_T 5 s): the vehicle returns to
    # offboard by itself once the setpoints are back (as PX4 SITL does, tests/test_px4.py)
    assert "link lost" in text and "link back" in text
    assert result.status == "completed", text
    assert result.log.pos[-1] == pytest.approx(plan.waypoints[-1, :3], abs=0.6)
    assert not vehicle.armed


@pytest.mark.slow
async def test_a_link_loss_beyond_the_failsafe_delay_is_taken_back():
    """7 s without link: past COM_OF_LOSS_T + COM_FAIL_ACT_T the vehicle's failsafe return has
    begun (AUTO.RTL climbs), so fly takes it back into offboard and flies the rest of the plan."""
    plan = Plan("long", 0, 4.0, np.array([[0.0, 0.0, 4.0, 0.0], [30.0, 0.0, 4.0, 20.0]]),
                Origin(lat=37.41, lon=-6.0, alt=0.0))
    port = free_udp_port()
    vehicle = MockVehicle(quick_fleet([plan], base_port=port, armable_after_s=0.0, seed=4)[0])
    await vehicle.start()
    seen: list[float] = []
    modes: list[str] = []

    async def cut_link():
        while not seen or seen[-1] < 2.0:
            await asyncio.sleep(0.05)
        vehicle.link_up = False
        await asyncio.sleep(7.0)
        modes.append(vehicle.mode)
        vehicle.link_up = True

    cutter = asyncio.create_task(cut_link())
    try:
        result = await fly(plan, f"udpin://127.0.0.1:{port}", on_sample=lambda s: seen.append(s.t),
                           connect_timeout_s=10.0, link_loss_timeout_s=15.0)
        await cutter
    finally:
        cutter.cancel()
        await vehicle.stop()
    text = "\n".join(result.events)
    assert modes == ["RTL"]
    assert "taking the vehicle back into offboard" in text and result.status == "completed", text
    assert result.log.pos[-1] == pytest.approx(plan.waypoints[-1, :3], abs=0.8)


@pytest.mark.slow
def test_cli_sim_and_fly_log_json_plot_and_sigint(tmp_path):
    """The real CLI: ``utm4d sim`` + ``utm4d fly --json --log --plot`` to the end; then a second
    flight interrupted by SIGINT holds, lands and exits 0."""
    plan_file = tmp_path / "short.yaml"
    plan_file.write_text(
        "id: short\nmax_speed: 4.0\norigin: {lat: 37.41, lon: -6.0, alt: 0.0}\n"
        "waypoints:\n  - {x: 0, y: 0, z: 4, t: 0}\n  - {x: 12, y: 5, z: 5, t: 6}\n")
    port = free_udp_port()
    sim = utm4d("sim", str(plan_file), "--base-port", str(port), "--armable-after", "0", *quick_sim_args())
    try:
        csv, plots = tmp_path / "log.csv", tmp_path / "plots"
        fly_ = utm4d("fly", str(plan_file), "--connect", f"udpin://127.0.0.1:{port}", "--json",
                     "--log", str(csv), "--plot", str(plots), "--follower", "carrot", "--start-at", "+20")
        out, err = fly_.communicate(timeout=90)
        assert fly_.returncode == 0, err
        doc = json.loads(out)
        assert doc["plan"] == "short" and doc["status"] == "completed" and doc["follower"] == "carrot"
        # a 6 s plan: the offset the take-off hold's +-0.5-1 m wander leaves at t0 dominates the mean
        assert doc["space_error"]["mean"] < 0.4 and doc["finish_time"] == pytest.approx(6.0, abs=0.5)
        lines = csv.read_text().splitlines()
        assert lines[0] == "t,x,y,z,vx,vy,vz,cmd_vx,cmd_vy,cmd_vz" and len(lines) > 150
        assert float(lines[1].split(",")[0]) == pytest.approx(0.0, abs=0.1)  # --start-at: t = 0 there
        assert len(list(plots.glob("*.png"))) == 4
        assert "landed and disarmed" in err
        # second flight: SIGINT while following
        fly2 = utm4d("fly", str(plan_file), "--connect", f"udpin://127.0.0.1:{port}")
        deadline = time.monotonic() + 60
        buf = ""
        while "following plan" not in buf and time.monotonic() < deadline:
            line = fly2.stderr.readline()
            if not line:
                break
            buf += line
        assert "following plan" in buf, buf
        time.sleep(1.0)
        fly2.send_signal(signal.SIGINT)
        out2, err2 = fly2.communicate(timeout=60)
        assert fly2.returncode == 0, buf + err2
        assert "stop requested: hold, land" in err2 and "landed and disarmed" in err2
        assert "plan short: interrupted" in out2
    finally:
        sim_out, sim_err = stop_process(sim)
    assert sim.returncode == 0, sim_err
    assert "disarmed (auto disarm on land)" in sim_err and "sim stopped" in sim_err


# ------------------------------------------------------------------------------------ sitl/


def _fake_px4_build(tmp_path: Path) -> Path:
    """A stand-in PX4 SITL build: bin/px4 records its arguments, folder and PX4_* environment."""
    build = tmp_path / "build"
    (build / "bin").mkdir(parents=True)
    (build / "etc").mkdir()
    px4 = build / "bin" / "px4"
    px4.write_text('#!/usr/bin/env bash\n{ echo "args $*"; echo "cwd $PWD"; env | grep "^PX4_" | sort; }'
                   ' > "$PWD/fake.txt"\n')
    px4.chmod(0o755)
    return build


@pytest.mark.parametrize("script", ["px4_sih_multi.sh", "px4_gz_multi.sh"])
def test_sitl_scripts_are_valid_bash(script):
    path = ROOT / "sitl" / script
    assert subprocess.run(["bash", "-n", str(path)]).returncode == 0
    shellcheck = Path(sys.executable).parent / "shellcheck"
    if shellcheck.exists():
        r = subprocess.run([str(shellcheck), "-x", "-P", str(ROOT / "sitl"), str(path)], capture_output=True,
                           text=True)
        assert r.returncode == 0, r.stdout


def test_sih_script_starts_one_instance_per_plan_at_its_home(tmp_path):
    build = _fake_px4_build(tmp_path)
    plans = [str(PLANS / f"uav{i}.yaml") for i in range(3)]
    env = {**ENV, "UTM4D": f"{sys.executable} -m utm4d.cli", "WORK": str(tmp_path / "work")}
    r = subprocess.run(["bash", str(ROOT / "sitl" / "px4_sih_multi.sh"), "-p", str(tmp_path), "-b", str(build),
                        *plans], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    homes = subprocess.run([sys.executable, "-m", "utm4d.cli", "sim", "--print-homes", *plans], cwd=ROOT,
                           env=ENV, capture_output=True, text=True).stdout.split("\n")
    for i in range(3):
        rec = (tmp_path / "work" / str(i) / "fake.txt").read_text().splitlines()
        assert rec[0] == f"args -i {i} -d {build}/etc"
        assert rec[1] == f"cwd {tmp_path / 'work' / str(i)}"
        _, port, sysid, lat, lon, alt = homes[i].split()
        assert int(port) == 14540 + i and int(sysid) == i + 1
        assert f"PX4_HOME_LAT={lat}" in rec and f"PX4_HOME_LON={lon}" in rec and f"PX4_HOME_ALT={alt}" in rec
        assert "PX4_SYS_AUTOSTART=10040" in rec and "PX4_SIM_MODEL=sihsim_quadx" in rec
    assert "udpin://0.0.0.0:14542" in r.stdout


def test_gz_script_places_vehicles_by_enu_offset(tmp_path):
    build = _fake_px4_build(tmp_path)
    plans = [str(PLANS / f"uav{i}.yaml") for i in range(2)]
    env = {**ENV, "UTM4D": f"{sys.executable} -m utm4d.cli", "WORK": str(tmp_path / "work"),
           "PYTHON": sys.executable, "GZ_START_WAIT": "0"}
    origin = "37.41,-6.0,0"
    r = subprocess.run(["bash", str(ROOT / "sitl" / "px4_gz_multi.sh"), "-p", str(tmp_path), "-b", str(build),
                        "--world-origin", origin, *plans], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    rec0 = (tmp_path / "work" / "0" / "fake.txt").read_text().splitlines()
    rec1 = (tmp_path / "work" / "1" / "fake.txt").read_text().splitlines()
    assert "PX4_GZ_MODEL_POSE=0.00,0.00" in rec0 and not any(x.startswith("PX4_GZ_STANDALONE") for x in rec0)
    assert "PX4_GZ_MODEL_POSE=40.00,-41.00" in rec1 and "PX4_GZ_STANDALONE=1" in rec1  # uav1 starts at (40,-41)
    # plans far from the world are refused
    r = subprocess.run(["bash", str(ROOT / "sitl" / "px4_gz_multi.sh"), "-p", str(tmp_path), "-b", str(build),
                        *plans], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "km from the world origin" in r.stderr


@pytest.mark.slow
async def test_plan_revision_mid_flight_through_the_hook():
    """The hub's hook: a revised plan pushed on ``plan_updates`` is flown from then on; a bad
    one is refused without ending the flight."""
    plan = short_plan()
    revised = np.array([[0.0, 0.0, 4.0, 0.0], [6.0, 2.5, 4.5, 3.0], [10.0, 8.0, 5.0, 6.0]])
    updates: asyncio.Queue = asyncio.Queue()
    seen: list[float] = []

    def on_sample(s):
        seen.append(s.t)
        if len(seen) == 20:  # t = 1 s
            updates.put_nowait(np.zeros((1, 4)))  # not a plan
            updates.put_nowait(revised)

    result, vehicle = await _fly_with_mock(plan, params=quick(), extra_params=QUICK_EXTRA_PARAMS,
                                           plan_updates=updates, on_sample=on_sample)
    text = "\n".join(result.events)
    assert result.status == "completed", text
    assert "plan revision refused" in text and "plan revised: 3 waypoints" in text
    assert result.log.pos[-1] == pytest.approx(revised[-1, :3], abs=0.5)
    assert np.array_equal(result.waypoints, revised) and not vehicle.armed
