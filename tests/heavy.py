"""Keep the biggest real-time tests apart across pytest-xdist workers (one machine, 2 cores).

A test marked ``heavy`` flies real time with much of a core to itself (several mocked vehicles in
one event loop, a hub under load, a precision comparison); a test marked ``heavy`` *and* ``px4``
starts three or more real PX4 instances, whose SIH, estimator and controllers run SCHED_FIFO when
PX4 may (CAP_SYS_NICE, e.g. as root) and then take whatever CPU they want. Measured on 2 cores: a
five-PX4 test beside the three in-flight demo scenarios made every mocked flight miss its schedule
("offboard refused: TIMEOUT", drones 10-15 s late), with and without SCHED_FIFO.

So the big PX4 tests take an exclusive lock and the other heavy tests a shared one: heavy mocked
flights run together and beside anything else, never beside a big PX4 test. The lock is a file in
the temp folder (``flock``), so it also keeps apart two test runs on one machine. A waiting
exclusive test closes a gate first, so a stream of shared ones cannot starve it.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import tempfile
from pathlib import Path
from typing import Iterator

LOCK = Path(tempfile.gettempdir()) / "utm4d-tests-heavy.lock"
GATE = Path(tempfile.gettempdir()) / "utm4d-tests-heavy.gate"


def _open(path: Path) -> int:
    return os.open(path, os.O_RDWR | os.O_CREAT, 0o666)


@contextlib.contextmanager
def held(exclusive: bool) -> Iterator[None]:
    """Hold the heavy-test lock, exclusive or shared, for the body (writer preference)."""
    gate, lock = _open(GATE), _open(LOCK)
    try:
        fcntl.flock(gate, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        finally:
            fcntl.flock(gate, fcntl.LOCK_UN)
        yield
    finally:
        os.close(lock)  # closing releases the flock
        os.close(gate)
