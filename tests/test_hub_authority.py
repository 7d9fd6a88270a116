"""The hub's authority over ranks (the tokens file) and its clearance before take-off (issue 13).

A drone never chooses its own priority or max speed: the tokens file does, and the hub says what it
overrode. ``utm4d fly --hub`` never takes off without the hub's acceptance: exit 4, vehicle never armed.
"""

from __future__ import annotations

import asyncio
import socket
import sys
import time

import httpx
import numpy as np
import pytest

from utm4d.hub import Authority, Hub, HubConfig, HubServer, Journal, TokenStore, add_drone, read_tokens
from utm4d.hub.auth import grant
from utm4d.hub_client import HubClient
from utm4d.plans import plan_from_dict

from hubsim import TOKENS, SimDrone

DELTA, TAU, MARGIN = 4.0, 0.5, 0.5


def line(drone_id: str, priority: int, a, b, duration: float = 8.0, max_speed: float = 8.0):
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = int(duration / TAU) + 1
    wp = [[*(a + (b - a) * k / (n - 1)), duration * k / (n - 1)] for k in range(n)]
    return plan_from_dict({"id": drone_id, "priority": priority, "max_speed": max_speed, "waypoints": wp})


def dipping(drone_id: str, priority: int, duration: float = 8.0):
    t = np.linspace(0.0, duration, int(duration / TAU) + 1)
    wp = np.column_stack([-12 + 24 * t / duration, 1 + 7 * np.abs(t - duration / 2) / (duration / 2),
                          np.full_like(t, 10.0), t])
    return plan_from_dict({"id": drone_id, "priority": priority, "max_speed": 8.0, "waypoints": wp.tolist()})


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---------------------------------------------------------------------------------------------
# the tokens file


def test_tokens_file_both_forms_and_one_line_errors(tmp_path):
    p = tmp_path / "tokens.yaml"
    p.write_text("a: plain-token-0123\nb: {token: token-of-b-0123, priority: 3, max_speed: 6.5}\n"
                 "c: {token: token-of-c-0123}\n")
    got = read_tokens(p)
    assert got == {"a": Authority("plain-token-0123"), "b": Authority("token-of-b-0123", 3, 6.5),
                   "c": Authority("token-of-c-0123")}
    for text, where in [
        ("a: {token: token-0123456, priority: high}\n", "a: priority"),
        ("a: {token: token-0123456, priority: 1.5}\n", "a: priority"),
        ("a: {token: token-0123456, max_speed: -1}\n", "a: max_speed"),
        ("a: {token: token-0123456, speed: 3}\n", "a: unknown key 'speed'"),
        ("a: {priority: 1}\n", "a: token"),
        ("a: [x]\n", "a: expected a token or a mapping"),
    ]:
        p.write_text(text)
        with pytest.raises(ValueError) as e:
            read_tokens(p)
        msg = str(e.value)
        assert str(p) in msg and where in msg and "\n" not in msg and "token-0123456" not in msg, msg
    p.unlink()
    tok = add_drone(p, "d", priority=2, max_speed=5.0)
    add_drone(p, "e")
    assert read_tokens(p) == {"d": Authority(tok, 2, 5.0), "e": read_tokens(p)["e"]} and read_tokens(p)["e"].plain
    with pytest.raises(ValueError, match="priority"):
        add_drone(p, "f", priority=2**40)


