"""Hub reliability under faults, bad input and impersonation (issue 6), over real sockets.

Simulated drones fly their client's current plan with perfect tracking (no MAVSDK: it adds nothing
to what is tested here) and talk to the hub through :class:`utm4d.hub_client.HubClient` or raw
WebSockets. The restart test runs the real ``utm4d serve`` as a subprocess and SIGKILLs it.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from utm4d import messages as m
from utm4d.hub import Hub, HubConfig, HubServer, add_drone, read_tokens
from utm4d.hub_client import HubClient, drone_link_url
from utm4d.hub import Journal
from utm4d.plans import Plan, plan_from_dict, position_at

from hubsim import PRIORITY, TOKENS, SimDrone, authority, crossing_pair, flown_min_distance, stop_processes

DELTA, TAU, MARGIN = 4.0, 0.5, 0.5


def line(drone_id: str, priority: int, a, b, duration: float, n: int | None = None) -> Plan:
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = n or int(duration / TAU) + 1
    wp = [[*(a + (b - a) * k / (n - 1)), duration * k / (n - 1)] for k in range(n)]
    return plan_from_dict({"id": drone_id, "priority": priority, "max_speed": 8.0, "waypoints": wp})


def dipping(drone_id: str, priority: int, duration: float, y0: float = 8.0, y_min: float = 1.0) -> Plan:
    """Along x at y = y0, dipping to y_min at mid-plan: y_min m from a `line` along y = 0."""
    t = np.linspace(0.0, duration, int(duration / TAU) + 1)
    wp = np.column_stack([-12 + 24 * t / duration, y_min + (y0 - y_min) * np.abs(t - duration / 2) / (duration / 2),
                          np.full_like(t, 10.0), t])
    return plan_from_dict({"id": drone_id, "priority": priority, "max_speed": 8.0, "waypoints": wp.tolist()})


def min_distance(a: SimDrone, b: SimDrone) -> float:
    return flown_min_distance(a, b)


async def until(pred, timeout: float = 5.0, what: str = "condition") -> None:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


def inproc_hub(tmp_path, **kw) -> Hub:
    cfg = HubConfig(safety_distance=DELTA, tau=TAU, horizon=kw.pop("horizon", 10.0), margin=MARGIN, **kw)
    return Hub(cfg, authority(), Journal(tmp_path / "journal.sqlite"))


async def raw_register(url: str, drone_id: str, token: str, plan: Plan, epoch: float | None = None):
    ws = await connect(drone_link_url(url))
    reg = m.Register(id=drone_id, token=token, epoch=epoch or time.time(), plan=m.PlanBody.from_plan(plan))
    await ws.send(m.dump(reg))
    return ws, m.parse_hub_message(await asyncio.wait_for(ws.recv(), 5))


async def expect_error(ws, code: str | None = None) -> m.Error:
    reply = m.parse_hub_message(await asyncio.wait_for(ws.recv(), 5))
    assert isinstance(reply, m.Error), reply
    if code is not None:
        assert reply.code == code, reply
    return reply


async def is_closed(ws, timeout: float = 5.0) -> bool:
    try:
        while True:
            await asyncio.wait_for(ws.recv(), timeout)
    except ConnectionClosed:
        return True
    except asyncio.TimeoutError:
        return False


# ---------------------------------------------------------------------------------------------
# restart: SIGKILL the real `utm4d serve` mid-flight, restart it on the same --db


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_serve(tmp_path: Path, port: int, *extra: str) -> tuple[subprocess.Popen, str]:
    cmd = [sys.executable, "-m", "utm4d.cli", "serve", "--port", str(port), "--tokens", str(tmp_path / "tokens.yaml"),
           "--db", str(tmp_path / "hub.sqlite"), "--delta", str(DELTA), "--tau", str(TAU), "--margin", str(MARGIN),
           "--horizon", "10", "--lost-after", "1.5", "--log-level", "info", *extra]
    log = open(tmp_path / f"serve-{time.monotonic_ns()}.log", "w")
    proc = subprocess.Popen(cmd, stderr=log, stdout=subprocess.DEVNULL, cwd=tmp_path)
    url = f"http://127.0.0.1:{port}"
    t0 = time.monotonic()
    while time.monotonic() - t0 < 60:
        assert proc.poll() is None, (tmp_path / log.name).read_text()
        try:
            if httpx.get(f"{url}/health", timeout=1).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        time.sleep(0.05)
    proc.kill()
    raise AssertionError("utm4d serve did not start")


def journal_rows(db: Path) -> tuple[list[tuple], list[tuple]]:
    """(drone, revision, source, waypoints) of every plan row; (id, drones) of every conflict."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        plans = con.execute("SELECT drone_id, revision, source, waypoints FROM plans ORDER BY recorded").fetchall()
        conflicts = con.execute("SELECT id, drone_a, drone_b FROM conflicts ORDER BY id").fetchall()
    finally:
        con.close()
    return plans, conflicts


