"""Progress of long runs: what ``utm4d fly`` / ``demo`` / ``track`` / ``bench`` show while they work.

- :class:`StatusLine`: one line of status; on a terminal it is rewritten in place (a live line,
  refreshed every ``refresh`` s), elsewhere (a pipe, a CI log) a new line every ``every`` s.
  Ordinary lines printed through :meth:`StatusLine.message` go above it. A closed stream (``| head``)
  silently turns it off: progress never ends a flight.
- :class:`FlightStatus` / :class:`FleetStatus`: a flight's phase (from ``utm4d.flight``'s
  events), plan time, time error and the distance to the nearest other drone (when the other
  drones' positions are known, as in the demo), formatted for that line. Pure bookkeeping: fed
  from the flight loop's callbacks, which must not block.
- :func:`ticker`: the asyncio task that redraws a StatusLine, owned by an ``async with``.
- :class:`Bar`: a progress bar over a known total (tqdm on a terminal, plain lines elsewhere), with
  a heartbeat thread so that the elapsed time moves while one long step runs.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import re
import shutil
import sys
import threading
import time
from typing import Any, Callable, Iterator, TextIO

import numpy as np

DEFAULT_EVERY = 5.0  # s between plain status lines (not a terminal)
DEFAULT_REFRESH = 0.5  # s between redraws of the live line (terminal)
BAR_EVERY = 10.0  # s between plain progress lines of a Bar (not a terminal)


def is_tty(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):
        return False


class StatusLine:
    """A status line on ``stream`` (live on a terminal, a new line every ``every`` s otherwise)."""

    def __init__(self, stream: TextIO | None = None, *, every: float = DEFAULT_EVERY,
                 refresh: float = DEFAULT_REFRESH, tty: bool | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.stream = stream if stream is not None else sys.stderr
        self.tty = is_tty(self.stream) if tty is None else tty
        self.every = every
        self.refresh = refresh
        self.clock = clock
        self.live = ""  # the text shown on the terminal's last line
        self.last = -math.inf
        self.closed = False
        self.lines = 0  # status lines written (plain mode) or redraws (live mode)
        self._lock = threading.Lock()  # log records may come from other threads (MAVSDK's)

    @property
    def period(self) -> float:
        return self.refresh if self.tty else self.every

    def _write(self, text: str) -> None:
        with self._lock:
            if self.closed:
                return
            try:
                self.stream.write(text)
                self.stream.flush()
            except (OSError, ValueError):  # closed pipe or stream: stop showing progress, keep working
                self.closed = True

    def _fit(self, text: str) -> str:
        width = shutil.get_terminal_size((100, 24)).columns - 1
        return text if len(text) <= width else text[: max(0, width - 1)] + "…"

    def update(self, text: str, force: bool = False) -> bool:
        """Show ``text`` if a refresh is due (or ``force``); True if it was written."""
        now = self.clock()
        if not force and now - self.last < self.period:
            return False
        self.last = now
        self.lines += 1
        if self.tty:
            self.live = self._fit(text)
            self._write("\r" + self.live + "\x1b[K")
        else:
            self._write(text + "\n")
        return True

    def message(self, text: str) -> None:
        """An ordinary line, printed above the live line (which is redrawn after it)."""
        if self.tty and self.live:
            self._write("\r\x1b[K" + text + "\n" + self.live + "\x1b[K")
        else:
            self._write(text + "\n")

    def close(self) -> None:
        """End the live line (clear it: the caller prints its summary next)."""
        if self.tty and self.live:
            self._write("\r\x1b[K")
            self.live = ""

    def finish(self) -> None:
        """Clear the live line and show no more status (messages still print)."""
        self.close()
        self.every = self.refresh = math.inf


class _AboveLine:
    """A stream for logging handlers: each record is printed above the live status line."""

    def __init__(self, line: StatusLine):
        self.line = line

    def write(self, text: str) -> None:
        text = text.rstrip("\n")
        if text:
            self.line.message(text)

    def flush(self) -> None:
        pass


def route_logging(line: StatusLine) -> None:
    """On a terminal, send the root logger's console records above ``line`` (so a log record never
    lands in the middle of the live line). Nothing to do when the line is not live."""
    import logging

    if not line.tty:
        return
    for h in logging.getLogger().handlers:
        if type(h) is logging.StreamHandler and h.stream in (line.stream, sys.stderr, sys.stdout):
            h.setStream(_AboveLine(line))  # type: ignore[arg-type]


@contextlib.asynccontextmanager
async def ticker(line: StatusLine, text: Callable[[], str | None]) -> Any:
    """Redraw ``line`` with ``text()`` every refresh period while the body runs (None: skip);
    the task is cancelled and awaited on exit, and the live line cleared."""

    async def run() -> None:
        while True:
            await asyncio.sleep(min(line.period, 0.5))
            t = text()
            if t:
                line.update(t)

    task = asyncio.create_task(run(), name="utm4d-status")
    try:
        yield line
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        line.close()


# ---------------------------------------------------------------------------------------------
# Flights

# utm4d.flight event text (prefix) -> phase shown
_REVISED_END = re.compile(r"ends at ([-+0-9.eE]+) s")
_PHASES = (
    ("armed", "taking off"),
    ("took off", "climbing"),
    ("offboard: to the first waypoint", "to first waypoint"),
    ("at the first waypoint", "waiting for start"),
    ("following plan", "following"),
    ("link lost", "LINK LOST"),
    ("link back", "following"),
    ("stop requested", "stopping"),
    ("plan over: landing", "landing"),
    ("hold; landing", "landing"),
    ("landed and disarmed", "landed"),
    ("landing not confirmed", "landing?"),
)


class FlightStatus:
    """One drone's status for the status line (fed by ``on_event`` / ``on_sample``)."""

    def __init__(self, plan_id: str, t_end: float | None = None, epoch: float | None = None):
        self.id = plan_id
        self.t_end = t_end  # s, the plan's last waypoint time
        self.epoch = epoch  # UNIX s of plan t = 0, when known before the flight starts
        self.phase = "connecting"
        self.t: float | None = None  # plan time of the last sample
        self.time_error: float | None = None
        self.position: np.ndarray | None = None  # ENU m
        self.revisions = 0
        self.done = False
        self.since = time.monotonic()  # when the phase began

    def _set_phase(self, phase: str) -> None:
        if phase != self.phase:
            self.phase, self.since = phase, time.monotonic()

    def on_event(self, text: str) -> None:
        for prefix, phase in _PHASES:
            if text.startswith(prefix):
                self._set_phase(phase)
                break
        if text.startswith("plan revised"):
            self.revisions += 1
            end = _REVISED_END.search(text)  # the flight's "plan revised: N waypoints, ends at T s"
            if end:
                self.t_end = float(end.group(1))
        if self.phase in ("landed", "landing?"):
            self.done = True

    def on_sample(self, s: Any) -> None:
        """A :class:`utm4d.flight.FlightSample` (called at the follower's rate: cheap)."""
        self.t = float(s.t)
        self.time_error = float(s.time_error)
        self.position = np.asarray(s.position, dtype=float)
        self.epoch = float(s.epoch)
        if self.phase not in ("following", "LINK LOST", "stopping"):
            self._set_phase("following")

    def plan_time(self, now: float | None = None) -> float | None:
        """Plan clock now (s): from the last sample while following, else from the known start."""
        if self.epoch is not None:
            return (time.time() if now is None else now) - self.epoch
        return self.t

    @property
    def flying_plan(self) -> bool:
        """Following and its position fresh (the nearest-drone distance means something)."""
        return self.phase == "following" and self.position is not None

    def text(self, nearest: tuple[str, float] | None = None, now: float | None = None,
             with_time: bool = True) -> str:
        t = self.plan_time(now)
        over = self.phase == "following" and t is not None and self.t_end is not None and t > self.t_end
        phase = "holding at the end" if over else self.phase
        if self.phase not in ("following", "landed"):
            phase += f" {time.monotonic() - self.since:.0f} s"
        parts = [f"{self.id} {phase}"]
        if with_time and t is not None and not self.done:
            parts.append(f"t={t:+.1f}" + (f"/{self.t_end:.1f} s" if self.t_end is not None else " s"))
        if self.time_error is not None and self.phase == "following" and not over:
            # the follower's time error: scheduled time of the closest point minus now (<0: late)
            parts.append(f"time err {self.time_error:+.2f} s")
        if nearest is not None and self.flying_plan:
            parts.append(f"nearest {nearest[0]} {nearest[1]:.1f} m")
        if self.revisions:
            parts.append(f"rev {self.revisions}")
        return " ".join(parts)


