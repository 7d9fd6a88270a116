"""A CPU budget shared by the pytest-xdist workers of one machine: real-time tests get their cores.

On 2 cores, four workers running CPU-bound tests left the real-time flights behind their schedules
(measured 2026-12-21: drones 6-15 s late, "offboard refused: TIMEOUT", PX4 flights finishing 2.8 s
late), and several real-time tests together did the same: the three in-flight scenarios need about
0.7 core, a test flying five real PX4s about 1.1 (PX4's SIH, estimator and controllers run
SCHED_FIFO when PX4 may, and then take what they want). So every test holds CPU tokens while it
runs (setup, call, teardown): ``TOKENS`` per machine, a quarter core each, ``TOKENS_PER_CORE`` x
``os.cpu_count()``. A test marked ``cpu(n)`` takes n, another real-time test (marked ``slow``)
``SLOW_DEFAULT``, any other test ``CPU_DEFAULT``. Tokens are lock files (``flock``) in the temp
folder, so two test runs on one machine share the budget too. A test that has waited longer than
``AGING_S`` closes a gate (no test starts until it has its tokens), so big requests cannot starve.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import tempfile
import time
from pathlib import Path
from typing import Iterator

TOKENS_PER_CORE = 4
TOKENS = TOKENS_PER_CORE * max(2, os.cpu_count() or 2)
CPU_DEFAULT = 3  # a CPU-bound test: most of a core
SLOW_DEFAULT = 1  # a real-time flight of one mocked drone: a quarter core
AGING_S = 3.0
POLL_S = 0.05
FOLDER = Path(tempfile.gettempdir())
GATE = FOLDER / "utm4d-tests-cpu.gate"


def _open(path: Path) -> int:
    return os.open(path, os.O_RDWR | os.O_CREAT, 0o666)


def _try_take(n: int) -> list[int] | None:
    """n free token files locked (their fds), or None (and none held)."""
    held: list[int] = []
    for i in range(TOKENS):
        fd = _open(FOLDER / f"utm4d-tests-cpu.{i}.lock")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            continue
        held.append(fd)
        if len(held) == n:
            return held
    for fd in held:
        os.close(fd)
    return None


@contextlib.contextmanager
def tokens(n: int) -> Iterator[None]:
    """Hold n CPU tokens (at most TOKENS) for the body."""
    n = max(1, min(int(n), TOKENS))
    gate = _open(GATE)
    start = time.monotonic()
    closed = False
    held: list[int] | None = None
    try:
        while held is None:
            if not closed and time.monotonic() - start > AGING_S:
                fcntl.flock(gate, fcntl.LOCK_EX)  # waits for the gate's other holder, if any
                closed = True
            if not closed:
                fcntl.flock(gate, fcntl.LOCK_SH)  # blocks while an aged request holds the gate
            held = _try_take(n)
            if not closed:
                fcntl.flock(gate, fcntl.LOCK_UN)
            if held is None:
                time.sleep(POLL_S)
        if closed:
            fcntl.flock(gate, fcntl.LOCK_UN)
        yield
    finally:
        for fd in held or ():
            os.close(fd)  # closing releases the flock
        os.close(gate)


def demand(item) -> int:
    """The tokens a collected test asks for."""
    mark = item.get_closest_marker("cpu")
    if mark is not None:
        return int(mark.args[0])
    return SLOW_DEFAULT if item.get_closest_marker("slow") is not None else CPU_DEFAULT
