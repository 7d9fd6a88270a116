"""Live traffic view (issue 7): event-stream format, the hub's /ws/view and replay routes, and the page
in a real headless Chromium (selenium) during ``utm4d demo --scenario 2 --serve``."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from websockets.asyncio.client import connect

from utm4d.hub import Hub, HubConfig, HubServer, TokenStore
from utm4d.hub_client import HubClient
from utm4d.hub import Journal
from utm4d.hub.liveview import (
    EVENT_KINDS,
    WEB_DIR,
    EventBus,
    EventFrame,
    Hello,
    PlanFrame,
    Snapshot,
    bearing_words,
    flight_sets,
    pair_distances,
    parse_frame,
    revision_change,
)
from utm4d.plans import plan_from_dict, position_at

from hubsim import TOKENS, FakeConn, authority, register

ROOT = Path(__file__).resolve().parent.parent
DELTA, TAU, MARGIN = 4.0, 0.5, 0.5


# ---------------------------------------------------------------------------------------------
# pure parts: frames, bus, geometry


def test_frames_round_trip_and_reject_what_is_not_a_frame():
    ev = EventFrame(seq=3, time=1.5e9, kind="conflict_found", drones=["a", "b"], text="conflict 1 found", data={"conflict": 1})
    doc = json.loads(ev.model_dump_json())
    assert doc["v"] == 1 and doc["type"] == "event" and doc["kind"] in EVENT_KINDS
    assert parse_frame(ev.model_dump_json()) == ev
    snap = Snapshot(seq=4, time=1.5e9, drones=[], pairs=[], conflicts=[])
    assert isinstance(parse_frame(snap.model_dump_json()), Snapshot)
    for bad in ['{"v": 2, "type": "event"}', '{"v": 1, "type": "nope"}', "[1]", '{"v": 1, "type": "snapshot", "seq": 1}']:
        with pytest.raises(ValueError):
            parse_frame(bad)


async def test_bus_broadcasts_keeps_a_backlog_and_drops_slow_subscribers():
    bus = EventBus(backlog=3, queue_size=2)
    frames = [EventFrame(seq=k, time=float(k), kind="drone_flying", drones=["a"], text=str(k)) for k in range(5)]
    with bus.subscribe() as fast, bus.subscribe() as slow:
        assert len(bus) == 2
        bus.publish(frames[0], keep=True)
        assert json.loads(await fast.__anext__())["seq"] == 0
        bus.publish(frames[1], keep=True)
        assert json.loads(await fast.__anext__())["seq"] == 1
        bus.publish(frames[2], keep=True)  # slow now holds 0, 1 (full): dropped, never blocks
        assert slow.dropped and len(bus) == 1 and bus.dropped == 1
        assert [json.loads(t)["seq"] async for t in slow] == [0, 1]  # drains what it had, then ends
        bus.publish(frames[3], keep=True)
        bus.publish(frames[4])  # not kept for late subscribers
    assert len(bus) == 0
    assert [json.loads(t)["seq"] for t in bus.backlog] == [1, 2, 3]


def test_revision_change_marks_moved_segments_and_the_largest_displacement():
    prev = np.array([[0, 0, 10, 0], [10, 0, 10, 5], [20, 0, 10, 10], [30, 0, 10, 15]], float)
    new = prev.copy()
    new[2, :3] = [20, 6, 11]  # the revision pushes waypoint 2 north by 6 m and up by 1 m
    changed, move = revision_change(prev, new)
    assert changed.tolist() == [False, True, True]
    assert move["deviation"] == pytest.approx(np.hypot(6, 1))
    assert move["bearing"] == pytest.approx(0.0) and move["climb"] == pytest.approx(1.0) and move["time"] == 10
    assert bearing_words(move["east"], move["north"], move["climb"]) == "north 6.0 m, 1.0 m up"
    assert bearing_words(-3, -3, 0) == "south-west 4.2 m"
    # waypoints inserted on the same path do not count as changes
    fine = np.array([[0, 0, 10, 0], [5, 0, 10, 2.5], [10, 0, 10, 5], [30, 0, 10, 15]], float)
    assert not revision_change(prev, fine)[0].any()


def test_pair_distances_and_flight_sets():
    i, j, d = pair_distances(np.array([[0, 0, 0], [3, 4, 0], [0, 0, 10]], float))
    assert list(zip(i.tolist(), j.tolist())) == [(0, 1), (0, 2), (1, 2)]
    np.testing.assert_allclose(d, [5, 10, np.sqrt(9 + 16 + 100)])
    regs = [
        {"drone_id": "a", "epoch": 100.0, "waypoints": [[0, 0, 0, 0], [1, 0, 0, 30]]},
        {"drone_id": "b", "epoch": 120.0, "waypoints": [[0, 0, 0, 0], [1, 0, 0, 30]]},  # overlaps a
        {"drone_id": "a", "epoch": 1000.0, "waypoints": [[0, 0, 0, 5], [1, 0, 0, 40]]},  # a later run
    ]
    sets = flight_sets(regs)
    assert [(s["id"], s["start"], s["end"], s["drones"]) for s in sets] == [(1, 100, 150, ["a", "b"]), (2, 1005, 1040, ["a"])]


def test_static_files_ship_inside_the_package_and_need_no_network():
    names = {p.name for p in WEB_DIR.iterdir()}
    assert {"index.html", "app.js", "style.css"} <= names
    for p in WEB_DIR.iterdir():
        text = p.read_text()
        assert "http://" not in text.replace("http://www.w3.org/2000/svg", "") and "https://" not in text, p.name
    # package data: every file of the page (and of the embedded demo plans) is in the wheel
    import fnmatch
    import tomllib

    setup = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "utm4d*" in setup["packages"]["find"]["include"] and setup["packages"]["find"]["namespaces"]
    data = setup["package-data"]
    for d in (WEB_DIR, ROOT / "utm4d" / "data" / "inflight"):
        package = ".".join(d.relative_to(ROOT).parts)
        files = [p.name for p in d.iterdir() if p.is_file()]
        assert files and all(any(fnmatch.fnmatch(f, pat) for pat in data.get(package, [])) for f in files), package


def test_live_view_states_and_separation_alarm_from_hub_state():
    """LiveView.tick on a hub's state (no sockets): flying, alarm below delta, restored, lost, finished."""
    from utm4d.hub import Sample

    hub = Hub(HubConfig(safety_distance=DELTA, tau=TAU, margin=MARGIN), TokenStore(tokens={}))
    now = time.time()
    drones = {}
    for k, (x, prio) in enumerate([(0.0, 1), (20.0, 0)]):
        plan = plan_from_dict({"id": f"d{k}", "priority": prio, "max_speed": 6.0,
                               "waypoints": [[x, 0, 10, 0], [x, 30, 10, 10]]})
        drones[plan.id] = register(hub, plan, now - 2.0, FakeConn())

    def fly(drone_id, x, y, t):
        hub.drones[drone_id].sample = Sample(t - hub.t_ref, np.array([x, y, 10.0]), np.array([0.0, 3.0, 0.0]), 0.0, 0)

    live = hub.live
    fly("d0", 0, 6, now), fly("d1", 20, 6, now)
    snap = live.tick(now)
    assert {d.id: d.state for d in snap.drones} == {"d0": "flying", "d1": "flying"}
    assert snap.pairs[0].distance == pytest.approx(20) and not snap.pairs[0].below
    assert snap.drones[0].heading == pytest.approx(0.0)  # flying north
    fly("d1", 2.5, 6.3, now + 0.25)  # 2.5 m away: below delta = 4 m
    snap = live.tick(now + 0.25)
    assert snap.pairs[0].below and snap.pairs[0].min_distance < DELTA
    fly("d1", 10, 6.6, now + 0.5)
    snap = live.tick(now + 0.5)
    assert not snap.pairs[0].below and snap.pairs[0].min_distance < DELTA  # the minimum flown is kept
    hub.drones["d1"].conn = None  # link gone before its plan ended
    snap = live.tick(now + 0.75)
    assert {d.id: d.state for d in snap.drones}["d1"] == "lost"
    fly("d0", 0, 30, now + 8.5)  # at its final waypoint after the plan end
    snap = live.tick(now + 8.5)
    assert {d.id: d.state for d in snap.drones}["d0"] == "finished"
    kinds = [json.loads(t)["kind"] for t in hub.view_bus.backlog]
    assert kinds == ["drone_registered", "drone_registered", "drone_flying", "drone_flying", "separation_lost",
                     "separation_restored", "drone_lost", "drone_finished"], kinds


