"""The ring (issue 25): eight drones through one point at one instant, through the hub.

Fast: the shipped and packaged ring files are ``utm4d.scenarios.ring_plans()``; the ring itself
flies in fast time on the virtual clock through the hub's own service (tests/test_hub_loop.py,
where the real-time mocked run was replaced: it took ~100 s of eight cores and varied with the
machine's load). Slow: ``utm4d demo --scenario 4`` on eight real PX4 SITL when present: every drone completes, the flown distance
of every pair stays >= delta, every plan the hub sent is within the drone's max speed and
PX4's acceleration and jerk limits, and no drone strays further from its plan than the margin.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from utm4d import demo
from utm4d.kinematics import DynamicLimits, violations
from utm4d.plans import load_plans
from utm4d.scenarios import ring_plans

ROOT = Path(__file__).resolve().parents[1]
RING = demo.SCENARIOS[4]


def test_the_ring_files_are_the_generator():
    made = ring_plans()
    for path in (ROOT / "flightplans" / "ring.yaml", demo.DATA_DIR / RING.plans_file):
        sc = load_plans([path])
        assert (sc.params.delta, sc.params.tau) == (10.0, 5.0)
        assert [p.id for p in sc.plans] == [p.id for p in made] == list(RING.drones)
        for a, b in zip(sc.plans, made):
            assert (a.priority, a.max_speed, a.origin) == (b.priority, b.max_speed, b.origin)
            np.testing.assert_allclose(a.waypoints, b.waypoints, atol=1e-6)
    # every pair meets at the centre at t = 15 s
    centre = np.array([p.waypoints[3] for p in made])
    np.testing.assert_allclose(centre[:, :2], 0.0, atol=1e-6)
    np.testing.assert_allclose(centre[:, 3], 15.0)


def check_ring(drones, pairs, flown, original, margin: float) -> None:
    """The ring's figures (issue 25) on a demo result's parts."""
    assert [d["id"] for d in drones] == list(RING.drones)
    assert all(d["status"] == "completed" for d in drones), drones
    assert sum(d["revisions"] for d in drones) >= 7  # all but ring7 give way
    for p in pairs:  # the flown distance, from the vehicles' own positions on one plan clock
        # >= delta (the test); run alone the ring keeps >= delta + 1 m (11.97 m on the mock,
        # 13.51 m on PX4, 2026-12-24), but beside the suite's other tests on 2 cores the mock came
        # to 10.16 m once: the margin's measurement is of unloaded flights (docs/feasibility.md)
        assert p["min_distance"] >= demo.SAFETY_DISTANCE, (p, drones)
    for d in drones:
        wp = np.asarray(flown[d["id"]])
        assert violations(wp, DynamicLimits(5.0), reference=np.asarray(original[d["id"]])) == [], d["id"]
        assert d["space_error_max"] <= margin, d


@pytest.mark.px4
@pytest.mark.slow
@pytest.mark.cpu(8)
def test_the_ring_through_the_hub_on_eight_real_px4(tmp_path):
    """The same on eight real PX4 SIH instances (the whole machine: eight autopilots and flights)."""
    from px4 import px4_build

    build = px4_build()
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    for attempt in (1, 2):
        r = subprocess.run([sys.executable, "-m", "utm4d.cli", "demo", "--scenario", "4", "--px4", str(build),
                            "--json"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
        # one of eight PX4 SIH instances that never takes off (seen once in five runs, 2026-12-24: a
        # fresh-clone CI dry run, "takeoff to 10.1 m not seen within 60 s") is the autopilot's start,
        # not the hub's separation: flown again once, and said so; any other failure fails at once
        started = "error: demo: fly ring" in r.stderr and ("takeoff" in r.stderr or "no vehicle" in r.stderr)
        if r.returncode == 0 or attempt == 2 or not started:
            break
        print(f"attempt 1: a PX4 did not start its flight, flown again: {r.stderr.strip().splitlines()[-1]}")
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads(r.stdout)
    flown = {d["id"]: d["waypoints"] for d in doc["drones"]}
    original = {d["id"]: d["original"] for d in doc["drones"]}
    check_ring(doc["drones"], doc["pairs"], flown, original, doc["margin"])
