"""Shared test helpers for the hub tests: simulated drones on a HubClient, subprocess clean-up."""

from __future__ import annotations

import asyncio
import signal
import subprocess
import time

import numpy as np

from utm4d.hub_client import HubClient
from utm4d.plans import position_at


class SimDrone:
    """Flies the client's current plan (perfect tracking, optionally late by `lag` s and displaced
    by `offset` m); logs (UNIX s, x, y, z). `silent` stops the telemetry but not the flight."""

    def __init__(self, client: HubClient, lag: float = 0.0, offset=(0.0, 0.0, 0.0)):
        self.client = client
        self.lag = lag
        self.offset = np.asarray(offset, float)
        self.silent = False
        self.log: list[tuple[float, float, float, float]] = []

    async def fly(self, until_t: float) -> None:
        c = self.client
        while True:
            now = time.time()
            t = now - c.epoch
            p = position_at(c.plan.waypoints, t - self.lag) + self.offset
            if not self.silent:
                c.update(t, p, [0.0, 0.0, 0.0], schedule_offset=self.lag)
            self.log.append((now, *p))
            if t > until_t:
                return
            await asyncio.sleep(0.05)


def stop_processes(procs: list[subprocess.Popen]) -> None:
    """SIGINT every process still running, then kill what does not exit within 20 s."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
