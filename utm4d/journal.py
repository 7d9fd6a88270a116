"""SQLite journal of the hub: every accepted plan and revision, every conflict, downsampled telemetry.

Writes never block the event loop: :meth:`Journal.record_*` only put a row on a queue that one writer
thread (owned by the journal: started by :meth:`open`, joined by :meth:`close`) commits in batches.
WAL mode with ``synchronous=FULL`` so a committed row survives a crash of the hub (issue 6 builds
restart and recovery on these tables). Reads use their own connection; call them through
``asyncio.to_thread`` from async code.
"""

from __future__ import annotations

import asyncio
import json
import logging
import queue
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

log = logging.getLogger("utm4d.journal")

SCHEMA_VERSION = 1
SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS plans (
    drone_id   TEXT    NOT NULL,
    revision   INTEGER NOT NULL,
    recorded   REAL    NOT NULL,  -- UNIX s
    epoch      REAL    NOT NULL,  -- UNIX s of plan time 0
    priority   INTEGER NOT NULL,
    max_speed  REAL    NOT NULL,  -- m/s
    origin     TEXT,              -- JSON {lat, lon, alt} or NULL
    waypoints  TEXT    NOT NULL,  -- JSON [[x, y, z, t], ...] ENU m, plan s
    source     TEXT    NOT NULL,  -- 'register' or 'revision'
    reason     TEXT,              -- JSON RevisionReason for revisions
    acked      REAL,              -- UNIX s of the drone's ack, NULL until then
    PRIMARY KEY (drone_id, revision, recorded)
);
CREATE TABLE IF NOT EXISTS conflicts (
    id          INTEGER PRIMARY KEY,
    drone_a     TEXT NOT NULL,
    drone_b     TEXT NOT NULL,
    detected    REAL NOT NULL,     -- UNIX s of first detection
    updated     REAL NOT NULL,     -- UNIX s of last change
    time        REAL NOT NULL,     -- UNIX s of the predicted loss of separation
    distance    REAL NOT NULL,     -- m, estimated minimum waypoint separation
    status      TEXT NOT NULL,     -- open | resolved | unresolved | cleared
    resolution  TEXT               -- JSON: revisions issued, remaining pairs
);
CREATE TABLE IF NOT EXISTS telemetry (
    drone_id        TEXT NOT NULL,
    time            REAL NOT NULL,  -- UNIX s
    x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL,     -- ENU m
    vx REAL NOT NULL, vy REAL NOT NULL, vz REAL NOT NULL,  -- ENU m/s
    schedule_offset REAL NOT NULL,  -- s
    revision        INTEGER NOT NULL
);
CREATE INDEX IF NOT EXISTS telemetry_drone_time ON telemetry (drone_id, time);
CREATE TABLE IF NOT EXISTS events (
    time      REAL NOT NULL,  -- UNIX s
    drone_id  TEXT NOT NULL,
    kind      TEXT NOT NULL,  -- lost | reconnected | non_conforming | conforming
    detail    TEXT            -- JSON
);
"""

_STOP = object()



def _decode(rows: list[dict[str, Any]], *columns: str) -> list[dict[str, Any]]:
    """Decode the JSON text ``columns`` of query rows in place (NULL stays None)."""
    for r in rows:
        for k in columns:
            if r[k] is not None:
                r[k] = json.loads(r[k])
    return rows

class Journal:
    """Append-only hub journal on one SQLite file. Use ``await j.open()`` / ``await j.close()``."""

    def __init__(self, path: str | Path, telemetry_period: float = 1.0):
        self.path = str(path)
        self.telemetry_period = telemetry_period  # s, keep at most one telemetry row per drone per period
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._last_telemetry: dict[str, float] = {}
        self._pending = 0
        self._queued = 0  # rows queued so far (FIFO: rows are committed in this order)
        self._done = 0  # rows committed (or failed) so far
        self._lock = threading.Lock()
        self._drained = threading.Condition(self._lock)
        self.errors = 0

    # -- lifecycle ---------------------------------------------------------------------------

    async def open(self) -> "Journal":
        await asyncio.to_thread(self._init_db)
        self._thread = threading.Thread(target=self._writer, name="utm4d-journal", daemon=True)
        self._thread.start()
        return self

    async def close(self) -> None:
        if self._thread is None:
            return
        self._queue.put(_STOP)
        await asyncio.to_thread(self._thread.join)
        self._thread = None

    async def __aenter__(self) -> "Journal":
        return await self.open()

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    def _connect(self) -> sqlite3.Connection:
        con = sqlite3.connect(self.path, timeout=30, isolation_level=None, check_same_thread=False)
        con.execute("PRAGMA journal_mode=WAL")
        con.execute("PRAGMA synchronous=FULL")
        return con

    def _init_db(self) -> None:
        if self.path != ":memory:":
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        con = self._connect()
        try:
            con.executescript(SCHEMA)
            cols = {r[1] for r in con.execute("PRAGMA table_info(plans)")}
            if "accepted" not in cols:  # journals written before issue 6
                con.execute("ALTER TABLE plans ADD COLUMN accepted INTEGER")  # 1 / 0 / NULL (no ack yet)
            con.execute("INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        finally:
            con.close()

    # -- writes (non-blocking) -----------------------------------------------------------------

    def _put(self, sql: str, args: tuple[Any, ...]) -> None:
        with self._lock:
            self._pending += 1
            self._queued += 1
        self._queue.put((sql, args))

    def record_plan(
        self,
        drone_id: str,
        revision: int,
        epoch: float,
        priority: int,
        max_speed: float,
        waypoints: list[list[float]],
        origin: dict[str, float] | None,
        source: str,
        reason: dict[str, Any] | None = None,
        recorded: float | None = None,
    ) -> None:
        """``recorded``: UNIX s (default now); the hub passes a revision's ``issued_at``."""
        self._put(
            "INSERT OR REPLACE INTO plans (drone_id, revision, recorded, epoch, priority, max_speed, origin,"
            " waypoints, source, reason) VALUES (?,?,?,?,?,?,?,?,?,?)",
            (
                drone_id,
                int(revision),
                time.time() if recorded is None else float(recorded),
                float(epoch),
                int(priority),
                float(max_speed),
                json.dumps(origin) if origin is not None else None,
                json.dumps(waypoints),
                source,
                json.dumps(reason) if reason is not None else None,
            ),
        )

    def record_ack(self, drone_id: str, revision: int, when: float, accepted: bool = True) -> None:
        self._put(
            "UPDATE plans SET acked = ?, accepted = ? WHERE drone_id = ? AND revision = ? AND source = 'revision'",
            (float(when), int(bool(accepted)), drone_id, int(revision)),
        )

    def record_event(self, when: float, drone_id: str, kind: str, detail: dict[str, Any] | None = None) -> None:
        """A drone status change (lost, reconnected, non_conforming, conforming)."""
        self._put(
            "INSERT INTO events VALUES (?,?,?,?)",
            (float(when), drone_id, kind, json.dumps(detail) if detail is not None else None),
        )

    def record_conflict(
        self,
        conflict_id: int,
        drone_a: str,
        drone_b: str,
        detected: float,
        updated: float,
        when: float,
        distance: float,
        status: str,
        resolution: dict[str, Any] | None,
    ) -> None:
        """Insert or update conflict ``conflict_id`` (the hub numbers them)."""
        self._put(
            "INSERT INTO conflicts (id, drone_a, drone_b, detected, updated, time, distance, status, resolution)"
            " VALUES (?,?,?,?,?,?,?,?,?) ON CONFLICT(id) DO UPDATE SET updated=excluded.updated,"
            " time=excluded.time, distance=excluded.distance, status=excluded.status,"
            " resolution=excluded.resolution",
            (
                int(conflict_id),
                drone_a,
                drone_b,
                float(detected),
                float(updated),
                float(when),
                float(distance),
                status,
                json.dumps(resolution) if resolution is not None else None,
            ),
        )

    def record_telemetry(
        self,
        drone_id: str,
        t: float,
        position: list[float],
        velocity: list[float],
        schedule_offset: float,
        revision: int,
    ) -> bool:
        """Keep the sample if ``telemetry_period`` s passed since the last one kept for this drone."""
        last = self._last_telemetry.get(drone_id)
        if last is not None and t - last < self.telemetry_period:
            return False
        self._last_telemetry[drone_id] = t
        self._put(
            "INSERT INTO telemetry VALUES (?,?,?,?,?,?,?,?,?,?)",
            (drone_id, float(t), *map(float, position), *map(float, velocity), float(schedule_offset), int(revision)),
        )
        return True

    async def flush(self) -> None:
        """Wait until every row queued so far is committed."""
        with self._lock:
            target = self._queued
        await asyncio.to_thread(self._wait_drained, target)

    def _wait_drained(self, target: int | None = None) -> None:
        """Block until the first ``target`` rows queued (default: all so far) are committed; rows
        queued meanwhile by others do not make the wait longer."""
        with self._drained:
            if target is None:
                target = self._queued
            while self._done < target and self._thread is not None:
                self._drained.wait(0.1)

    # -- the writer thread ---------------------------------------------------------------------

    def _writer(self) -> None:
        con = self._connect()
        try:
            stop = False
            while not stop:
                batch = [self._queue.get()]
                while True:  # drain what is already queued into one transaction
                    try:
                        batch.append(self._queue.get_nowait())
                    except queue.Empty:
                        break
                rows = [b for b in batch if b is not _STOP]
                stop = len(rows) != len(batch)
                if rows:
                    self._commit(con, rows)
                    with self._drained:
                        self._pending -= len(rows)
                        self._done += len(rows)
                        self._drained.notify_all()
        finally:
            con.close()

    def _commit(self, con: sqlite3.Connection, rows: list[tuple[str, tuple[Any, ...]]]) -> None:
        try:
            con.execute("BEGIN")
            for sql, args in rows:
                con.execute(sql, args)
            con.execute("COMMIT")
        except sqlite3.Error as e:  # keep serving: count and log, the hub's state is in memory
            self.errors += 1
            log.error("journal write failed (%d rows lost): %s", len(rows), e)
            try:
                con.execute("ROLLBACK")
            except sqlite3.Error:
                pass

    # -- reads (blocking; use asyncio.to_thread) -------------------------------------------------

    def query(self, sql: str, args: tuple[Any, ...] = ()) -> list[dict[str, Any]]:
        con = self._connect()
        con.row_factory = sqlite3.Row
        try:
            return [dict(r) for r in con.execute(sql, args).fetchall()]
        finally:
            con.close()

    def plans(self, drone_id: str | None = None) -> list[dict[str, Any]]:
        """Journalled plans (oldest first), JSON columns decoded."""
        sql = "SELECT * FROM plans" + (" WHERE drone_id = ?" if drone_id else "") + " ORDER BY recorded, revision"
        return _decode(self.query(sql, (drone_id,) if drone_id else ()), "origin", "waypoints", "reason")

    def conflicts(self) -> list[dict[str, Any]]:
        return _decode(self.query("SELECT * FROM conflicts ORDER BY id"), "resolution")

    def telemetry(self, drone_id: str) -> list[dict[str, Any]]:
        return self.query("SELECT * FROM telemetry WHERE drone_id = ? ORDER BY time", (drone_id,))

    def events(self) -> list[dict[str, Any]]:
        return _decode(self.query("SELECT * FROM events ORDER BY time, rowid"), "detail")

    def restore(self) -> dict[str, Any]:
        """What a restarted hub needs (blocking; the hub calls it at start through a thread).

        ``drones``: per drone id, ``plan`` (the row recorded last: the plan the hub held), ``revision``
        (the highest revision journalled: numbering stays monotonic), ``revisions`` (the revision rows,
        oldest first) and ``telemetry`` (the last kept sample or None); ``conflicts`` (all rows);
        ``origin`` (the hub frame: the origin of the first plan journalled with one, or None);
        ``next_conflict`` (first free conflict id).
        """
        if not Path(self.path).exists() and self.path != ":memory:":
            return {"drones": {}, "conflicts": [], "origin": None, "next_conflict": 1}
        plans = self.plans()
        drones: dict[str, dict[str, Any]] = {}
        origin = None
        for r in plans:
            if origin is None and r["origin"] is not None:
                origin = r["origin"]
            d = drones.setdefault(r["drone_id"], {"revision": 0, "revisions": [], "telemetry": None})
            d["plan"] = r
            d["revision"] = max(d["revision"], int(r["revision"]))
            if r["source"] == "revision":
                d["revisions"].append(r)
        for t in self.query(
            "SELECT t.* FROM telemetry t JOIN (SELECT drone_id, MAX(time) AS m FROM telemetry GROUP BY drone_id) l"
            " ON t.drone_id = l.drone_id AND t.time = l.m"
        ):
            if t["drone_id"] in drones:
                drones[t["drone_id"]]["telemetry"] = t
        conflicts = self.conflicts()
        return {
            "drones": drones,
            "conflicts": conflicts,
            "origin": origin,
            "next_conflict": max((c["id"] for c in conflicts), default=0) + 1,
        }
