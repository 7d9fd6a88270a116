"""Hub under load (issue 6): 200 simulated drone links at 2 Hz against the real `utm4d serve`.

Asserts that nothing is lost and the figures are well-formed; no timing assertions (figures for
the README come from `python -m utm4d.loadtest`, see docs/reliability.md).
"""

from __future__ import annotations

import pytest

from utm4d.loadtest import main, make_plans, run_load


def test_make_plans_are_valid_link_plans():
    from utm4d import messages as m

    plans = make_plans(5, 20.0, 1.0, seed=3)
    assert len({p["id"] for p in plans}) == 5
    for p in plans:
        body = m.PlanBody(**{k: v for k, v in p.items() if k != "id"})
        body.to_plan(p["id"])  # times increasing, within max_speed
    assert make_plans(5, 20.0, 1.0, seed=3) == plans


def test_loadtest_cli_rejects_bad_values(capsys):
    assert main(["--drones", "0"]) == 2
    assert "--drones" in capsys.readouterr().err


@pytest.mark.slow
async def test_200_drone_links_lose_no_message(tmp_path):
    res = await run_load(drones=200, duration=8.0, rate=2.0, tau=1.0, delta=10.0, workdir=tmp_path)
    assert res["client_failures"] == []
    assert res["messages_lost"] == 0, res["lost_by_drone"]
    # every link sent at ~2 Hz over the whole run (no link starved or dropped)
    assert res["telemetry_sent"] >= 200 * 2 * 8.0 * 0.9
    assert res["telemetry_received"] == res["telemetry_sent"]
    assert res["client_errors"] == 0 and res["hub_bad_messages"] == 0 and res["hub_rate_limited"] == 0
    assert res["journal_errors"] == 0
    assert res["cycles"] >= 4  # monitoring kept running under load
    for key in ("monitoring_cycle_s", "telemetry_latency_s"):
        s = res[key]
        assert s["n"] > 0 and 0 <= s["p50"] <= s["p99"] <= s["max"]
    assert res["telemetry_latency_s"]["n"] == res["telemetry_received"]