class FleetStatus:
    """The drones of one process (the demo), sharing one ENU frame and one plan clock."""

    def __init__(self) -> None:
        self.drones: dict[str, FlightStatus] = {}

    def add(self, plan_id: str, t_end: float | None = None, epoch: float | None = None) -> FlightStatus:
        self.drones[plan_id] = FlightStatus(plan_id, t_end, epoch)
        return self.drones[plan_id]

    def _get(self, plan_id: str) -> FlightStatus:
        return self.drones.get(plan_id) or self.add(plan_id)

    def event(self, plan_id: str, text: str) -> None:
        self._get(plan_id).on_event(text)

    def sample(self, s: Any) -> None:
        self._get(s.plan_id).on_sample(s)

    def nearest(self, plan_id: str) -> tuple[str, float] | None:
        """The closest other drone with a known position, and its distance (m)."""
        me = self.drones[plan_id]
        if not me.flying_plan:
            return None
        best = None
        for other in self.drones.values():
            if other.id == plan_id or not other.flying_plan:
                continue
            d = float(np.linalg.norm(other.position - me.position))
            if best is None or d < best[1]:
                best = (other.id, d)
        return best

    def text(self, now: float | None = None) -> str | None:
        if not self.drones or all(d.done for d in self.drones.values()):
            return None
        times = [d.plan_time(now) for d in self.drones.values() if d.plan_time(now) is not None]
        head = f"[t={max(times):+7.2f} s]" if times else "[status]"
        return head + " " + " | ".join(d.text(self.nearest(d.id), now, with_time=False)
                                       for d in self.drones.values())