@pytest.mark.slow
async def test_sigkill_restart_loses_nothing_and_flights_carry_on(tmp_path):
    tokens = tmp_path / "tokens.yaml"
    tok = {d: add_drone(tokens, d, PRIORITY[d]) for d in ("hi", "lo")}
    port = free_tcp_port()
    proc, url = await asyncio.to_thread(start_serve, tmp_path, port)
    procs = [proc]
    try:
        epoch = time.time() + 0.5
        duration = 12.0
        hi = HubClient(url, line("hi", 1, (-12, 0, 10), (12, 0, 10), duration), tok["hi"], epoch=epoch,
                       backoff=(0.2, 0.5))
        lo = HubClient(url, dipping("lo", 0, duration), tok["lo"], epoch=epoch, backoff=(0.2, 0.5))
        async with hi, lo:
            await hi.wait_accepted(10)
            await lo.wait_accepted(10)
            a, b = SimDrone(hi), SimDrone(lo)
            flights = [asyncio.create_task(a.fly(duration + 0.3)), asyncio.create_task(b.fly(duration + 0.3))]
            try:
                await until(lambda: lo.revision >= 1, 8, "a revision for lo")
                await asyncio.sleep(1.0)  # telemetry journalled, revision acked
                async with httpx.AsyncClient(base_url=url) as http:
                    before = (await http.get("/plans/lo")).json()
                plans_before, conflicts_before = journal_rows(tmp_path / "hub.sqlite")
                proc.send_signal(signal.SIGKILL)  # mid-flight, no shutdown at all
                proc.wait(10)
                killed_at = time.time() - epoch
                assert killed_at < duration / 2 - 0.5  # before the closest approach (t = 6 s)
                proc, url2 = await asyncio.to_thread(start_serve, tmp_path, port)
                procs.append(proc)
                assert url2 == url
                async with httpx.AsyncClient(base_url=url) as http:
                    after = (await http.get("/plans/lo")).json()
                    # the same revision and plan as before the kill, restored from the journal
                    assert after["revision"] == before["revision"]
                    np.testing.assert_allclose(after["waypoints"], before["waypoints"])
                    assert [h["revision"] for h in after["history"]][: len(before["history"])] == \
                        [h["revision"] for h in before["history"]]
                    await until(lambda: hi.connects >= 2 and lo.connects >= 2 and lo.connected.is_set(), 10,
                                "both drones reconnected")
                    await asyncio.sleep(1.5)
                    traffic = (await http.get("/traffic")).json()
                    by_id = {d["id"]: d for d in traffic["drones"]}
                    assert by_id["lo"]["connected"] and by_id["hi"]["connected"], by_id
                    assert by_id["lo"]["revision"] >= before["revision"]
                    assert traffic["cycles"] >= 2  # monitoring resumed
                await asyncio.gather(*flights)
            finally:
                for f in flights:
                    f.cancel()
                await asyncio.gather(*flights, return_exceptions=True)
        # the flights finished and separation was kept across the restart
        assert a.log[-1][0] - epoch > duration and b.log[-1][0] - epoch > duration
        assert min_distance(a, b) >= DELTA
        # revisions as the drone saw them: strictly increasing, none applied twice
        seen = []
        while not lo.revisions.empty():
            seen.append(lo.revisions.get_nowait().revision)
        assert seen == sorted(set(seen)) and seen[0] == 1
        assert hi.revision == 0
    finally:
        stop_processes(procs)
    plans_after, conflicts_after = journal_rows(tmp_path / "hub.sqlite")
    # no plan, revision or conflict lost: everything journalled before the kill is still there, unchanged
    assert set(plans_before) <= set(plans_after)
    assert set(conflicts_before) <= set(conflicts_after)
    revs = [r[1] for r in plans_after if r[0] == "lo" and r[2] == "revision"]
    assert revs == sorted(set(revs)), revs  # monotonic across the restart, never reused
    assert revs[-1] == max(seen)


# ---------------------------------------------------------------------------------------------
# drone loss and conformance


@pytest.mark.slow
async def test_lost_drone_stays_monitored_on_its_shifted_plan_and_is_never_revised(tmp_path):
    """`hi` goes silent 1 s into the flight (link dropped) while flying 0.5 s late; the conflict
    with `lo` enters the 3 s horizon only after that: the hub keeps `lo` δ apart from where `hi`'s
    plan, shifted by its last offset, puts it, and never revises `hi`."""
    h = inproc_hub(tmp_path, horizon=3.0, lost_after=0.6)
    duration, lag = 12.0, 0.5
    async with HubServer(h) as srv:
        epoch = time.time() + 0.3
        hi = HubClient(srv.url, line("hi", 1, (-12, 0, 10), (12, 0, 10), duration), TOKENS["hi"], epoch=epoch)
        lo = HubClient(srv.url, dipping("lo", 0, duration, y0=30.0), TOKENS["lo"], epoch=epoch)
        async with lo:
            await hi.start()
            await hi.wait_accepted(5)
            await lo.wait_accepted(5)
            a, b = SimDrone(hi, lag=lag), SimDrone(lo)

            async def drop_hi() -> None:
                await asyncio.sleep(max(epoch + 0.8 - time.time(), 0))
                a.silent = True
                await hi.stop()  # link gone; `a` flies on, unheard

            async with asyncio.TaskGroup() as tg:
                tg.create_task(a.fly(duration + lag + 0.2))
                tg.create_task(b.fly(duration + lag + 0.2))
                tg.create_task(drop_hi())
            async with httpx.AsyncClient(base_url=srv.url) as http:
                traffic = (await http.get("/traffic")).json()
                conflicts = (await http.get("/conflicts")).json()
        assert hi.revision == 0 and h.drones["hi"].revision == 0 and h.drones["hi"].history == []
        assert lo.revision >= 1
        kinds = [(e["drone"], e["kind"]) for e in traffic["events"]]
        assert ("hi", "lost") in kinds
        lost = next(e for e in traffic["events"] if e["kind"] == "lost")
        assert lost["schedule_offset"] == pytest.approx(lag)
        first_rev = h.drones["lo"].history[0].issued_at
        assert first_rev > lost["time"]  # resolved against the lost drone, not before it was lost
        assert any(r["drone"] == "lo" for c in conflicts["current"] + conflicts["past"] for r in c["resolution"]["revisions"])
        # flown separation: lo vs where hi really was (its plan, 0.5 s late), never below delta
        assert min_distance(a, b) >= DELTA
        # without the hub the plans come within 1 m (hi 0.5 s late): the test can fail
        la = np.array(a.log)
        planned_lo = position_at(dipping("lo", 0, duration, y0=30.0).waypoints, la[:, 0] - epoch)
        assert np.linalg.norm(planned_lo - la[:, 1:], axis=1).min() < 2.0
        ev = await asyncio.to_thread(h.journal.events)
        assert ("hi", "lost") in [(e["drone_id"], e["kind"]) for e in ev]


