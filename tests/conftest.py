"""Shared fixtures: real PX4 SITL instances (``px4``, from tests/px4.py) and a summary line saying
how the tests marked ``px4`` went, so CI's output shows whether the real autopilot was flown."""

from __future__ import annotations

import os

import pytest
from heavy import cpu_logged, demand, tokens
from hypothesis import settings
from px4 import px4  # noqa: F401  (the fixture)

# CI (``.ci/run`` sets UTM4D_HYPOTHESIS=ci): the property tests draw the same examples every run,
# so a landing is judged on the code, not on the draw; everywhere else each run explores fresh
# examples (and keeps the failing ones in .hypothesis/), which is how most of their finds came.
settings.register_profile("ci", derandomize=True, database=None)
if os.environ.get("UTM4D_HYPOTHESIS") == "ci":
    settings.load_profile("ci")

_PX4_OUTCOMES: dict[str, str] = {}


def pytest_collection_modifyitems(session, config, items):
    """The real-time flights first, the biggest CPU claims first among them: the suite's time is
    their wall time, and the CPU-bound tests then fill the cores around them (2026-12-23: the
    real-PX4 tests, collected late, ran one after the other at the end for 4 minutes)."""
    def order(item) -> tuple[bool, int]:
        slow = item.get_closest_marker("slow") is not None
        return not slow, -demand(item) if slow else 0

    items.sort(key=order)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """Every test runs (setup, call, teardown: module fixtures set up for it included) holding its
    CPU tokens (tests/heavy.py), so the workers never ask more of the machine than it has. With
    ``UTM4D_TEST_CPU_LOG=FILE`` each test's wall and CPU time (its worker and the children it
    waited for) is appended to FILE as one JSON line: what calibrates the tokens."""
    n = demand(item)
    with tokens(n), cpu_logged(item.nodeid, n):
        yield


def pytest_runtest_logreport(report):
    if "px4" not in report.keywords:
        return
    if report.when == "call" or report.outcome != "passed":  # setup skips / failures count too
        _PX4_OUTCOMES.setdefault(report.nodeid, report.outcome)
        if report.outcome != "passed":
            _PX4_OUTCOMES[report.nodeid] = report.outcome


def pytest_terminal_summary(terminalreporter):
    if not _PX4_OUTCOMES:
        return
    counts: dict[str, int] = {}
    for outcome in _PX4_OUTCOMES.values():
        counts[outcome] = counts.get(outcome, 0) + 1
    text = ", ".join(f"{n} {k}" for k, n in sorted(counts.items()))
    terminalreporter.write_line(f"real PX4 SITL tests (marker px4): {text}")
