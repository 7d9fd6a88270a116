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

A CPU-bound test takes a whole core (``CPU_DEFAULT`` 4 tokens; it was 3, and two of them beside a
real-time test asked 2.0 cores plus the flight's). ``UTM4D_TEST_CPU_LOG=FILE pytest`` logs every
test's wall and CPU time; ``python tests/heavy.py FILE`` reports the tests that use more cores
than their tokens claim (processes a test does not wait for, such as PX4 stopped by PID, are not
counted).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import resource
import tempfile
import time
from pathlib import Path
from typing import Iterator

TOKENS_PER_CORE = 4
TOKENS = TOKENS_PER_CORE * max(2, os.cpu_count() or 2)
CPU_DEFAULT = 4  # a CPU-bound test: a whole core (measured 0.9-1.1 cores, UTM4D_TEST_CPU_LOG, 2026-12-23)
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


def _cpu_s() -> float:
    """CPU s of this process and of the children it has waited for (user + system)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


@contextlib.contextmanager
def cpu_logged(nodeid: str, n_tokens: int) -> Iterator[None]:
    """With ``UTM4D_TEST_CPU_LOG`` set: one JSON line per test there (start, end UNIX s; cpu_s;
    tokens). Children a test leaves running are not counted (the tests stop what they start)."""
    path = os.environ.get("UTM4D_TEST_CPU_LOG")
    if not path:
        yield
        return
    t0, c0 = time.time(), _cpu_s()
    try:
        yield
    finally:
        line = json.dumps({"test": nodeid, "tokens": n_tokens, "start": t0, "end": time.time(),
                           "cpu_s": _cpu_s() - c0, "worker": os.environ.get("PYTEST_XDIST_WORKER", "")})
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, (line + "\n").encode())  # one write, O_APPEND: lines never interleave
        finally:
            os.close(fd)


def report(path: str, top: int = 25) -> str:
    """Per test: wall s, CPU s, cores used (CPU / wall) against the cores its tokens claim; and the
    machine's load over the run (the CPU of the tests running at each second, spread evenly over
    each test's wall time) against the cores there are."""
    rows = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    if not rows:
        return f"{path}: no tests logged"
    out = [f"{'test':<90} {'tok':>3} {'wall s':>7} {'cpu s':>7} {'cores':>5} {'claims':>6}"]
    for r in sorted(rows, key=lambda r: -r["cpu_s"])[:top]:
        wall = max(r["end"] - r["start"], 1e-9)
        out.append(f"{r['test'][:90]:<90} {r['tokens']:>3} {wall:7.1f} {r['cpu_s']:7.1f} "
                   f"{r['cpu_s'] / wall:5.2f} {r['tokens'] / TOKENS_PER_CORE:6.2f}")
    over = [r for r in rows if r["end"] - r["start"] > 2 and r["cpu_s"] / (r["end"] - r["start"]) > 1.25 * r["tokens"] / TOKENS_PER_CORE]
    out.append(f"{len(over)} test(s) longer than 2 s used over 1.25x the cores their tokens claim")
    t0 = min(r["start"] for r in rows)
    t1 = max(r["end"] for r in rows)
    load = [0.0] * (int(t1 - t0) + 1)
    for r in rows:
        wall = max(r["end"] - r["start"], 1e-9)
        for s in range(int(r["start"] - t0), int(r["end"] - t0) + 1):
            a, b = max(r["start"], t0 + s), min(r["end"], t0 + s + 1)
            if b > a:
                load[s] += r["cpu_s"] / wall * (b - a)
    cores = os.cpu_count() or 2
    busy = sum(1 for x in load if x > cores)
    out.append(f"run {t1 - t0:.0f} s, {sum(r['cpu_s'] for r in rows):.0f} CPU-s in the tests; "
               f"{busy} s with the tests asking more than {cores} cores (mean-rate estimate)")
    return "\n".join(out)


if __name__ == "__main__":
    import sys

    print(report(sys.argv[1]))