# ---------------------------------------------------------------------------------------------
# Bars


def _duration(s: float) -> str:
    s = max(0.0, s)
    if s < 60:
        return f"{s:.0f} s"
    if s < 3600:
        return f"{int(s // 60)} min {int(s % 60):02d} s"
    return f"{int(s // 3600)} h {int(s % 3600 // 60):02d} min"


class Bar:
    """Progress over ``total`` units: tqdm on a terminal; elsewhere a plain line every ``every`` s
    (``desc: 40/200 runs (20 %), 1 min 10 s elapsed, ~4 min 40 s left``). Nothing at all for runs
    shorter than ``delay`` s. A heartbeat thread (owned: stopped and joined by :meth:`close`)
    keeps the elapsed time moving while one long step runs."""

    def __init__(self, total: float, desc: str, unit: str = "it", *, stream: TextIO | None = None,
                 tty: bool | None = None, every: float | None = None, delay: float = 0.0, disable: bool = False):
        self.stream = stream if stream is not None else sys.stderr
        self.tty = is_tty(self.stream) if tty is None else tty
        self.total, self.desc, self.unit = float(total), desc, unit
        self.every = BAR_EVERY if every is None else every
        self.delay, self.disable = delay, disable
        self.n = 0.0
        self.t0 = time.monotonic()
        self.last_line = self.t0
        self.lines: list[str] = []  # plain lines written (for tests)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._tqdm = None
        if disable:
            self._thread = None
            return
        if self.tty:
            from tqdm import tqdm

            try:  # a terminal that reports 0 columns (some ptys) would get an empty bar
                sized = os.get_terminal_size(self.stream.fileno()).columns > 0
            except (OSError, ValueError, AttributeError):
                sized = False
            self._tqdm = tqdm(total=total, desc=desc, unit=unit, file=self.stream, delay=delay, leave=False,
                              dynamic_ncols=sized, ncols=None if sized else 100, nrows=None if sized else 24,
                              bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} {unit} "
                                         "[{elapsed}<{remaining}]")
        self._thread = threading.Thread(target=self._beat, name="utm4d-progress", daemon=True)
        self._thread.start()

    def _beat(self) -> None:
        period = 1.0 if self.tty else min(self.every, 1.0)
        while not self._stop.wait(period):
            with self._lock:
                if self._tqdm is not None:
                    if time.monotonic() - self.t0 >= self.delay:
                        self._tqdm.refresh()
                elif time.monotonic() - self.last_line >= self.every and time.monotonic() - self.t0 >= self.delay:
                    self._line()

    def _line(self) -> None:
        elapsed = time.monotonic() - self.t0
        self.last_line = time.monotonic()
        pct = 100.0 * self.n / self.total if self.total > 0 else 0.0
        left = f", ~{_duration(elapsed * (self.total - self.n) / self.n)} left" if 0 < self.n < self.total else ""
        n = f"{self.n:.0f}" if self.n == int(self.n) else f"{self.n:.1f}"
        text = f"{self.desc}: {n}/{self.total:.0f} {self.unit} ({pct:.0f} %), {_duration(elapsed)} elapsed{left}"
        self.lines.append(text)
        try:
            self.stream.write(text + "\n")
            self.stream.flush()
        except (OSError, ValueError):
            self._stop.set()

    def update(self, n: float = 1) -> None:
        with self._lock:
            self.n += n
            if self._tqdm is not None:
                self._tqdm.update(n)

    def set(self, n: float) -> None:
        """Set the count (e.g. plan seconds flown)."""
        with self._lock:
            if self._tqdm is not None:
                self._tqdm.update(n - self.n)
            self.n = n

    def set_description(self, desc: str) -> None:
        with self._lock:
            self.desc = desc
            if self._tqdm is not None:
                self._tqdm.set_description(desc, refresh=False)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        if self._tqdm is not None:
            self._tqdm.close()
            self._tqdm = None

    def __enter__(self) -> "Bar":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


@contextlib.contextmanager
def bar(total: float, desc: str, unit: str = "it", **kw: Any) -> Iterator[Bar]:
    b = Bar(total, desc, unit, **kw)
    try:
        yield b
    finally:
        b.close()