# ---------------------------------------------------------------------------------------------
# the hub's stream over a real socket, with simulated drones (perfect tracking)


def straight(drone_id, priority, a, b, duration=8.0, n=9):
    a, b = np.asarray(a, float), np.asarray(b, float)
    wp = [[*(a + (b - a) * k / (n - 1)), duration * k / (n - 1)] for k in range(n)]
    return plan_from_dict({"id": drone_id, "priority": priority, "max_speed": 6.0, "waypoints": wp})


def dipping(drone_id, priority, duration=8.0):
    t = np.linspace(0.0, duration, 17)
    wp = np.column_stack([-12 + 24 * t / duration, 1 + 7 * np.abs(t - duration / 2) / (duration / 2),
                          np.full_like(t, 10.0), t])
    return plan_from_dict({"id": drone_id, "priority": priority, "max_speed": 6.0, "waypoints": wp.tolist()})


async def sim_fly(client: HubClient, until_t: float) -> None:
    while True:
        t = time.time() - client.epoch
        p = position_at(client.plan.waypoints, t)
        v = (position_at(client.plan.waypoints, t + 0.05) - p) / 0.05
        client.update(t, p, v, schedule_offset=0.0)
        if t > until_t:
            return
        await asyncio.sleep(0.05)


@pytest.mark.cpu(1)  # mostly waiting on real time: 0.01-0.2 core measured (tests/heavy.py)
async def test_view_stream_during_a_conflict_and_replay_from_the_journal(tmp_path):
    hub = Hub(HubConfig(safety_distance=DELTA, tau=TAU, horizon=10.0, margin=MARGIN), authority(),
              Journal(tmp_path / "journal.sqlite"))
    frames: list = []
    async with HubServer(hub) as srv:
        async with httpx.AsyncClient(base_url=srv.url) as http:
            page = await http.get("/")
            assert page.status_code == 200 and "app.js" in page.text
            assert (await http.get("/static/app.js")).status_code == 200
            assert (await http.get("/replay/latest")).status_code == 404  # nothing flown yet
        epoch = time.time() + 1.0
        # telemetry at 10 Hz: the view's positions (extrapolated from the last sample) stay fresh
        # through the turn at the closest approach even on a loaded machine
        hi = HubClient(srv.url, straight("hi", 1, (-12, 0, 10), (12, 0, 10)), TOKENS["hi"], epoch=epoch,
                       telemetry_period=0.1)
        lo = HubClient(srv.url, dipping("lo", 0), TOKENS["lo"], epoch=epoch, plan_updates=asyncio.Queue(),
                       telemetry_period=0.1)
        ws = await connect(srv.url.replace("http", "ws") + "/ws/view")

        async def collect() -> None:
            async for text in ws:
                frames.append((time.time(), parse_frame(text)))

        async with hi, lo, asyncio.TaskGroup() as tg:
            reader = tg.create_task(collect())
            await hi.wait_accepted(5)
            await lo.wait_accepted(5)
            await asyncio.gather(sim_fly(hi, 9.0), sim_fly(lo, 9.0))
            await asyncio.sleep(2.5)  # hub notices both finished
            await ws.close()
            await reader
        # a late page gets the backlog: hello, the current plans, then the events so far
        async with connect(srv.url.replace("http", "ws") + "/ws/view") as late:
            first = [parse_frame(await asyncio.wait_for(late.recv(), 5)) for _ in range(3)]
        async with httpx.AsyncClient(base_url=srv.url) as http:
            sets = (await http.get("/replay")).json()["sets"]
            replay = (await http.get("/replay/latest")).json()
            assert (await http.get("/replay/99")).status_code == 404
    kinds = [f.kind for _, f in frames if isinstance(f, EventFrame)]
    assert isinstance(frames[0][1], Hello) and frames[0][1].safety_distance == DELTA
    for k in ("drone_registered", "drone_flying", "conflict_found", "revision_sent", "revision_acked", "drone_finished"):
        assert k in kinds, (k, kinds)
    assert kinds.index("conflict_found") < kinds.index("revision_sent") < kinds.index("revision_acked")
    assert "separation_lost" not in kinds  # the revision kept the flown distance >= delta
    # the revision frame: lo's new plan, the previous one ghosted, changed segments marked
    revs = [f for _, f in frames if isinstance(f, PlanFrame) and f.drone == "lo" and f.revision >= 1]
    assert revs and revs[0].previous is not None and any(revs[0].changed) and not all(revs[0].changed)
    assert not any(isinstance(f, PlanFrame) and f.drone == "hi" and f.revision > 0 for _, f in frames)
    # snapshots pushed at >= 2 Hz, drones moving, the conflict with how it was resolved
    snaps = [(t, f) for t, f in frames if isinstance(f, Snapshot)]
    gaps = np.diff([f.time for _, f in snaps])
    # pushed at 4 Hz; >= 2 Hz overall even on a loaded 2-core machine (a single stall of the event
    # loop under load may stretch one gap, so the rate, the median and a 1 s bound are asserted)
    span = snaps[-1][1].time - snaps[0][1].time
    assert len(snaps) >= 30 and (len(snaps) - 1) / span >= 2.0 and np.median(gaps) <= 0.3 and gaps.max() < 1.0, gaps.max()
    xs = [next(d.position[0] for d in f.drones if d.id == "hi") for _, f in snaps if any(d.id == "hi" and d.position for d in f.drones)]
    assert xs[-1] - xs[0] > 20  # hi flew 24 m east
    last = snaps[-1][1]
    assert {d.id: d.state for d in last.drones} == {"hi": "finished", "lo": "finished"}
    c = last.conflicts[0]
    assert c.drones == ["hi", "lo"] and set(c.markers) == {"hi", "lo"}
    assert c.moves and {mv.drone for mv in c.moves} == {"lo"} and c.moves[0].deviation > 0.5
    pair = [p for _, f in snaps for p in f.pairs]
    assert pair and min(p.min_distance for p in pair) >= DELTA
    # late subscriber
    assert isinstance(first[0], Hello) and all(isinstance(f, PlanFrame) for f in first[1:])
    assert {f.drone for f in first[1:]} == {"hi", "lo"}
    # replay: the run in the journal
    assert len(sets) == 1 and sorted(sets[0]["drones"]) == ["hi", "lo"]
    assert replay["set"]["id"] == 1 and set(replay["drones"]) == {"hi", "lo"}
    assert len(replay["drones"]["lo"]["plans"]) >= 2 and replay["drones"]["lo"]["plans"][1]["source"] == "revision"
    assert len(replay["drones"]["hi"]["telemetry"]) >= 6 and replay["conflicts"]