@pytest.mark.cpu(1)  # mostly waiting on real time: 0.01-0.2 core measured (tests/heavy.py)
async def test_non_conforming_drone_flagged_and_estimated_where_it_really_is(tmp_path):
    """`x` flies 7 m beside its plan: flagged non-conforming; `lo`, whose plan conflicts only with
    where `x` really is (not with `x`'s plan), is revised against it."""
    h = inproc_hub(tmp_path, conformance_distance=3.0, lost_after=2.0)
    duration = 8.0
    async with HubServer(h) as srv:
        epoch = time.time() + 0.3
        x = HubClient(srv.url, line("x", 1, (-12, 0, 10), (12, 0, 10), duration), TOKENS["x"], epoch=epoch)
        lo = HubClient(srv.url, line("lo", 0, (12, 8, 10), (-12, 8, 10), duration), TOKENS["lo"], epoch=epoch)
        async with x, lo:
            await x.wait_accepted(5)
            await lo.wait_accepted(5)
            a, b = SimDrone(x, offset=(0.0, 7.0, 0.0)), SimDrone(lo)
            async with asyncio.TaskGroup() as tg:
                tg.create_task(a.fly(duration + 0.2))
                tg.create_task(b.fly(duration + 0.2))
                await until(lambda: not h.drones["x"].conforming, 5, "x non-conforming")
                async with httpx.AsyncClient(base_url=srv.url) as http:
                    traffic = (await http.get("/traffic")).json()
                    conflicts = (await http.get("/conflicts")).json()
        by_id = {d["id"]: d for d in traffic["drones"]}
        assert by_id["x"]["conforming"] is False and by_id["x"]["deviation"] == pytest.approx(7.0, abs=0.3)
        assert by_id["lo"]["conforming"] is True
        assert conflicts["non_conforming"] == ["x"]
        assert any(e["drone"] == "x" and e["kind"] == "non_conforming" for e in conflicts["events"])
        # x's plan and lo's plan are 8 m apart (> delta + margin): only x's real track conflicts
        assert lo.revision >= 1 and x.revision == 0
        assert min_distance(a, b) >= DELTA
        assert lo.revisions.get_nowait().reason.conflicts[0].other == "x"


# ---------------------------------------------------------------------------------------------
# impersonation, security


async def test_impersonation_is_refused(tmp_path, caplog):
    caplog.set_level(logging.DEBUG)
    h = inproc_hub(tmp_path)
    async with HubServer(h) as srv:
        # A's token to register as B
        ws, reply = await raw_register(srv.url, "lo", TOKENS["hi"], line("lo", 0, (0, 0, 10), (8, 0, 10), 8.0))
        assert isinstance(reply, m.Rejected) and await is_closed(ws)
        assert "lo" not in h.drones
        # B registered for real (raw: it does not ack), conflicting with A, gets a revision
        epoch = time.time()
        b_ws, reply = await raw_register(srv.url, "lo", TOKENS["lo"], dipping("lo", 0, 8.0), epoch)
        assert isinstance(reply, m.Accepted)
        a_ws, reply = await raw_register(srv.url, "hi", TOKENS["hi"], line("hi", 1, (-12, 0, 10), (12, 0, 10), 8.0), epoch)
        assert isinstance(reply, m.Accepted)
        rev = m.parse_hub_message(await asyncio.wait_for(b_ws.recv(), 5))
        assert isinstance(rev, m.PlanRevision) and rev.id == "lo"
        b_before = h.plan_view("lo")
        b_sample = h.drones["lo"].sample
        # telemetry as B on A's link
        await a_ws.send(m.dump(m.Telemetry(time=time.time(), position=[50, 50, 50], velocity=[0, 0, 0], id="lo")))
        await expect_error(a_ws, "forbidden")
        # ack of B's revision on A's link
        await a_ws.send(m.dump(m.Ack(revision=rev.revision)))
        await expect_error(a_ws, "state")
        # register as B on A's (registered) link
        await a_ws.send(m.dump(m.Register(id="lo", token=TOKENS["lo"], epoch=epoch,
                                          plan=m.PlanBody.from_plan(dipping("lo", 0, 8.0)))))
        await expect_error(a_ws, "state")
        assert h.plan_view("lo") == b_before and h.drones["lo"].sample is b_sample
        assert h.drones["lo"].history[-1].acked_at is None  # B never acked; A's ack did not count
        # and A never received B's revisions
        await a_ws.send(m.dump(m.Ack(revision=999)))
        assert (await expect_error(a_ws, "state")).ref == "ack"  # the first frame back is our error
        await a_ws.close()
        await b_ws.close()
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert "register as 'lo' rejected: bad token" in text
    for token in TOKENS.values():
        assert token not in text  # tokens are never logged


