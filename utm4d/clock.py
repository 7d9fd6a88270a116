"""One time source (issue 27, item 1): the wall clock for real runs, a virtual clock for fast time.

The hub takes every time it stamps, compares or waits on from a :class:`Clock` it is given
(``Hub(..., clock=...)``): real runs use :data:`WALL` (UNIX time, ``asyncio.sleep``), a fast-time
simulation a :class:`VirtualClock` that moves only when its owner moves it, to the next event, so
that no ``sleep`` decides what happens in a simulated run. Durations of *compute* (how long a
cycle took on this machine) stay ``time.perf_counter`` measurements on purpose: they are what the
machine did, not simulated time.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import time
from typing import Protocol


class Clock(Protocol):
    def time(self) -> float:
        """UNIX s."""

    def monotonic(self) -> float:
        """s, never going back (for intervals and schedules)."""

    async def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` s of this clock's time."""


class WallClock:
    """The machine's clock: ``time.time``, ``time.monotonic``, ``asyncio.sleep``."""

    def time(self) -> float:
        return time.time()

    def monotonic(self) -> float:
        return time.monotonic()

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(max(float(seconds), 0.0))


WALL = WallClock()


class VirtualClock:
    """Simulated time, UNIX s, starting at ``start``: it moves only by :meth:`advance` / :meth:`set`
    (its owner jumps it to the next event); :meth:`sleep` wakes when the clock has passed its end,
    in order of wake-up time."""

    def __init__(self, start: float = 1.8e9):
        self._t = float(start)
        self._sleepers: list[tuple[float, int, asyncio.Future[None]]] = []
        self._seq = itertools.count()

    def time(self) -> float:
        return self._t

    def monotonic(self) -> float:
        return self._t

    def set(self, t: float) -> None:
        """Move to UNIX s ``t`` (not back) and wake every sleeper due by then."""
        t = float(t)
        if t < self._t:
            raise ValueError(f"a virtual clock does not go back ({t} < {self._t})")
        self._t = t
        while self._sleepers and self._sleepers[0][0] <= t:
            _, _, fut = heapq.heappop(self._sleepers)
            if not fut.done():
                fut.set_result(None)

    def advance(self, seconds: float) -> None:
        if not seconds >= 0:
            raise ValueError(f"advance: seconds must be >= 0 (got {seconds!r})")
        self.set(self._t + float(seconds))

    def next_wakeup(self) -> float | None:
        """UNIX s of the earliest pending sleep's end (None: nobody sleeps)."""
        while self._sleepers and self._sleepers[0][2].done():  # cancelled sleeps
            heapq.heappop(self._sleepers)
        return self._sleepers[0][0] if self._sleepers else None

    async def sleep(self, seconds: float) -> None:
        if seconds <= 0:
            await asyncio.sleep(0)
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        heapq.heappush(self._sleepers, (self._t + float(seconds), next(self._seq), fut))
        await fut
