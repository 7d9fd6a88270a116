"""Journal faults (issue 13): injected at open, at commit and mid-run, the hub never hangs, says so on
/health and in the log, and keeps monitoring and sending revisions (docs/reliability.md, "Journal
faults"); one commit (one fsync) per monitoring cycle."""

from __future__ import annotations

import asyncio
import logging
import sqlite3
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest

from utm4d import messages as m
from utm4d.hub import Hub, HubConfig, HubServer, Journal
from utm4d.hub_client import HubClient
from utm4d.plans import plan_from_dict

from hubsim import TOKENS, FakeConn, SimDrone, authority, flown_min_distance, register

DELTA, TAU, MARGIN = 4.0, 0.5, 0.5
FAULT = "CREATE TRIGGER {name} BEFORE INSERT ON {table} BEGIN SELECT RAISE(ABORT, 'injected fault'); END"


def line(drone_id, priority, a, b, duration=8.0, y=0.0):
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = int(duration / TAU) + 1
    wp = [[*(a + (b - a) * k / (n - 1)), duration * k / (n - 1)] for k in range(n)]
    return plan_from_dict({"id": drone_id, "priority": priority, "max_speed": 8.0, "waypoints": wp})


def dipping(drone_id, priority, duration=8.0, dx=0.0):
    t = np.linspace(0.0, duration, int(duration / TAU) + 1)
    wp = np.column_stack([-12 + dx + 24 * t / duration, 1 + 7 * np.abs(t - duration / 2) / (duration / 2),
                          np.full_like(t, 10.0), t])
    return plan_from_dict({"id": drone_id, "priority": priority, "max_speed": 8.0, "waypoints": wp.tolist()})


def inject(db, *tables: str) -> None:
    """A real SQLite failure: every insert into ``tables`` aborts (until :func:`heal`)."""
    con = sqlite3.connect(db)
    for t in tables:
        con.execute(FAULT.format(name=f"fault_{t}", table=t))
    con.commit()
    con.close()


def heal(db, *tables: str) -> None:
    con = sqlite3.connect(db, timeout=10)
    for t in tables:
        con.execute(f"DROP TRIGGER IF EXISTS fault_{t}")
    con.commit()
    con.close()


async def until(pred, timeout: float = 10.0, what: str = "condition") -> None:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


async def fly_pair(url: str, duration: float = 8.0):
    """`hi` and `lo` on crossing plans (1 m apart at mid-plan): the hub must revise `lo`."""
    epoch = time.time() + 0.5
    hi = HubClient(url, line("hi", 1, (-12, 0, 10), (12, 0, 10), duration), TOKENS["hi"], epoch=epoch)
    lo = HubClient(url, dipping("lo", 0, duration), TOKENS["lo"], epoch=epoch)
    async with hi, lo:
        await hi.wait_accepted(5)
        await lo.wait_accepted(5)
        a, b = SimDrone(hi), SimDrone(lo)
        async with asyncio.TaskGroup() as tg:
            tg.create_task(a.fly(duration + 0.2))
            tg.create_task(b.fly(duration + 0.2))
    return hi, lo, a, b


def min_distance(a: SimDrone, b: SimDrone) -> float:
    return flown_min_distance(a, b)


@pytest.mark.cpu(1)  # mostly waiting on real time: 0.01-0.2 core measured (tests/heavy.py)
async def test_journal_that_cannot_open_degrades_the_hub_and_nothing_hangs(tmp_path, caplog):
    caplog.set_level(logging.INFO)
    (tmp_path / "file").write_text("a regular file, not a folder")
    journal = Journal(tmp_path / "file" / "hub.sqlite", retry=(0.1, 0.5))
    hub = Hub(HubConfig(safety_distance=DELTA, tau=TAU, horizon=10.0, margin=MARGIN), authority(), journal)
    async with HubServer(hub) as srv:
        async with httpx.AsyncClient(base_url=srv.url) as http:
            health = (await http.get("/health")).json()
            assert health["ok"] and health["status"] == "degraded"
            assert "journal: cannot open" in health["degraded"][0] and "unjournalled" in health["degraded"][0]
            t0 = time.monotonic()
            hi, lo, a, b = await asyncio.wait_for(fly_pair(srv.url), 30)
            stats = (await http.get("/stats")).json()
    # registrations were accepted and the conflict resolved, without the journal, and never waited
    # long for it (flush returns at once while in fault)
    assert time.monotonic() - t0 < 15
    assert lo.revision >= 1 and hi.revision == 0 and min_distance(a, b) >= DELTA
    assert stats["unjournalled"]["registrations"] == 2 and stats["unjournalled"]["revisions"] >= 1
    assert stats["journal"]["ok"] is False and stats["journal"]["errors"] >= 1
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR and r.name == "utm4d.journal"]
    assert errors and "cannot open" in errors[0].getMessage()
    assert len(errors) <= 2  # once per episode (then a reminder a minute), not a flood
    assert any("sent before their journal commit" in r.getMessage() for r in caplog.records)


