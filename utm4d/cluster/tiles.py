"""Airspace tiles (pure: numbers in, numbers out): which tile a position is in, how wide a halo must
be, which monitor a tile prefers, and which monitor decides a drone pair.

Tiles are horizontal squares of ``tile_size`` m in the cluster frame (ENU at the cluster origin):
tile (i, j) holds ``i * size <= x < (i + 1) * size`` and the same for y. Ownership is assigned
per *block* of ``block`` x ``block`` tiles (contiguous areas keep a monitor's halo small).
"""

from __future__ import annotations

import hashlib
import math
from typing import Iterable, Sequence

import numpy as np

Tile = tuple[int, int]
DEFAULT_TILE_SIZE = 2000.0  # m
DEFAULT_MAX_SPEED = 20.0  # m/s: the fastest drone a cluster admits by default (the halo depends on it)


def tile_of(x: float, y: float, size: float) -> Tile:
    """The tile holding the horizontal position (x, y) m."""
    return (math.floor(x / size), math.floor(y / size))


def tiles_of(xy: np.ndarray, size: float) -> np.ndarray:
    """(n, 2) int64 tile indices of (n, >= 2) positions (m), vectorised."""
    return np.floor(np.asarray(xy, dtype=float)[:, :2] / size).astype(np.int64)


def reach(safety_distance: float, margin: float, max_speed: float, horizon: float, tau: float,
          deviation: float) -> float:
    """How far apart (m, horizontally) two drones can be now and still come within delta + margin
    inside the horizon: each flies at most ``max_speed`` (m/s) for ``horizon + tau`` s (the cycle's
    estimate starts up to one tau after the position that placed it in a tile) and its estimate may
    sit ``deviation`` m off its reported position (a conforming drone rejoining its plan)."""
    return 2.0 * (max_speed * (horizon + tau) + deviation) + safety_distance + margin


def halo_tiles(reach_m: float, size: float) -> int:
    """Rings of tiles around a tile that hold every drone within ``reach_m`` of any point in it."""
    return max(int(math.ceil(reach_m / size - 1e-12)), 0)


def dilate(tiles: Iterable[Tile], rings: int) -> set[Tile]:
    """The tiles within ``rings`` rings (Chebyshev distance) of any of ``tiles``."""
    out: set[Tile] = set()
    r = range(-rings, rings + 1)
    for i, j in tiles:
        out.update((i + di, j + dj) for di in r for dj in r)
    return out


def block_of(tile: Tile, block: int) -> Tile:
    return (tile[0] // block, tile[1] // block)


def _score(block: Tile, member: str) -> int:
    h = hashlib.blake2b(f"{block[0]},{block[1]}|{member}".encode(), digest_size=8)
    return int.from_bytes(h.digest(), "big")


def preferred_owner(tile: Tile, members: Sequence[str], block: int = 1) -> str | None:
    """Rendezvous (highest random weight) hashing of the tile's block over the live monitors: every
    monitor computes the same answer from the same membership, and a monitor's loss moves only the
    blocks it held."""
    if not members:
        return None
    b = block_of(tile, block)
    return max(members, key=lambda mb: (_score(b, mb), mb))


def effective_priority(priority: int, movable: bool, owned: bool, owner: str | None, me: str,
                       unheard: int) -> tuple[int, int]:
    """(priority as the cycle ranks it, bias) for a drone seen by monitor ``me``.

    Priorities are doubled so that a drone another monitor owns can be ranked half a step above or
    below the equal-priority drones this one owns: at equal priority across two monitors the drone
    of the monitor with the larger id moves (it ranks lower), so exactly one of the two monitors
    moves one drone. A drone that cannot hear a revision outranks all (``unheard``)."""
    if not movable:
        return unheard, 0
    if owned or owner is None:
        return 2 * int(priority), 0
    bias = -1 if owner > me else 1  # the other monitor's drone yields at equal priority iff its id is larger
    return 2 * int(priority) + bias, bias


def decider(priority_a: int, priority_b: int, movable_a: bool, movable_b: bool, owner_a: str | None,
            owner_b: str | None, id_a: str, id_b: str) -> str | None:
    """The monitor that decides pair (a, b) (owners: the monitors owning each drone's tile): the owner
    of the drone that moves. One monitor owning both decides; otherwise the drone that cannot hear a
    revision never moves, then the lower priority moves, and at equal priority the drone of the
    monitor with the larger id (the same rule as :func:`effective_priority`, so the monitors agree
    without talking); if neither can move, the owner of the smaller id reports it."""
    if owner_a == owner_b:
        return owner_a
    if movable_a != movable_b:
        return owner_a if movable_a else owner_b
    if not movable_a:
        return owner_a if id_a < id_b else owner_b
    if priority_a != priority_b:
        return owner_a if priority_a < priority_b else owner_b
    return max(owner_a or "", owner_b or "") or None