async def test_read_token_guards_the_read_api(tmp_path):
    h = inproc_hub(tmp_path, read_token="read-token-0123456789")
    async with HubServer(h) as srv:
        async with httpx.AsyncClient(base_url=srv.url) as http:
            for path in ("/traffic", "/conflicts", "/plans/hi", "/stats", "/openapi.json"):
                assert (await http.get(path)).status_code == 401, path
                bad = await http.get(path, headers={"Authorization": "Bearer read-token-wrong-000000"})
                assert bad.status_code == 401, path
            ok = await http.get("/traffic", headers={"Authorization": "Bearer read-token-0123456789"})
            assert ok.status_code == 200 and ok.json()["drones"] == []
            assert (await http.get("/stats", params={"read_token": "read-token-0123456789"})).status_code == 200
            assert (await http.get("/conflicts", params={"token": "read-token-0123456789"})).status_code == 200
            assert (await http.get("/conflicts", params={"token": "wrong-token-0123456789"})).status_code == 401
            assert (await http.get("/health")).status_code == 200  # liveness stays open
            assert (await http.get("/")).status_code == 200  # the page itself carries no data
        # the drone link is unaffected (per-drone tokens)
        ws, reply = await raw_register(srv.url, "x", TOKENS["x"], line("x", 0, (0, 0, 10), (8, 0, 10), 8.0))
        assert isinstance(reply, m.Accepted)
        await ws.close()