@pytest.mark.cpu(1)  # mostly waiting on real time: 0.01-0.2 core measured (tests/heavy.py)
async def test_commit_fault_mid_run_then_recovery_commits_what_was_held(tmp_path, caplog):
    caplog.set_level(logging.INFO)
    db = tmp_path / "hub.sqlite"
    journal = Journal(db, retry=(0.1, 0.3))
    hub = Hub(HubConfig(safety_distance=DELTA, tau=TAU, horizon=10.0, margin=MARGIN), authority(), journal)
    async with HubServer(hub) as srv:
        async with httpx.AsyncClient(base_url=srv.url) as http:
            assert (await http.get("/health")).json()["status"] == "ok"
            inject(db, "plans", "telemetry")  # mid-run: every plan and telemetry row now fails to commit
            hi, lo, a, b = await asyncio.wait_for(fly_pair(srv.url), 30)
            health = (await http.get("/health")).json()
            assert health["status"] == "degraded" and "write failed" in health["degraded"][0], health
            assert "injected fault" in health["journal"]["fault"] and health["journal"]["rows_pending"] > 0
            assert lo.revision >= 1 and min_distance(a, b) >= DELTA  # monitoring went on, revisions went out
            assert hub.unjournalled["revisions"] >= 1
            heal(db, "plans", "telemetry")
            await until(lambda: journal.healthy and journal.pending == 0, 10, "the journal to recover")
            assert (await http.get("/health")).json()["status"] == "ok"
    rows = await asyncio.to_thread(Journal(db).plans)
    # everything held during the fault was committed late: both registrations and every revision
    assert {(r["drone_id"], r["source"]) for r in rows} == {("hi", "register"), ("lo", "register"), ("lo", "revision")}
    assert [r["revision"] for r in rows if r["source"] == "revision"] == list(range(1, lo.revision + 1))
    assert journal.rows_lost == 0
    text = [r.getMessage() for r in caplog.records if r.name == "utm4d.journal"]
    assert any("injected fault" in t for t in text) and any("recovered after" in t for t in text)


async def test_flush_never_hangs():
    """A journal in fault answers flush() False at once; a closed one too; a bounded backlog drops
    the oldest telemetry first and counts it."""
    j = Journal("/proc/definitely/not/writable.sqlite", retry=(0.05, 0.1), max_backlog=3)
    await j.open()
    try:
        assert j.fault and "cannot open" in j.fault and not j.healthy
        j.record_plan("a", 0, 0.0, 0, 1.0, [[0, 0, 0, 0], [1, 0, 0, 1]], None, "register")
        for k in range(4):
            j.record_telemetry("a", float(k), [0, 0, 0], [0, 0, 0], 0.0, 0)
        assert await asyncio.wait_for(j.flush(timeout=60), 1.0) is False
        await until(lambda: j.rows_lost >= 2, 5, "the backlog bound")
        assert j.pending == 3  # the plan row kept, the oldest telemetry dropped
    finally:
        await asyncio.wait_for(j.close(), 5)
    assert j.rows_lost == 5 and j.pending == 0  # what was still held at close is counted lost
    assert await asyncio.wait_for(j.flush(), 1.0) is False


async def test_one_commit_per_cycle_for_all_its_revisions(tmp_path):
    """Two conflicting pairs, far apart: one cycle revises both low-priority drones with a single
    commit (one fsync), and sends both revisions only after it."""
    journal = Journal(tmp_path / "hub.sqlite", commit_interval=3600.0)
    hub = Hub(HubConfig(safety_distance=DELTA, tau=TAU, horizon=10.0, margin=MARGIN), authority(), journal)
    await journal.open()
    try:
        epoch = time.time() + 1.0
        conns = {k: FakeConn(k) for k in ("hi", "lo", "hi2", "lo2")}
        for plan in (line("hi", 1, (-12, 0, 10), (12, 0, 10)), dipping("lo", 0),
                     line("hi2", 1, (488, 0, 10), (512, 0, 10)), dipping("lo2", 0, dx=500.0)):
            register(hub, plan, epoch, conns[plan.id])
        assert await journal.flush(5)
        commits = journal.commits
        res = await hub.cycle()
        assert len(res.revised) == 2 and journal.commits == commits + 1
        assert [type(x) for x in conns["lo"].sent] == [m.PlanRevision] and [type(x) for x in conns["lo2"].sent] == [m.PlanRevision]
        assert conns["hi"].sent == [] and conns["hi2"].sent == []
        rows = await asyncio.to_thread(journal.plans)
        assert sorted(r["drone_id"] for r in rows if r["source"] == "revision") == ["lo", "lo2"]
    finally:
        await journal.close()


def test_serve_refuses_a_journal_it_cannot_create(tmp_path):
    (tmp_path / "file").write_text("x")
    r = subprocess.run([sys.executable, "-m", "utm4d.cli", "serve", "--tokens", str(tmp_path / "t.yaml"),
                        "--db", str(tmp_path / "file" / "hub.sqlite"), "--port", "0"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    assert "--db" in r.stderr and "cannot open the journal" in r.stderr