async def test_view_needs_the_read_token_when_one_is_set(tmp_path):
    cfg = HubConfig(safety_distance=DELTA, tau=TAU)
    cfg.read_token = "read-token-0123456789"
    hub = Hub(cfg, authority(), Journal(tmp_path / "journal.sqlite"))
    async with HubServer(hub) as srv:
        async with httpx.AsyncClient(base_url=srv.url) as http:
            assert (await http.get("/replay")).status_code == 401
            ok = await http.get("/replay", headers={"Authorization": "Bearer read-token-0123456789"})
            assert ok.status_code == 200
        url = srv.url.replace("http", "ws") + "/ws/view"
        async with connect(url + "?token=read-token-0123456789") as ws:
            assert isinstance(parse_frame(await asyncio.wait_for(ws.recv(), 5)), Hello)
        async with connect(url + "?read_token=read-token-0123456789") as ws:  # the HTTP routes' name too
            assert isinstance(parse_frame(await asyncio.wait_for(ws.recv(), 5)), Hello)
        from websockets.exceptions import InvalidStatus

        for bad in ("", "?token=wrong-token-0123456789"):
            with pytest.raises(InvalidStatus) as e:  # refused at the handshake: no frame at all
                async with connect(url + bad):
                    pass
            assert e.value.response.status_code == 403


