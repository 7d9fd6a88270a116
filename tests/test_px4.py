"""The real autopilot in the loop: real PX4 SITL SIH instances (the ``px4`` fixture, tests/px4.py),
flown through MAVSDK by ``utm4d fly``, the hub and the demo.

Skipped with the reason unless ``UTM4D_PX4_SITL`` names a PX4 SITL build folder (``.ci/run`` sets
it to ``../shared/px4-sitl`` when that exists). Every flight runs in real time (marked slow).
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pymap3d
import pytest

from px4 import TruthListener, UdpRelay, px4_build
from utm4d.flight import fly
from utm4d.follower import DEFAULT_FOLLOWER, FOLLOWERS
from utm4d.mock_vehicle import DEFAULT_HOME, plan_home
from utm4d.plans import Origin, Plan, load_plans

# cpu(2): one or two PX4s (each about 0.2 core) and their flights (tests/heavy.py). The CPU tokens,
# not one xdist worker flying them one after the other (until 2026-12-23), keep several real PX4s
# from starving the 2 cores: in one worker they were the suite's critical path (395 s in a row).
pytestmark = [pytest.mark.px4, pytest.mark.slow, pytest.mark.cpu(2)]

ROOT = Path(__file__).resolve().parents[1]
PLANS = ROOT / "flightplans"
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
ORIGIN = Origin(lat=37.41, lon=-6.0, alt=0.0)


def short_plan(pid: str = "short", start=(0.0, 0.0), length: float = 12.0, duration: float = 6.0) -> Plan:
    """A short level leg east at 5 m from ``start`` (ENU m of the shared origin)."""
    x, y = start
    wp = np.array([[x, y, 5.0, 0.0], [x + length, y, 5.0, duration]])
    return Plan(pid, 0, 4.0, wp, ORIGIN)


def home_of(plan: Plan) -> tuple[float, float, float]:
    return plan_home(plan, DEFAULT_HOME)


# ------------------------------------------------------------------------------ fly on real PX4


async def test_offboard_loss_makes_real_px4_fail_safe_and_the_flight_goes_on(px4):
    """The link cut for 3 s mid-plan (a relay drops every packet both ways): PX4 leaves offboard
    for its failsafe, AUTO.RTL, within COM_OF_LOSS_T (+ a heartbeat); the failsafe first holds
    (COM_FAIL_ACT_T, 5 s), so when the setpoints are back within it PX4 returns to offboard by
    itself (fly takes the vehicle back otherwise); fly says so and completes the plan."""
    plan = short_plan(length=30.0, duration=14.0)
    inst = px4(home=home_of(plan))
    relay = await UdpRelay(inst.api_port).open()
    seen: list[float] = []
    cut: dict[str, float] = {}

    async def cut_link():
        while not seen or seen[-1] < 3.0:
            await asyncio.sleep(0.05)
        cut["at"] = time.monotonic()
        relay.up = False
        await asyncio.sleep(3.0)
        relay.up = True
        cut["back"] = time.monotonic()

    cutter = asyncio.create_task(cut_link())
    try:
        result = await fly(plan, relay.url, on_sample=lambda s: seen.append(s.t), connect_timeout_s=60.0,
                           link_loss_timeout_s=20.0)
        await cutter
    finally:
        cutter.cancel()
        relay.close()
    text = "\n".join(result.events)
    modes = [(round(t - cut["at"], 2), main, sub) for t, main, sub, _ in relay.modes if t >= cut["at"] - 1.0]
    assert "link lost" in text and "link back" in text, text
    assert result.status == "completed", (text, modes)
    offboard = 6
    failsafe = [(dt, main, sub) for dt, main, sub in modes if 0 <= dt <= 3.0 and main != offboard]
    assert failsafe, f"PX4 stayed in offboard during the loss: {modes}"
    assert failsafe[0][0] <= 1.0 + 1.2, modes  # COM_OF_LOSS_T 1 s + the 1 Hz heartbeat
    assert (failsafe[0][1], failsafe[0][2]) == (4, 5), modes  # AUTO.RTL
    after = [(dt, main) for dt, main, _ in modes if 3.0 + 2.5 < dt < 3.0 + 6.0]  # (then it lands)
    assert after and all(main == offboard for _, main in after), modes  # offboard again
    assert result.log.pos[-1] == pytest.approx(plan.waypoints[-1, :3], abs=0.8)


async def test_enu_ned_two_real_px4_at_different_homes_fly_in_one_frame(px4):
    """Two PX4 instances booted at different homes (57 m apart), each with its own local NED
    origin: both flights land in the plans' one ENU frame, and the SIH ground truth of each
    vehicle (geodetic, HIL_STATE_QUATERNION), mapped into that frame independently of our
    frame code, is where the flown log says (within the EKF's wander)."""
    plans = [short_plan("a", (0.0, 0.0)), short_plan("b", (40.0, -41.0))]
    insts = [px4(home=home_of(p)) for p in plans]
    truths = [await TruthListener(i.instance).open() for i in insts]
    try:
        results = await asyncio.gather(*(fly(p, i.url, connect_timeout_s=60.0, drones_in_process=2)
                                         for p, i in zip(plans, insts)))
    finally:
        for tr in truths:
            tr.close()
    for p, r, tr in zip(plans, results, truths):
        assert r.status == "completed", r.events
        assert r.log.pos[0, :2] == pytest.approx(p.waypoints[0, :2], abs=2.0)
        assert r.log.pos[-1] == pytest.approx(p.waypoints[-1, :3], abs=0.8)
        assert tr.samples, "no SIH ground truth received"
        # truth at the end of the flight log (the drone holds there before landing)
        lat, lon, alt = np.median(np.array([s[1:] for s in tr.samples[-400:-200]]), axis=0)
        e, n, u = pymap3d.geodetic2enu(lat, lon, alt, ORIGIN.lat, ORIGIN.lon, ORIGIN.alt)
        assert np.hypot(e - p.waypoints[-1, 0], n - p.waypoints[-1, 1]) < 2.5, (p.id, e, n)
    start_gap = np.linalg.norm(results[1].log.pos[0, :2] - results[0].log.pos[0, :2])
    assert start_gap == pytest.approx(np.hypot(40.0, 41.0), abs=3.0)


# The errors of a whole plan per follower on real PX4 (the paper's straight plan). Bounds: what
# these followers get on real PX4 SITL (README, measured over several flights) with a margin for
# a loaded machine; the default follower's are its goals (issue 12) with 50 % margin.
# The velocity followers' time bound: on `single` PX4's own flights spread up to 0.368 s (carrot)
# and 0.331 s (feedforward) over 6 flights each, flown alone on a pinned core (README table,
# 2026-12-23); 0.3 s failed the suite on a 0.332 s feedforward flight.
FOLLOWER_BOUNDS = {  # follower -> (space mean m, time mean s, finish tolerance s)
    "carrot": (0.45, 0.5, 1.0),
    "feedforward": (0.45, 0.5, 1.0),
    "predictive": (0.45, 0.5, 1.0),
    "trajectory": (0.09, 0.1, 1.0),
    "constant": (0.45, None, None),
}


@pytest.mark.cpu(6)  # 0.6 core measured alone (machine-wide, 2026-12-23); 6 tokens keep CPU-bound tests away (feedforward 0.34 s beside them)
async def test_a_whole_plan_per_follower_on_real_px4(px4):
    """The paper's straight plan flown by every follower, all at once (one PX4 each): completed,
    the errors within their bounds, the 4D followers on schedule, the default never faster than
    the plan's max speed."""
    plan = load_plans([PLANS / "single.yaml"]).plans[0]
    insts = [px4(home=home_of(plan)) for _ in FOLLOWERS]
    results = await asyncio.gather(*(fly(plan, i.url, follower=f, connect_timeout_s=60.0, name=f"fly {f}",
                                         drones_in_process=len(FOLLOWERS))
                                     for f, i in zip(FOLLOWERS, insts)))
    for follower, result in zip(FOLLOWERS, results):
        assert result.status == "completed", (follower, result.events)
        m = result.metrics
        space, time_mean, finish = FOLLOWER_BOUNDS[follower]
        assert m["space_error"]["mean"] <= space, (follower, m["space_error"])
        if time_mean is not None:
            assert m["time_error"]["mean"] <= time_mean, (follower, m["time_error"])
            assert m["finish_time"] == pytest.approx(plan.waypoints[-1, 3], abs=finish), follower
        if follower == DEFAULT_FOLLOWER:  # never faster than the plan's max speed
            assert m["max_speed_flown"] <= plan.max_speed, m["max_speed_flown"]


async def test_every_parameter_the_mock_shows_is_real_px4s_with_its_value(px4):
    """PARAM_REQUEST_READ of every parameter the mock lists, on a freshly booted real PX4 SIH: PX4
    has each (a model-only term would be unknown there) and reports the mock's default (PX4's
    multicopter defaults, e.g. RTL_RETURN_ALT 30 m from rc.mc_defaults, not the 60 m of the
    parameter's own metadata)."""
    from pymavlink.dialects.v20 import common as mavlink

    from test_mock_vehicle import RawGcs
    from utm4d.mock_vehicle import MockConfig, MockVehicle

    inst = px4()
    gcs = await RawGcs.open(inst.api_port)
    try:
        await gcs.wait("HEARTBEAT", timeout=60.0)
        differ, unknown = {}, []
        for name, (value, _) in MockVehicle(MockConfig()).params.items():
            got = None
            for _ in range(3):  # UDP: ask again if the answer was lost
                gcs.messages.clear()  # (wait scans what came since; PX4 streams telemetry meanwhile)
                since = time.monotonic()
                gcs.mav.param_request_read_send(inst.sysid, mavlink.MAV_COMP_ID_AUTOPILOT1, name.encode(), -1)
                try:
                    got = await gcs.wait("PARAM_VALUE", lambda m, n=name: m.param_id == n, timeout=1.5, since=since)
                    break
                except AssertionError:  # RawGcs.wait: none within the timeout
                    continue
            if got is None:
                unknown.append(name)
            elif got.param_value != pytest.approx(value, rel=1e-6):
                differ[name] = (value, got.param_value)
    finally:
        gcs.close()
    assert not unknown, f"the mock lists parameters real PX4 does not answer: {unknown}"
    assert not differ, f"mock default vs real PX4: {differ}"


# ------------------------------------------------------------------------------ the hub, the demo


@pytest.mark.cpu(4)
def test_demo_px4_hub_with_three_real_px4_instances(tmp_path):
    """``utm4d demo --px4 DIR`` (scenario 2): the hub, three real PX4 SIH instances started and
    stopped by the demo, three flights: all complete, the hub revises only uav0, and the flown
    distances stay >= delta; no PX4 is left running."""
    build = px4_build()
    out = tmp_path / "plots"
    r = subprocess.run([sys.executable, "-m", "utm4d.cli", "demo", "--px4", str(build), "--json",
                        "--plot", str(out)], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads(r.stdout)
    assert "3 real PX4 SITL (SIH) instances" in r.stderr
    by_id = {d["id"]: d for d in doc["drones"]}
    assert all(d["status"] == "completed" for d in doc["drones"]), doc["drones"]
    assert by_id["uav0"]["revisions"] >= 1 and by_id["uav1"]["revisions"] == 0
    for d in doc["drones"]:
        assert abs(d["finish_error"]) < 1.0, d
    for pair in doc["pairs"]:  # on failure: every drone's errors and the hub's events, to tell why
        assert not pair["below_safety_distance"], (pair, doc["drones"], doc["conflicts"], doc["events"])
    assert (out / "scenario2_distances.png").is_file()
    left = subprocess.run(["pgrep", "-f", str(build / "bin" / "px4")], capture_output=True, text=True).stdout
    assert not left.strip() or all(not _is_ours(int(pid), build) for pid in left.split())


def _is_ours(pid: int, build: Path) -> bool:
    try:
        return str(build) in os.readlink(f"/proc/{pid}/exe") and "utm4d-demo" in os.readlink(f"/proc/{pid}/cwd")
    except OSError:
        return False


# ------------------------------------------------------------------------------ sitl/ scripts


def test_sih_script_runs_a_prebuilt_build_folder_and_fly_flies_it(tmp_path):
    """README's PX4 section for real: ``sitl/px4_sih_multi.sh --build DIR`` starts one PX4 per plan
    at its home; ``utm4d fly`` (the real CLI) flies it: healthy and armable, arm, take off, offboard
    to the first waypoint, the plan at 20 Hz, hold, land, disarmed, exit 0 and the metrics; Ctrl-C
    (SIGINT) stops every PX4 the script started."""
    from utm4d import px4sitl

    build = px4_build()
    n, fd = _claim_waiting()  # held while the script's PX4 runs: no other test takes this N
    plan_file = tmp_path / "short.yaml"
    plan_file.write_text("id: short\nmax_speed: 4.0\norigin: {lat: 37.41, lon: -6.0, alt: 0.0}\n"
                         "waypoints:\n  - {x: 0, y: 0, z: 5, t: 0}\n  - {x: 12, y: 0, z: 5, t: 6}\n")
    env = {**ENV, "UTM4D": f"{sys.executable} -m utm4d.cli", "WORK": str(tmp_path / "work")}
    # the script as a user's shell starts it: SIGINT at its default and not blocked. A signal ignored
    # when bash starts cannot be trapped, and in a full run this test's xdist worker has passed
    # SIGINT on ignored or blocked (both loaded dry runs of 2026-12-21: the script never saw Ctrl-C;
    # alone it passes); the failure message below reads the script's own signal state.
    script = subprocess.Popen(["bash", str(ROOT / "sitl" / "px4_sih_multi.sh"), "--build", str(build),
                               "--first-instance", str(n), str(plan_file)], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                              preexec_fn=_default_sigint)
    try:
        r = subprocess.run([sys.executable, "-m", "utm4d.cli", "fly", str(plan_file), "--connect",
                            f"udpin://127.0.0.1:{px4sitl.API_PORT_BASE + n}", "--json", "--connect-timeout", "60"],
                           cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=240)
        assert r.returncode == 0, r.stderr[-3000:]
        doc = json.loads(r.stdout)
        assert doc["status"] == "completed" and doc["follower"] == DEFAULT_FOLLOWER
        for step in ("armed", "took off to ", "offboard: to the first waypoint", "following plan short",
                     "landed and disarmed"):
            assert step in r.stderr, step
        assert doc["finish_time"] == pytest.approx(6.0, abs=0.6)
        assert doc["space_error"]["mean"] < 0.5
    finally:
        script.send_signal(signal.SIGINT)
        stuck = False
        try:
            out, err = script.communicate(timeout=60)
        except subprocess.TimeoutExpired:  # never leave its PX4 running
            stuck = _signal_state(script.pid)
            os.killpg(script.pid, signal.SIGTERM)
            out, err = script.communicate(timeout=30)
        finally:
            os.close(fd)
    assert not stuck, f"the script did not stop within 60 s of SIGINT (SIGTERM then did; {stuck}): {err[-2000:]}"
    assert f"utm4d fly PLAN --connect udpin://0.0.0.0:{14540 + n}" in out, out
    assert "stopping 1 PX4 instance(s)" in err, err
    assert px4sitl._px4_lock_free(n), "the script left its PX4 running"


def _default_sigint() -> None:
    """In the child before exec: SIGINT at its default disposition and unblocked."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _signal_state(pid: int) -> str:
    """The SigBlk / SigIgn / SigCgt masks of process ``pid`` (SIGINT is bit 2, 0x2)."""
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except OSError as e:
        return f"no /proc status: {e}"
    return " ".join(x.replace("\t", "") for x in lines if x.startswith(("SigBlk", "SigIgn", "SigCgt")))


def _claim_waiting():
    from px4 import WAIT_FOR_INSTANCE_S
    from utm4d import px4sitl

    deadline = time.monotonic() + WAIT_FOR_INSTANCE_S
    while True:
        try:
            return px4sitl.claim_instance()
        except px4sitl.Px4Error:
            if time.monotonic() > deadline:
                raise
            time.sleep(1.0)
