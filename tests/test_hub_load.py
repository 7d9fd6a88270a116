"""Hub under load: 200 simulated drone links at 2 Hz against the real `utm4d serve`.

Asserts that nothing is lost, every link kept its rate, every monitoring cycle ran, and the
figures are the hub's own; the timing targets of issue 13 (2000 links at the paper's density) are
measured by `python -m utm4d.loadtest` (docs/reliability.md), not asserted in a timed test.
"""

from __future__ import annotations


import pytest

from utm4d.loadtest import main, make_plans, run_load


def test_make_plans_are_valid_link_plans():
    from utm4d import messages as m

    plans = make_plans(5, 20.0, 1.0, seed=3, side=500.0)
    assert len({p["id"] for p in plans}) == 5
    for p in plans:
        body = m.PlanBody(**{k: v for k, v in p.items() if k != "id"})
        body.to_plan(p["id"])  # times increasing, within max_speed
        assert 0 <= p["waypoints"][0][0] <= 500 and 0 <= p["waypoints"][0][1] <= 500  # starts in the square
    assert make_plans(5, 20.0, 1.0, seed=3, side=500.0) == plans


def test_loadtest_cli_rejects_bad_values(capsys):
    assert main(["--drones", "0"]) == 2
    assert "--drones" in capsys.readouterr().err
    assert main(["--side", "-5"]) == 2
    assert "--side" in capsys.readouterr().err


@pytest.mark.cpu(3)
@pytest.mark.slow
async def test_200_drone_links_lose_no_message(tmp_path):
    res = await run_load(drones=200, duration=8.0, rate=2.0, tau=1.0, delta=10.0, workdir=tmp_path)
    assert res["client_failures"] == []
    assert res["messages_lost"] == 0, res["lost_by_drone"]
    # every link sent at ~2 Hz over the whole run (no link starved or dropped), and the hub took it all
    assert res["telemetry_sent"] >= 200 * 2 * 8.0 * 0.9
    assert res["telemetry_received"] == res["telemetry_sent"]
    assert res["client_errors"] == 0 and res["hub_bad_messages"] == 0 and res["hub_rate_limited"] == 0
    assert res["journal_errors"] == 0
    # monitoring never stopped or stalled: from the window's start to its end, each cycle started
    # within tau (+ slack for a loaded machine's scheduling) of the previous one's end, however long
    # that one took; late or overrunning ones are counted (whether they are on time is the load
    # tool's target, a timing the machine decides, not asserted here)
    tau, slack = res["tau_s"], 1.0 + 0.5 * res["tau_s"]
    cycles = sorted(res["window_cycles"], key=lambda c: c["start_s"])
    assert cycles and cycles[0]["start_s"] <= tau + slack, cycles
    for prev, nxt in zip(cycles, cycles[1:]):
        assert nxt["start_s"] - (prev["start_s"] + prev["wall_s"]) <= tau + slack, (prev, nxt)
    assert res["duration_s"] - (cycles[-1]["start_s"] + cycles[-1]["wall_s"]) <= tau + slack, cycles[-1]
    assert res["cycles_late"] >= sum(c["wall_s"] > tau for c in cycles if c["start_s"] >= 0) - 1  # never unreported
    assert res["revisions_received"] > 0
    # the latency figures are the hub's own, one per telemetry sample it took in the window
    assert 0 < res["telemetry_latency_s"]["n"] <= res["telemetry_received"]
    assert set(res["targets"]) == {"every_cycle_on_time", "cycle_p99_le_half_tau", "telemetry_latency_p99_le_0.5_s",
                                   "nothing_lost"} and res["targets"]["nothing_lost"]["met"]