# ---------------------------------------------------------------------------------------------
# the page in a real headless Chromium during `utm4d demo --scenario 2 --serve`

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
DEMO_ARGS = ["demo", "--scenario", "2", "--serve"]
ARTIFACTS = ROOT / "artifacts"
CHROME_ARGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run", "--window-size=1400,900",
)


def _browser(profile: str):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in CHROME_ARGS:
        opts.add_argument(a)
    opts.add_argument(f"--user-data-dir={profile}")
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)


def _wait(pred, timeout: float, what: str, poll: float = 0.2):
    t0 = time.monotonic()
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"page: {what} not seen within {timeout:g} s")
        time.sleep(poll)


def _js_errors(logs: list[dict]) -> list[dict]:
    return [e for e in logs if e.get("level") == "SEVERE"]


@pytest.mark.slow
@pytest.mark.skipif(not (os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)),
                    reason="needs Debian packages chromium and chromium-driver (/usr/bin/chromium, /usr/bin/chromedriver)")
@pytest.mark.cpu(3)
def test_page_in_headless_chromium_during_demo_scenario_2(tmp_path):
    pytest.importorskip("selenium", reason="selenium (test extra) not installed")
    import re

    ARTIFACTS.mkdir(exist_ok=True)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    demo = subprocess.Popen(
        [sys.executable, "-m", "utm4d.cli", *DEMO_ARGS], cwd=ROOT, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )
    lines: list[str] = []
    drv = None
    try:
        url = None
        t0 = time.monotonic()
        while url is None:
            line = demo.stdout.readline()
            assert line or demo.poll() is None, "demo exited:\n" + "".join(lines)
            lines.append(line)
            m = re.search(r"(http://127\.0\.0\.1:\d+)", line)
            url = m.group(1) if m else None
            assert time.monotonic() - t0 < 30, "no hub URL printed:\n" + "".join(lines)
        # keep reading the demo's output in the background (a full pipe would block it)
        import threading

        def pump() -> None:
            for ln in demo.stdout:
                lines.append(ln)

        reader = threading.Thread(target=pump, daemon=True)
        reader.start()
        drv = _browser(str(tmp_path / "chromium-profile"))
        drv.get(url + "/")
        # read the page's state atomically in JS (it re-renders every snapshot: no stale elements)
        js = drv.execute_script
        rows = lambda: dict(js("return [...document.querySelectorAll('#drones tbody tr.drone')]"  # noqa: E731
                               ".map(r => [r.dataset.id, r.dataset.state])"))
        positions = lambda: {k: tuple(v) for k, v in js(  # noqa: E731
            "return [...document.querySelectorAll('#drones-layer g.drone')]"
            ".map(g => [g.dataset.id, [+g.dataset.x, +g.dataset.y]])")}
        events = lambda: js("return [...document.querySelectorAll('#events li')]"  # noqa: E731
                            ".map(li => [li.dataset.kind, li.textContent])")
        kinds = lambda: {k for k, _ in events()}  # noqa: E731
        count = lambda sel: js("return document.querySelectorAll(arguments[0]).length", sel)  # noqa: E731

        _wait(lambda: len(rows()) == 3, 40, "three drones")
        assert sorted(rows()) == ["uav0", "uav1", "uav2"]
        _wait(lambda: len(positions()) == 3 and set(rows().values()) == {"flying"}, 40, "three drones flying")
        p1 = positions()
        time.sleep(3.0)
        p2 = positions()
        for k in ("uav0", "uav1", "uav2"):
            assert np.hypot(p2[k][0] - p1[k][0], p2[k][1] - p1[k][1]) > 3.0, (k, p1[k], p2[k])  # ~2.7 m/s for 3 s
        _wait(lambda: {"conflict_found", "revision_sent"} <= kinds(), 40, "conflict and revision events")
        texts = [t for _, t in events()]
        assert any("conflict" in t and "uav0" in t and "uav1" in t for t in texts), texts
        assert any("revision 1 sent to uav0" in t for t in texts), texts
        # the revised plan, its ghost, the changed segments and the conflict markers are drawn
        assert count("#plans [data-ghost='uav0']") and count("#plans [data-changed='uav0']")
        assert count("#markers [data-conflict]") >= 2
        assert not count("#plans [data-ghost='uav1']") and not count("#plans [data-ghost='uav2']")  # untouched
        time.sleep(2.0)
        shot = ARTIFACTS / "webui.png"
        drv.save_screenshot(str(shot))
        assert shot.stat().st_size > 10_000
        errors = _js_errors(drv.get_log("browser"))
        assert not errors, errors
        # after the run: every drone finished, no alarm, then replay the run from the journal
        _wait(lambda: set(rows().values()) == {"finished"}, 60, "all drones finished")
        _wait(lambda: any("run over" in ln for ln in lines), 30, "the demo's run-over line")  # the hub held up
        assert js("return document.getElementById('alarm').hidden")  # scenario 2: flown distance >= delta
        drv.get(url + "/?replay=latest&play=0&t=20")
        _wait(lambda: len(positions()) == 3, 20, "replayed drones")
        assert not js("return document.getElementById('replaybar').hidden")
        assert {"conflict_found", "revision_sent"} <= kinds()
        before = positions()
        js("const s = document.getElementById('slider'); s.value = 30; s.dispatchEvent(new Event('input'));")
        after = positions()
        assert np.hypot(after["uav2"][0] - before["uav2"][0], after["uav2"][1] - before["uav2"][1]) > 10
        drv.save_screenshot(str(ARTIFACTS / "webui-replay.png"))
        errors = _js_errors(drv.get_log("browser"))
        assert not errors, errors
        # --serve keeps the hub up until Ctrl-C
        assert demo.poll() is None, "".join(lines)
    finally:
        if drv is not None:
            drv.quit()
        if demo.poll() is None:
            os.killpg(demo.pid, signal.SIGINT)
            try:
                demo.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(demo.pid, signal.SIGKILL)
                demo.wait(5)
    assert demo.returncode == 0, "".join(lines)  # Ctrl-C after the run is the normal end of --serve
    assert any("live page: http://127.0.0.1:" in ln for ln in lines), "".join(lines)
