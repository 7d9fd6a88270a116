"""Membership and tile ownership in JetStream KV (``utm4d_leases``), like sessions and ephemeral nodes.

Every member (gateway or monitor) writes ``member.<id>`` = ``{role, expires, ...}`` every lease/5 s,
``expires`` being lease s ahead: one write per member whatever it owns. A monitor claims a tile by
creating ``tile.<i>.<j>`` = ``{owner}``; a claim holds while its owner's heartbeat has not expired.
A live monitor takes over the claim of a dead one (or releases its own to the tile's preferred
monitor) with a compare-and-set on the key's revision, so two monitors never hold one tile. A
monitor that cannot renew its heartbeat stops counting its claims as its own when the heartbeat
it last wrote expires (it may be cut off from NATS while the others take over).

Clocks: expiry instants are UNIX seconds, so the members' clocks must agree to well under the lease
(NTP does; on one machine they are one clock).
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import time
from typing import Any

from .bus import LEASES, Bus, BusError
from .tiles import Tile

log = logging.getLogger("utm4d.cluster")


def tile_key(tile: Tile) -> str:
    return f"tile.{tile[0]}.{tile[1]}"


class Leases:
    """The local mirror of the leases bucket plus this member's heartbeat (``run`` owns both)."""

    def __init__(self, bus: Bus, member: str, role: str, lease: float, info: dict[str, Any] | None = None):
        self.bus = bus
        self.member = member
        self.role = role
        self.lease = float(lease)
        self.info = dict(info or {})
        self.members: dict[str, dict[str, Any]] = {}
        self.claims: dict[Tile, tuple[str, int]] = {}  # tile -> (owner, KV revision)
        self.renewed_at = 0.0  # UNIX s of this member's last heartbeat write that took
        self.started = time.time()
        self.ready = asyncio.Event()
        self.changes = asyncio.Event()  # set on any membership or claim change seen

    # -- mirror --------------------------------------------------------------------------------

    def _on_entry(self, key: str, value: Any, revision: int) -> None:
        kind, _, rest = key.partition(".")
        if kind == "member":
            if value is None:
                self.members.pop(rest, None)
            else:
                self.members[rest] = value
        elif kind == "tile":
            i, _, j = rest.partition(".")
            tile = (int(i), int(j))
            if value is None:
                self.claims.pop(tile, None)
            else:
                known = self.claims.get(tile)
                if known is None or known[1] <= revision:
                    self.claims[tile] = (value["owner"], revision)
        self.changes.set()

    def alive(self, member: str, now: float | None = None) -> bool:
        if member == self.member:
            return self.valid(now)
        m = self.members.get(member)
        return m is not None and m.get("expires", 0.0) > (time.time() if now is None else now)

    def valid(self, now: float | None = None) -> bool:
        """Is this member's own heartbeat still in force (its claims its own)?"""
        return (time.time() if now is None else now) < self.renewed_at + self.lease

    def live(self, role: str, now: float | None = None) -> list[str]:
        now = time.time() if now is None else now
        out = [k for k, v in self.members.items() if v.get("role") == role and v.get("expires", 0.0) > now]
        if self.role == role and self.valid(now) and self.member not in out:
            out.append(self.member)
        return sorted(out)

    def owner(self, tile: Tile, now: float | None = None) -> str | None:
        """The live owner of a tile, or None (unclaimed, or its owner's heartbeat expired)."""
        c = self.claims.get(tile)
        return c[0] if c is not None and self.alive(c[0], now) else None

    def mine(self, now: float | None = None) -> set[Tile]:
        if not self.valid(now):
            return set()
        return {t for t, (o, _) in self.claims.items() if o == self.member}

    # -- writes -----------------------------------------------------------------------------------

    async def heartbeat(self) -> bool:
        now = time.time()
        value = {"role": self.role, "expires": now + self.lease, "started": self.started, "pid": os.getpid(),
                 "host": socket.gethostname(), **self.info}
        try:
            await self.bus.put(LEASES, f"member.{self.member}", value)
        except Exception as e:  # noqa: BLE001 - NATS away: the heartbeat lapses, claims with it
            if self.valid():
                log.warning("member %s: heartbeat not written (%s: %s)", self.member, type(e).__name__, e)
            return False
        self.renewed_at = now
        self.members[self.member] = value
        return True

    async def check_unique(self) -> None:
        """Refuse to start as a member id another live process holds."""
        got = await self.bus.get(LEASES, f"member.{self.member}")
        if got is not None:
            v = got[0]
            if v.get("expires", 0.0) > time.time() and (v.get("pid"), v.get("host")) != (os.getpid(), socket.gethostname()):
                raise BusError(f"--id {self.member}: a live {v.get('role')} already has this id "
                               f"(pid {v.get('pid')} on {v.get('host')}); give each member its own --id")

    async def claim(self, tile: Tile) -> bool:
        """Take the tile: free, or held by a member whose heartbeat expired. True if it is now ours."""
        c = self.claims.get(tile)
        if c is not None and (c[0] == self.member or self.alive(c[0])):
            return c[0] == self.member
        rev = await self.bus.cas(LEASES, tile_key(tile), {"owner": self.member, "since": time.time()},
                                 c[1] if c is not None else None)
        if rev is None:
            return False
        self.claims[tile] = (self.member, rev)
        return True

    async def release(self, tile: Tile) -> bool:
        c = self.claims.get(tile)
        if c is None or c[0] != self.member:
            return False
        if await self.bus.delete(LEASES, tile_key(tile), last=c[1]):
            self.claims.pop(tile, None)
            return True
        return False

    async def leave(self) -> None:
        """Graceful stop: release every claim and the heartbeat, so the others take over at once."""
        for tile in sorted(self.mine(time.time() + 0.0) | {t for t, (o, _) in self.claims.items() if o == self.member}):
            try:
                await asyncio.wait_for(self.release(tile), 2)
            except Exception:  # noqa: BLE001 - the lease lapses by itself
                pass
        try:
            await asyncio.wait_for(self.bus.delete(LEASES, f"member.{self.member}"), 2)
        except Exception:  # noqa: BLE001
            pass

    async def run(self) -> None:
        """The watch and the heartbeat, forever (cancel to stop)."""
        async with asyncio.TaskGroup() as tg:
            tg.create_task(self.bus.watch(LEASES, ">", self._on_entry, self.ready), name=f"leases-watch-{self.member}")
            while True:
                await self.heartbeat()
                await asyncio.sleep(self.lease / 5.0)
