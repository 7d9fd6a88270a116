"""The drone link: one WebSocket per drone at ``/ws/drone`` (protocol in :mod:`utm4d.messages`).

``register`` first (token, plan: authenticated and ranked by the authority, journalled before the
``accepted``), then telemetry and acks; revisions go out through the connection's bounded queue.
A peer that misbehaves gets an ``error`` or is dropped; it never takes the hub down.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time

from pydantic import BaseModel
from starlette.websockets import WebSocket, WebSocketDisconnect

from .. import messages as m
from . import protocol
from .service import Hub

log = logging.getLogger("utm4d.hub")


class Connection:
    """One drone WebSocket: an outbound queue drained by a sender task the link handler owns."""

    def __init__(self, ws: WebSocket, peer: str, maxsize: int):
        self.ws = ws
        self.peer = peer
        self.drone_id: str | None = None
        self.queue: asyncio.Queue[str] = asyncio.Queue(maxsize)
        self.closed = asyncio.Event()

    def send(self, msg: BaseModel) -> bool:
        """Queue a frame; a connection too slow to keep up is closed (returns False)."""
        try:
            self.queue.put_nowait(m.dump(msg))
            return True
        except asyncio.QueueFull:
            log.warning("drone link %s (%s): send queue full, closing", self.peer, self.drone_id)
            self.closed.set()
            return False

    async def sender(self) -> None:
        while True:
            text = await self.queue.get()
            await self.ws.send_text(text)


async def _receive_text(ws: WebSocket) -> str | None:
    """Next text (or binary, decoded) frame; None when the peer went away."""
    msg = await ws.receive()
    if msg["type"] == "websocket.disconnect":
        return None
    if msg.get("text") is not None:
        return msg["text"]
    data = msg.get("bytes") or b""
    return data.decode("utf-8", errors="replace")


async def drone_link(hub: Hub, ws: WebSocket) -> None:
    """Serve one drone WebSocket until it closes (the ``/ws/drone`` route)."""
    peer = f"{ws.client.host}:{ws.client.port}" if ws.client else "?"
    await ws.accept()
    conn = Connection(ws, peer, hub.config.send_queue)
    try:
        try:
            text = await asyncio.wait_for(_receive_text(ws), hub.config.register_timeout)
        except asyncio.TimeoutError:
            log.warning("drone link %s: no register within %.1f s, closing", peer, hub.config.register_timeout)
            await ws.close(code=1008)
            return
        if text is None:
            return
        try:
            msg = m.parse_drone_message(text)
            if not isinstance(msg, m.Register):
                raise m.ProtocolError("state", "first message must be register", msg.type)
        except m.ProtocolError as e:
            hub.bad_messages += 1
            log.warning("drone link %s: %s: %s (closing)", peer, e.code, e)
            await ws.send_text(m.dump(e.to_error()))
            await ws.close(code=1008)
            return
        reply, d = await protocol.register(hub, msg, conn)
        if isinstance(reply, m.Rejected) or d is None:
            await ws.send_text(m.dump(reply))
            await ws.close(code=1008)
            return
        if reply is None:  # not recorded yet where the monitoring sees it: the drone retries
            await ws.close(code=1013)  # try again later: the drone's client reconnects with back-off
            return
        await ws.send_text(m.dump(reply))
        async with asyncio.TaskGroup() as tg:
            sender = tg.create_task(conn.sender(), name=f"utm4d-send-{d.id}")
            closer = tg.create_task(conn.closed.wait(), name=f"utm4d-close-{d.id}")
            receiver = tg.create_task(_receive_loop(hub, conn, d.id), name=f"utm4d-recv-{d.id}")
            await asyncio.wait({sender, closer, receiver}, return_when=asyncio.FIRST_COMPLETED)
            for t in (sender, closer, receiver):
                t.cancel()
    except* WebSocketDisconnect:
        pass
    except* Exception as eg:  # the link dies, the hub does not
        for e in eg.exceptions:
            if not _is_disconnect(e):
                log.warning("drone link %s (%s): closed on %s: %s", peer, conn.drone_id, type(e).__name__, e)
    finally:
        hub.detach(conn)
        with contextlib.suppress(Exception):
            await ws.close(code=1000)


def _is_disconnect(e: BaseException) -> bool:
    name = type(e).__name__
    return isinstance(e, (WebSocketDisconnect, ConnectionError)) or name in ("ClientDisconnected", "ConnectionClosed")


async def _receive_loop(hub: Hub, conn: Connection, drone_id: str) -> None:
    rate, burst = hub.config.rate_limit, float(hub.config.rate_burst)
    bucket, last, dropped = burst, time.monotonic(), 0
    while True:
        text = await _receive_text(conn.ws)
        if text is None:
            return
        d = hub.drones.get(drone_id)
        if d is None or d.conn is not conn:
            return  # superseded by a newer registration
        now = time.monotonic()
        bucket, last = min(burst, bucket + (now - last) * rate), now
        if bucket < 1.0:  # flood: drop the frame; a sustained flood closes the link
            hub.rate_limited += 1
            dropped += 1
            if dropped == 1:
                log.warning("drone link %s (%s): over %g frames/s, dropping", conn.peer, drone_id, rate)
                conn.send(m.Error(code="rate_limited", message=f"over {rate:g} frames/s: frames dropped"))
            if dropped >= burst:
                log.warning("drone link %s (%s): flood of %d frames dropped, closing", conn.peer, drone_id, dropped)
                deadline = time.monotonic() + 1.0  # let the sender deliver the rate_limited error first
                while not conn.queue.empty() and time.monotonic() < deadline:
                    await asyncio.sleep(0.01)
                await asyncio.sleep(0.01)
                await conn.ws.close(code=1008)
                return
            continue
        bucket -= 1.0
        dropped = 0
        try:
            msg = m.parse_drone_message(text)
        except m.ProtocolError as e:
            hub.bad_messages += 1
            log.warning("drone link %s (%s): %s: %s", conn.peer, drone_id, e.code, e)
            conn.send(e.to_error())
            continue
        if not protocol.receive(hub, conn, drone_id, msg):
            return