def test_serve_cli_read_token_and_tokens_file_mode(tmp_path):
    port = free_tcp_port()
    proc, url = start_serve(tmp_path, port, "--read-token", "cli-read-token-0123")
    try:
        assert httpx.get(f"{url}/traffic", timeout=5).status_code == 401
        r = httpx.get(f"{url}/traffic", headers={"Authorization": "Bearer cli-read-token-0123"}, timeout=5)
        assert r.status_code == 200
        assert os.stat(tmp_path / "tokens.yaml").st_mode & 0o777 == 0o600
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(20) == 0
    bad = subprocess.run([sys.executable, "-m", "utm4d.cli", "serve", "--lost-after", "0"], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--lost-after" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "utm4d.cli", "serve", "--read-token", "short"], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and "--read-token" in bad.stderr and "short" not in bad.stderr


# ---------------------------------------------------------------------------------------------
# bad input: each gets an error reply or a closed socket; state and other drones untouched


async def test_bad_input_is_refused_and_changes_nothing(tmp_path):
    h = inproc_hub(tmp_path, rate_limit=20.0, rate_burst=10)
    async with HubServer(h) as srv:
        epoch = time.time()
        other, reply = await raw_register(srv.url, "hi", TOKENS["hi"], line("hi", 1, (0, 50, 10), (20, 50, 10), 20.0), epoch)
        assert isinstance(reply, m.Accepted)
        ws, reply = await raw_register(srv.url, "x", TOKENS["x"], line("x", 0, (0, 0, 10), (20, 0, 10), 20.0), epoch)
        assert isinstance(reply, m.Accepted)
        good = m.Telemetry(time=time.time(), position=[1, 0, 10], velocity=[1, 0, 0], revision=0).model_dump()
        await ws.send(json.dumps(good))
        await until(lambda: h.drones["x"].sample is not None)
        state = {k: h.plan_view(k) for k in ("hi", "x")}
        sample = h.drones["x"].sample
        now = time.time()
        cases = [
            ("{not json", "malformed"),
            (json.dumps([1, 2]), "schema"),
            (json.dumps({**good, "type": "nope"}), "schema"),
            (json.dumps({**good, "v": 2}), "version"),
            (json.dumps({**good, "extra": 1}), "schema"),
            (json.dumps(good).replace('"position": [1.0,', '"position": [NaN,'), "schema"),
            (json.dumps(good).replace('"position": [1.0,', '"position": [Infinity,'), "schema"),
            (json.dumps({**good, "position": [1e9, 0, 10]}), "schema"),  # absurd coordinate
            (json.dumps({**good, "velocity": [0, 400, 0]}), "schema"),  # absurd speed (schema bound)
            (json.dumps({**good, "time": now + 1, "velocity": [0, 60, 0]}), "schema"),  # absurd for max_speed
            (json.dumps({**good, "time": now - 3600}), "schema"),  # far in the past
            (json.dumps({**good, "time": now + 3600}), "schema"),  # far in the future
            (json.dumps({**good, "time": now + 1, "revision": 5}), "state"),  # revision never issued
            (json.dumps(good), "state"),  # replayed telemetry
            (json.dumps({"v": 1, "type": "ack", "revision": 1}), "state"),  # ack of nothing
            (m.dump(m.Register(id="x", token=TOKENS["x"], epoch=epoch,
                               plan=m.PlanBody.from_plan(line("x", 0, (0, 0, 10), (20, 0, 10), 20.0)))), "state"),
        ]
        for text, code in cases:
            await ws.send(text)
            await expect_error(ws, code)
            await asyncio.sleep(0.06)  # under the rate limit
        assert {k: h.plan_view(k) for k in ("hi", "x")} == state and h.drones["x"].sample is sample
        assert h.bad_messages >= len(cases)
        # registrations with absurd plans or times are rejected, nothing is adopted
        for body, epoch_ in [
            (line("y", 0, (0, 0, 10), (20, 0, 10), 20.0), now - 3600),  # plan over an hour ago
            (line("y", 0, (0, 0, 10), (20, 0, 10), 20.0), now + 3 * 86400),  # starts in 3 days
        ]:
            tok = TOKENS["lo"]
            w2, reply = await raw_register(srv.url, "lo", tok, body.with_waypoints(body.waypoints), epoch_)
            assert isinstance(reply, m.Rejected) and "bad plan" in reply.reason and await is_closed(w2)
        w2 = await connect(drone_link_url(srv.url))
        reg = json.loads(m.dump(m.Register(id="lo", token=TOKENS["lo"], epoch=now,
                                           plan=m.PlanBody.from_plan(line("lo", 0, (0, 0, 10), (20, 0, 10), 20.0)))))
        reg["plan"]["max_speed"] = 1e6
        await w2.send(json.dumps(reg))
        assert (await expect_error(w2, "schema")) and await is_closed(w2)
        assert "lo" not in h.drones
        # oversized frame: socket closed (1009), the hub carries on
        big = await connect(drone_link_url(srv.url), max_size=None)
        await big.send("x" * (m.MAX_MESSAGE_BYTES + 10))
        assert await is_closed(big)
        assert big.close_code == 1009
        # flood: frames beyond the rate limit are dropped (error once), a sustained flood closes the link
        good2 = {**good, "time": time.time() + 0.5}
        for k in range(60):
            try:
                await ws.send(json.dumps({**good2, "time": good2["time"] + 0.001 * k}))
            except ConnectionClosed:
                break
        codes = []
        try:
            while True:
                codes.append(m.parse_hub_message(await asyncio.wait_for(ws.recv(), 5)).code)
        except ConnectionClosed:
            pass
        assert "rate_limited" in codes and ws.close_code == 1008
        assert h.rate_limited >= 10
        # the other drone is untouched and the hub answers it
        assert h.plan_view("hi") == state["hi"] and h.drones["hi"].conn is not None
        await other.send(m.dump(m.Ack(revision=7)))
        await expect_error(other, "state")
        async with httpx.AsyncClient(base_url=srv.url) as http:
            assert (await http.get("/health")).json()["ok"]
        await other.close()


# ---------------------------------------------------------------------------------------------
# fuzz: random and mutated frames on the WebSocket endpoint (hub in its own thread + event loop)


class ThreadedHub:
    """A HubServer on its own event loop in a thread, so sync (hypothesis) tests can drive it."""

    def __init__(self, hub: Hub):
        self.hub = hub
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self._thread.start()
        self.server = HubServer(hub)
        asyncio.run_coroutine_threadsafe(self.server.start(), self.loop).result(15)
        self.url = self.server.url

    def call(self, fn, *args):
        async def run():
            return fn(*args)
        return asyncio.run_coroutine_threadsafe(run(), self.loop).result(5)

    def close(self) -> None:
        try:
            asyncio.run_coroutine_threadsafe(self.server.stop(), self.loop).result(15)
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(10)
            self.loop.close()


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=20),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=10), kids, max_size=4),
    max_leaves=12,
)


def _valid_messages(now: float) -> list[dict]:
    return [
        {"v": 1, "type": "telemetry", "time": now, "position": [1.0, 2.0, 3.0], "velocity": [0.0, 0.0, 0.0],
         "schedule_offset": 0.0, "revision": 0},
        {"v": 1, "type": "ack", "revision": 1, "accepted": True, "detail": ""},
        {"v": 1, "type": "register", "id": "x", "token": "not-the-token-of-x-000", "epoch": now,
         "plan": {"priority": 0, "max_speed": 8.0, "waypoints": [[0, 0, 10, 0], [10, 0, 10, 10]]}},
        {"v": 1, "type": "error", "code": "internal", "message": "m", "ref": None},
    ]


@st.composite
def frames(draw):
    kind = draw(st.sampled_from(["random", "mutated", "text", "mutated"]))
    if kind == "random":
        return json.dumps(draw(json_values))
    if kind == "text":
        return draw(st.text(max_size=200))
    msg = dict(draw(st.sampled_from(_valid_messages(1.7e9))))
    key = draw(st.sampled_from(sorted(msg) + ["extra"]))
    op = draw(st.sampled_from(["set", "delete"]))
    if op == "delete":
        msg.pop(key, None)
    else:
        msg[key] = draw(json_values)
    text = json.dumps(msg)
    if draw(st.booleans()):  # byte-level mutation
        i = draw(st.integers(0, max(len(text) - 1, 0)))
        text = text[:i] + draw(st.text(max_size=3)) + text[i + 1:]
    return text