def test_serve_add_drone_with_a_rank(tmp_path):
    import subprocess

    exe = [sys.executable, "-m", "utm4d.cli", "serve", "--tokens", str(tmp_path / "t.yaml")]
    r = subprocess.run([*exe, "--add-drone", "uav1", "--priority", "1", "--max-speed", "6"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith("uav1: ")
    assert read_tokens(tmp_path / "t.yaml") == {"uav1": Authority(r.stdout.split()[1], 1, 6.0)}
    for bad, name in ((["--priority", "1"], "--priority"), (["--add-drone", "a", "--add-drone", "b", "--priority", "1"],
                                                              "--priority"), (["--add-drone", "c", "--max-speed", "0"],
                                                                              "--max-speed")):
        r = subprocess.run([*exe, *bad], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and name in r.stderr, r.stderr


def test_grant_is_the_authoritys():
    auth = Authority("t" * 16, priority=1, max_speed=5.0)
    g = grant(auth, declared_priority=2**31 - 1, declared_max_speed=8.0, plan_speed=4.0, max_declared_priority=0)
    assert (g.priority, g.max_speed) == (1, 5.0)
    assert [(o["field"], o["declared"], o["applied"]) for o in g.overridden] == \
        [("priority", 2**31 - 1, 1), ("max_speed", 8.0, 5.0)]
    # a plan the authority's max speed cannot fly is refused
    assert "the authority allows 5 m/s" in grant(auth, 0, 8.0, 6.0, 0)
    # plain entry: the declared priority, capped (default cap 0); max speed as declared
    plain = Authority("t" * 16)
    assert grant(plain, 7, 8.0, 4.0, 0).priority == 0 and grant(plain, 7, 8.0, 4.0, 0).max_speed == 8.0
    assert grant(plain, -3, 8.0, 4.0, 0).priority == -3 and not grant(plain, -3, 8.0, 4.0, 0).overridden
    assert grant(plain, 7, 8.0, 4.0, 5).priority == 5


# ---------------------------------------------------------------------------------------------
# over a real socket: the accepted message, /plans, and who is moved


@pytest.mark.cpu(1)  # mostly waiting on real time: 0.01-0.2 core measured (tests/heavy.py)
async def test_a_drone_cannot_make_itself_immovable(tmp_path):
    """`lo` declares the highest priority there is with a plain token: the hub flies it at 0 (the
    cap), says so in `accepted` and /plans/lo, and revises it, not `hi` (authority priority 1)."""
    store = TokenStore(tokens={"hi": Authority(TOKENS["hi"], priority=1, max_speed=6.0), "lo": TOKENS["lo"]})
    hub = Hub(HubConfig(safety_distance=DELTA, tau=TAU, horizon=10.0, margin=MARGIN), store,
              Journal(tmp_path / "journal.sqlite"))
    async with HubServer(hub) as srv:
        epoch = time.time() + 1.0
        hi = HubClient(srv.url, line("hi", 0, (-12, 0, 10), (12, 0, 10)), TOKENS["hi"], epoch=epoch)
        lo = HubClient(srv.url, dipping("lo", 2**31 - 1), TOKENS["lo"], epoch=epoch)
        async with hi, lo:
            await hi.wait_accepted(5)
            await lo.wait_accepted(5)
            assert (hi.granted.priority, hi.granted.max_speed) == (1, 6.0)
            assert [(o.field, o.applied) for o in hi.granted.overridden] == [("priority", 1), ("max_speed", 6.0)]
            assert lo.granted.priority == 0 and lo.granted.overridden[0].field == "priority"
            assert lo.granted.overridden[0].declared == 2**31 - 1 and "max-declared-priority" in lo.granted.overridden[0].why
            a, b = SimDrone(hi), SimDrone(lo)
            async with asyncio.TaskGroup() as tg:
                tg.create_task(a.fly(8.3))
                tg.create_task(b.fly(8.3))
            async with httpx.AsyncClient(base_url=srv.url) as http:
                plan_lo = (await http.get("/plans/lo")).json()
                plan_hi = (await http.get("/plans/hi")).json()
    assert lo.revision >= 1 and hi.revision == 0  # the declared 2^31 - 1 did not make lo immovable
    assert plan_lo["priority"] == 0 and plan_lo["declared"] == {"priority": 2**31 - 1, "max_speed": 8.0}
    assert plan_lo["authority"] == {"priority": None, "max_speed": None}
    assert plan_hi["priority"] == 1 and plan_hi["max_speed"] == 6.0
    assert plan_hi["authority"] == {"priority": 1, "max_speed": 6.0}
    assert {o["field"] for o in plan_hi["overridden"]} == {"priority", "max_speed"}
    rows = await asyncio.to_thread(Journal(tmp_path / "journal.sqlite").plans, "hi")
    assert rows[0]["priority"] == 1 and rows[0]["max_speed"] == 6.0  # journalled as flown
    # the restarted hub knows the declaration and the overrides
    h2 = Hub(HubConfig(safety_distance=DELTA, tau=TAU), store, Journal(tmp_path / "journal.sqlite"))
    async with h2.running():
        assert h2.plan_view("hi")["overridden"] == plan_hi["overridden"]


async def test_plan_faster_than_the_authority_allows_is_rejected(tmp_path):
    store = TokenStore(tokens={"x": Authority(TOKENS["x"], max_speed=2.0)})
    async with HubServer(Hub(HubConfig(safety_distance=DELTA, tau=TAU), store)) as srv:
        c = HubClient(srv.url, line("x", 0, (0, 0, 10), (24, 0, 10), 8.0), TOKENS["x"], epoch=time.time())
        async with c:
            from utm4d.hub_client import HubRejected

            with pytest.raises(HubRejected, match="the plan needs 3.00 m/s, the authority allows 2 m/s"):
                await c.wait_accepted(5)


# ---------------------------------------------------------------------------------------------
# clearance: `utm4d fly --hub` never takes off without the hub's acceptance


async def _fly_cli(*args: str) -> tuple[int, str, float]:
    t0 = time.monotonic()
    proc = await asyncio.create_subprocess_exec(sys.executable, "-m", "utm4d.cli", "fly", *args,
                                                stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    try:
        _, err = await asyncio.wait_for(proc.communicate(), 90)
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    return proc.returncode, err.decode(), time.monotonic() - t0


@pytest.mark.parametrize("case", ["hub down", "bad token", "plan rejected"])
async def test_fly_without_clearance_never_takes_off(tmp_path, case):
    """A mocked PX4 ready to arm; `fly --hub` with no hub listening (exit 4 after --clearance-timeout),
    with a wrong token or with a plan the authority refuses (exit 4 at once): the vehicle is never armed."""
    from utm4d.mock_vehicle import MockVehicle, fleet_configs
    from utm4d.plans import dump_yaml

    plan = {"id": "x", "priority": 0, "max_speed": 4.0, "origin": {"lat": 37.41, "lon": -6.0, "alt": 0.0},
            "waypoints": [[0, 0, 10, 0], [20, 0, 10, 10]]}
    (tmp_path / "x.yaml").write_text(dump_yaml(plan))
    (cfg,) = fleet_configs([plan_from_dict(plan)], base_port=free_port(socket.SOCK_DGRAM), armable_after_s=0.0, seed=1)
    vehicle = MockVehicle(cfg)
    hub = None
    if case == "hub down":
        url, token = f"http://127.0.0.1:{free_port()}", TOKENS["x"]
    else:
        auth = Authority(TOKENS["x"], max_speed=1.0 if case == "plan rejected" else None)
        hub = HubServer(Hub(HubConfig(safety_distance=DELTA, tau=TAU), TokenStore(tokens={"x": auth})))
        await hub.start()
        url, token = hub.url, TOKENS["x"] if case == "plan rejected" else "not-the-token-of-x"
    armed: list[bool] = []

    async def watch() -> None:
        while True:
            armed.append(vehicle.armed)
            await asyncio.sleep(0.05)

    await vehicle.start()
    watcher = asyncio.create_task(watch())
    try:
        rc, err, took = await _fly_cli(str(tmp_path / "x.yaml"), "--connect", f"udpin://127.0.0.1:{cfg.port}",
                                       "--hub", url, "--token", token, "--start-at", "+20",
                                       "--clearance-timeout", "3", "--connect-timeout", "60")
    finally:
        watcher.cancel()
        await asyncio.gather(watcher, return_exceptions=True)
        await vehicle.stop()
        if hub is not None:
            await hub.stop()
    lines = [ln for ln in err.splitlines() if ln.startswith("utm4d: error:")]
    assert rc == 4, err
    assert len(lines) == 1 and ("no clearance" if case == "hub down" else "rejected") in lines[0], err
    assert "not taken off" in lines[0] or "not flown" in lines[0]
    if case == "hub down":
        assert took >= 3.0  # it waited for the clearance timeout
    assert armed and not any(armed)  # watched throughout the run: never armed


async def test_losing_the_hub_in_flight_keeps_the_plan_and_reconnects(tmp_path, caplog):
    """Cleared, then the hub goes away mid-flight: the client keeps the plan and revision it flies,
    says so, and registers again (same revision) when the hub is back."""
    import logging

    caplog.set_level(logging.INFO, logger="utm4d.hub_client")
    cfg = HubConfig(safety_distance=DELTA, tau=TAU, horizon=10.0, margin=MARGIN)
    store = TokenStore(tokens={"lo": TOKENS["lo"]})
    srv = HubServer(Hub(cfg, store, Journal(tmp_path / "j.sqlite"))).bind()
    port = srv.port
    await srv.start()
    plan = line("lo", 0, (0, 0, 10), (20, 0, 10), 20.0)
    client = HubClient(srv.url, plan, TOKENS["lo"], epoch=time.time(), revision=3, backoff=(0.1, 0.3))
    async with client:
        await client.wait_accepted(5)
        await srv.stop()
        await asyncio.sleep(0.5)
        assert client.plan is plan and client.revision == 3  # still flying what it had
        h2 = Hub(cfg, store, Journal(tmp_path / "j.sqlite"))
        async with HubServer(h2, port=port):
            for _ in range(200):  # registered again, and the client saw its `accepted`
                if "lo" in h2.drones and h2.drones["lo"].conn is not None and client.link_lost_at is None:
                    break
                await asyncio.sleep(0.05)
            assert h2.drones["lo"].revision == 3 and h2.drones["lo"].conn is not None
    text = [r.getMessage() for r in caplog.records]
    lost = [t for t in text if "link lost" in t]
    assert lost and "keeps flying its current plan (revision 3), reconnecting" in lost[0]
    assert any("link back after" in t and "revision 3" in t for t in text)