@pytest.fixture(scope="module")
def threaded_hub(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fuzz")
    hub = Hub(HubConfig(safety_distance=DELTA, tau=TAU, horizon=5.0, margin=MARGIN, rate_limit=10_000, rate_burst=10_000),
              authority(), Journal(tmp / "journal.sqlite"))
    th = ThreadedHub(hub)
    yield th
    th.close()


def _sync_register(url: str, drone_id: str, stack: contextlib.ExitStack):
    from websockets.sync.client import connect as sync_connect

    ws = stack.enter_context(sync_connect(drone_link_url(url), open_timeout=5))
    plan = line(drone_id, 0, (0, 100 if drone_id == "hi" else 0, 10), (100, 100 if drone_id == "hi" else 0, 10), 600.0, 61)
    ws.send(m.dump(m.Register(id=drone_id, token=TOKENS[drone_id], epoch=time.time(), plan=m.PlanBody.from_plan(plan))))
    assert isinstance(m.parse_hub_message(ws.recv(5)), m.Accepted)
    return ws


@pytest.mark.cpu(1)  # mostly waiting on real time: 0.01-0.2 core measured (tests/heavy.py)
def test_fuzz_hub_stays_up_and_state_is_unchanged(threaded_hub):
    from websockets.exceptions import ConnectionClosed as Closed
    from websockets.sync.client import connect as sync_connect

    th = threaded_hub
    stack = contextlib.ExitStack()
    peer = _sync_register(th.url, "hi", stack)  # the well-formed peer
    link = {"ws": _sync_register(th.url, "x", stack)}  # the fuzzed, registered link
    views = lambda: th.call(lambda: {k: th.hub.plan_view(k) for k in ("hi", "x")})  # noqa: E731
    before = views()
    drones_before = th.call(lambda: sorted(th.hub.drones))
    counter = {"n": 0}

    def peer_answers() -> None:
        counter["n"] += 1
        peer.send(m.dump(m.Ack(revision=10_000 + counter["n"])))
        while True:  # skip anything else the hub sent (nothing expected)
            reply = m.parse_hub_message(peer.recv(5))
            if isinstance(reply, m.Error) and str(10_000 + counter["n"]) in reply.message:
                return

    @settings(max_examples=100, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
    @given(frame=frames(), first=st.booleans())
    def fuzz(frame: str, first: bool) -> None:
        if first:  # as the first frame of a fresh connection: refused, closed, nothing registered
            with sync_connect(drone_link_url(th.url), open_timeout=5) as ws:
                ws.send(frame)
                try:
                    reply = m.parse_hub_message(ws.recv(5))
                    assert isinstance(reply, (m.Error, m.Rejected)), reply
                    ws.recv(5)
                    raise AssertionError("socket left open after a bad first frame")
                except Closed:
                    pass
        else:  # on a registered link: an error reply or nothing; the link may only close on protocol grounds
            try:
                link["ws"].send(frame)
            except Closed:
                link["ws"] = _sync_register(th.url, "x", stack)
        peer_answers()

    try:
        fuzz()
        assert views() == before  # no plan, revision or history changed
        assert th.call(lambda: sorted(th.hub.drones)) == drones_before
        assert th.call(lambda: th.hub.bad_messages) > 50
        assert httpx.get(f"{th.url}/health", timeout=5).json()["ok"]
    finally:
        stack.close()


async def test_silent_link_is_lost_then_recovers(tmp_path):
    """Telemetry stops but the socket stays open: lost after `lost_after`, back when it resumes."""
    h = inproc_hub(tmp_path, lost_after=0.6)
    async with HubServer(h) as srv:
        epoch = time.time()
        ws, reply = await raw_register(srv.url, "x", TOKENS["x"], line("x", 0, (0, 0, 10), (20, 0, 10), 20.0), epoch)
        assert isinstance(reply, m.Accepted)
        tel = lambda: m.dump(m.Telemetry(time=time.time(), position=[0.5, 0, 10], velocity=[1, 0, 0]))  # noqa: E731
        await ws.send(tel())
        await until(lambda: h.drones["x"].sample is not None)
        await until(lambda: h.drones["x"].lost, 3, "x lost")
        assert h.drones["x"].conn is not None  # still connected, but silent
        snap = {s.id: s for s in h._snapshot(h.now())}
        assert snap["x"].movable is False  # a lost drone is never revised
        await ws.send(tel())
        await until(lambda: not h.drones["x"].lost, 3, "x back")
        assert [e["kind"] for e in h.events if e["drone"] == "x"] == ["lost", "reconnected"]
        await ws.close()


async def test_restart_restores_plans_revisions_conflicts_and_numbering(tmp_path):
    """In-process: a second hub on the same journal holds what the first held, monitors the restored
    drones as lost (never revised), and continues revision and conflict numbering from there."""
    epoch = time.time() + 0.2
    duration = 20.0
    h1 = inproc_hub(tmp_path)
    async with HubServer(h1) as srv:
        lo = HubClient(srv.url, dipping("lo", 0, duration), TOKENS["lo"], epoch=epoch)
        hi_ws, reply = await raw_register(srv.url, "hi", TOKENS["hi"], line("hi", 1, (-12, 0, 10), (12, 0, 10), duration), epoch)
        assert isinstance(reply, m.Accepted)
        async with lo:
            await lo.wait_accepted(5)
            await until(lambda: lo.revision >= 1 and h1.drones["lo"].history[-1].acked_at is not None, 5, "acked revision")
            await hi_ws.send(m.dump(m.Telemetry(time=time.time(), position=[-11.5, 0, 10], velocity=[1.2, 0, 0],
                                                schedule_offset=0.25)))
            await until(lambda: h1.drones["hi"].sample is not None)
            views1 = {k: h1.plan_view(k) for k in ("hi", "lo")}
            conflicts1 = {c.id: c.to_dict() for c in h1.conflicts.values()}
        await hi_ws.close()
    assert conflicts1
    h2 = inproc_hub(tmp_path)
    async with h2.running():
        assert {k: h2.plan_view(k) for k in ("hi", "lo")} == views1
        assert set(h2.conflicts) == set(conflicts1)
        assert all(h2.drones[k].lost and h2.drones[k].conn is None for k in ("hi", "lo"))
        assert h2.drones["hi"].sample.schedule_offset == pytest.approx(0.25)
        assert h2.drones["lo"].history[-1].accepted is True
        snaps = h2._snapshot(h2.now())
        assert [s.movable for s in snaps] == [False, False]
        res = await h2.cycle()
        assert res.n_points > 0 and not res.revised  # monitored, never revised while lost
        assert h2._next_conflict > max(conflicts1)
        rev_before = h2.drones["lo"].revision
    # a rebooted drone registering with revision 0 gets numbers after the journalled ones
    h3 = inproc_hub(tmp_path)
    async with HubServer(h3) as srv:
        lo = HubClient(srv.url, dipping("lo", 0, duration), TOKENS["lo"], epoch=epoch)
        hi_ws, reply = await raw_register(srv.url, "hi", TOKENS["hi"], line("hi", 1, (-12, 0, 10), (12, 0, 10), duration), epoch)
        async with lo:
            await lo.wait_accepted(5)
            assert h3.drones["lo"].revision == rev_before
            await until(lambda: lo.revision > rev_before, 5, "a new revision")
            assert lo.revisions.get_nowait().revision == rev_before + 1
        await hi_ws.close()
    rows = await asyncio.to_thread(h3.journal.plans, "lo")
    revs = [r["revision"] for r in rows if r["source"] == "revision"]
    assert revs == sorted(set(revs))


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.cpu(1)  # 0.15 core measured (tests/heavy.py)
@pytest.mark.slow
async def test_sigkill_mid_flight_over_mocked_px4_and_fly(tmp_path):
    """End to end: two mocked PX4 vehicles flown by `fly` with the hub link; the real `utm4d serve`
    is killed -9 two seconds into the flights, before the conflict is inside its horizon, and
    restarted on the same --db. The restarted hub must resolve the conflict (revising only `lo`),
    the flights complete on schedule and the flown distance stays >= delta."""
    from datetime import datetime, timedelta, timezone

    from utm4d.flight import fly
    from utm4d.hub_client import flight_link
    from utm4d.mock_vehicle import MockVehicle

    from quickmock import quick_fleet  # quick take-off and landing: the hub link is tested here

    hi, lo = crossing_pair()
    delta, t_end = 5.0, 24.0
    tokens = tmp_path / "tokens.yaml"
    tok = {d: add_drone(tokens, d, PRIORITY[d]) for d in ("hi", "lo")}
    port = free_tcp_port()
    # horizon 8 s: the conflict (within delta + margin from t = 13.2 s) is first seen from t = 5.2 s
    args = ("--delta", str(delta), "--tau", "1", "--horizon", "8", "--margin", "2", "--lost-after", "3")
    proc, url = await asyncio.to_thread(start_serve, tmp_path, port, *args)
    procs = [proc]
    configs = quick_fleet([hi, lo], base_port=_free_udp_port(), armable_after_s=0.0, seed=3)
    configs[1].target_port = _free_udp_port()
    vehicles = [MockVehicle(c) for c in configs]
    # clearance, then take-off: room on a loaded machine (the default take-off's 30 s less the ~4 s the
    # quick one saves)
    start = datetime.now(timezone.utc) + timedelta(seconds=26)
    try:
        for v in vehicles:
            await v.start()

        async def one(plan, config):
            async with flight_link(url, plan, tok[plan.id], start) as hooks:
                r = await fly(plan, f"udpin://127.0.0.1:{config.port}", start_at=start, drones_in_process=2,
                              connect_timeout_s=10.0, plan_updates=hooks["plan_updates"],
                              on_sample=hooks["on_sample"])
                return r, hooks["client"]

        async def kill_and_restart():
            await asyncio.sleep(start.timestamp() + 2.0 - time.time())
            before = journal_rows(tmp_path / "hub.sqlite")
            procs[0].send_signal(signal.SIGKILL)
            killed_at = time.time()
            await asyncio.to_thread(procs[0].wait, 10)
            p, _ = await asyncio.to_thread(start_serve, tmp_path, port, *args)
            procs.append(p)
            up_at = time.time()
            async with httpx.AsyncClient(base_url=url) as http:
                restored = (await http.get("/traffic")).json()
            return before, restored, killed_at, up_at

        (r_hi, c_hi), (r_lo, c_lo), (before, restored, killed_at, up_at) = await asyncio.gather(
            one(hi, configs[0]), one(lo, configs[1]), kill_and_restart())
        async with httpx.AsyncClient(base_url=url) as http:
            plan_lo = (await http.get("/plans/lo")).json()
    finally:
        for v in vehicles:
            await v.stop()
        stop_processes(procs)
    assert r_hi.status == "completed" and r_lo.status == "completed", (r_hi.events, r_lo.events)
    # the restarted hub knew both flights from the journal, before they reconnected
    assert {d["id"] for d in restored["drones"]} == {"hi", "lo"}
    assert c_hi.connects >= 2 and c_lo.connects >= 2
    # both back within the flight back-off's cap (2 s, +-20 % jitter) and a handshake of the restarted hub
    assert all(killed_at < c.accepted_at < up_at + 2.0 * 1.2 + 1.5 for c in (c_hi, c_lo)), (
        c_hi.accepted_at - up_at, c_lo.accepted_at - up_at)
    # it resolved the conflict: only lo revised, after the restart, before the conflict
    assert c_hi.revision == 0 and c_lo.revision >= 1
    first_swap = c_lo.revisions.get_nowait().received_at - start.timestamp()
    assert 2.0 < first_swap < 13.2 - 2.0, first_swap
    assert plan_lo["revision"] == c_lo.revision
    np.testing.assert_allclose(r_lo.waypoints, c_lo.plan.waypoints)
    t = np.arange(0.0, t_end, 0.05)
    p_hi = np.stack([np.interp(t, r_hi.log.t, r_hi.log.pos[:, k]) for k in range(3)], axis=1)
    p_lo = np.stack([np.interp(t, r_lo.log.t, r_lo.log.pos[:, k]) for k in range(3)], axis=1)
    flown = np.linalg.norm(p_hi - p_lo, axis=1)
    planned = np.linalg.norm(position_at(hi.waypoints, t) - position_at(lo.waypoints, t), axis=1)
    assert planned.min() < 2.5 and flown.min() >= delta, (planned.min(), flown.min())
    for r, p in ((r_hi, hi), (r_lo, lo)):  # each on the schedule it flew (lo's revision may end a little later)
        assert r.metrics["finish_time"] == pytest.approx(r.waypoints[-1, 3], abs=0.5)
        assert r.waypoints[-1, 3] <= p.waypoints[-1, 3] + 0.5 * 10.0  # a delay: at most half the horizon (10 s)
    # the journal: nothing journalled before the kill is lost; revisions monotonic
    after = journal_rows(tmp_path / "hub.sqlite")
    assert set(before[0]) <= set(after[0]) and set(before[1]) <= set(after[1])
    assert {(r[0], r[2]) for r in before[0]} == {("hi", "register"), ("lo", "register")}
    revs = [r[1] for r in after[0] if r[0] == "lo" and r[2] == "revision"]
    assert revs == list(range(1, c_lo.revision + 1))


def test_broken_tokens_file_error_never_shows_a_token(tmp_path):
    p = tmp_path / "tokens.yaml"
    p.write_text("uav0: secret-token-0123456789\nuav1: [other-secret-token-0123\n")
    with pytest.raises(ValueError) as e:
        read_tokens(p)
    assert "tokens.yaml" in str(e.value) and "line" in str(e.value)
    assert "secret" not in str(e.value)


@pytest.mark.cpu(1)  # mostly waiting on real time: 0.01-0.2 core measured (tests/heavy.py)
async def test_a_flight_link_is_back_within_its_back_off_cap_of_the_hubs_return(tmp_path):
    """A drone in flight whose hub is gone for 10 s (restart, failover) is accepted again within
    FLIGHT_BACKOFF's cap (2 s, +-20 % jitter) of the hub's return: its retries never wait longer
    (with HubClient's default cap of 10 s, retries at 0.5, 1.5, 3.5, 7.5, 15.5 s +-20 %, it would
    come 2.4-8.6 s after the return)."""
    from datetime import datetime, timedelta, timezone

    from utm4d.hub_client import FLIGHT_BACKOFF, flight_link

    plan = line("hi", 1, (-12, 0, 10), (12, 0, 10), 60.0)
    start = datetime.now(timezone.utc) + timedelta(seconds=2)
    srv = await HubServer(inproc_hub(tmp_path)).start()
    port = srv.port
    try:
        async with flight_link(srv.url, plan, TOKENS["hi"], start) as hooks:
            client = hooks["client"]
            await srv.stop()
            await until(lambda: not client.connected.is_set(), what="the link to drop")
            await asyncio.sleep(10.0)
            srv = await HubServer(inproc_hub(tmp_path), port=port).start()
            back = time.time()
            await until(lambda: client.accepted_at is not None and client.accepted_at > back, 15.0, "the drone back")
            assert FLIGHT_BACKOFF[1] == 2.0 and client.backoff == FLIGHT_BACKOFF
            assert client.accepted_at - back < 2.0 * 1.2 + 0.5, client.accepted_at - back
    finally:
        await srv.stop()
