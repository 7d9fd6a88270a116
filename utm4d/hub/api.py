"""The hub's ASGI app: read API (JSON, OpenAPI at ``/docs``), the drone link, the live page.

``GET /traffic``, ``/conflicts`` (paged), ``/plans/{id}``, ``/stats``, ``/health``, ``GET`` /
``PUT /zones`` (UAS geographical zones, :mod:`utm4d.hub.zones`); WebSocket
``/ws/drone`` (:mod:`utm4d.hub.link`); the live page and its stream (:mod:`utm4d.hub.liveview`).
With a read token every route but ``/health`` and the page's static files needs it (one check:
:func:`utm4d.hub.auth.read_allowed`).
"""

from __future__ import annotations

import contextlib
import logging
from typing import Any

from fastapi import FastAPI, HTTPException, Query, Request, WebSocket
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from .. import messages as m
from ..plans import Origin
from .auth import read_allowed
from .link import drone_link
from .liveview import add_routes
from .service import Hub

log = logging.getLogger("utm4d.hub")

MAX_PAGE = 1000  # conflicts per list on one page of GET /conflicts


class DroneOut(BaseModel):
    id: str
    priority: int
    max_speed: float
    connected: bool
    revision: int
    acked_revision: int | None
    revision_in_use: int | None
    epoch: float
    telemetry_time: float | None
    position: list[float] | None
    velocity: list[float] | None
    schedule_offset: float | None
    plan_end: float
    lost: bool = False
    conforming: bool = True
    deviation: float | None = None  # m from the offset-shifted plan at the last check
    telemetry_count: int = 0


class TrafficOut(BaseModel):
    time: float
    origin: Origin | None
    safety_distance: float
    tau: float
    horizon: float
    margin: float
    freeze: float
    cycles: int
    last_cycle: dict[str, Any]
    drones: list[DroneOut]
    events: list[dict[str, Any]] = []  # drone status changes: lost, reconnected, non_conforming, conforming


class ConflictOut(BaseModel):
    id: int
    drones: list[str]
    detected: float
    updated: float
    time: float
    distance: float
    status: str
    cycles: int
    resolution: dict[str, Any]


class ConflictsOut(BaseModel):
    current: list[ConflictOut]  # open / unresolved, newest first
    past: list[ConflictOut]  # resolved / cleared, newest first (the last --conflicts-kept in memory)
    total_current: int = 0
    total_past_in_memory: int = 0
    forgotten: int = 0  # closed records no longer in memory (the journal has them)
    next_before: int | None = None  # ?before= for the next page; null on the last page
    non_conforming: list[str] = []  # drones off their plan right now
    events: list[dict[str, Any]] = []  # non_conforming / conforming / lost / reconnected events


class PlanOut(BaseModel):
    id: str
    revision: int
    priority: int  # what the hub flies it at
    max_speed: float  # m/s, idem
    declared: dict[str, Any] | None = None  # priority / max_speed the drone declared
    authority: dict[str, Any] | None = None  # priority / max_speed of its tokens-file entry (null: not given)
    overridden: list[dict[str, Any]] = []  # [{field, declared, applied, why}]
    origin: Origin | None
    epoch: float
    waypoints: list[list[float]]
    reason: dict[str, Any] | None
    history: list[dict[str, Any]]


def create_app(hub: Hub) -> FastAPI:
    """The hub's ASGI app; its lifespan owns the monitoring loop and the journal."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        async with hub.running():
            yield

    app = FastAPI(
        title="utm4d hub",
        version=str(m.PROTOCOL_VERSION),
        description="U-space hub: 4D monitoring and tactical deconfliction. Drone link: WebSocket /ws/drone.",
        lifespan=lifespan,
    )
    app.state.hub = hub

    @app.middleware("http")
    async def read_token_guard(request: Request, call_next: Any) -> Any:
        """With ``read_token`` set, every HTTP route needs it (``Authorization: Bearer <token>``, or
        ``?token=`` / ``?read_token=`` for a browser page), compared in constant time; except /health
        (liveness) and the live page's static files (``/``, ``/static/*``: no data). The drone link
        has its own per-drone tokens; ``/ws/view`` makes the same check itself."""
        path = request.url.path
        if path not in ("/health", "/") and not path.startswith("/static/") and \
                not read_allowed(hub.config.read_token, request.headers, request.query_params):
            log.warning("read API %s %s from %s: missing or bad read token", request.method, path,
                        request.client.host if request.client else "?")
            return JSONResponse({"detail": "read token required"}, status_code=401,
                                headers={"WWW-Authenticate": "Bearer"})
        return await call_next(request)

    @app.get("/stats")
    async def stats(since: float | None = Query(None, description="UNIX s: percentiles over samples since then")
                    ) -> dict[str, Any]:
        """Link and monitoring figures: telemetry latency, cycle compute / wall / start-lag
        percentiles (s), late cycles, the last cycles, telemetry per drone, bad / rate-limited
        frames, the journal."""
        return await hub.stats(since)

    add_routes(app, hub)  # the live page: GET /, /static/*, WebSocket /ws/view, GET /replay[/{set}]

    @app.get("/traffic", response_model=TrafficOut)
    async def traffic() -> dict[str, Any]:
        """Drones, their last reported state and plan revisions, and the last monitoring cycle."""
        return hub.traffic_view()

    @app.get("/conflicts", response_model=ConflictsOut)
    async def conflicts(limit: int = Query(100, ge=1, le=MAX_PAGE),
                        before: int | None = Query(None, description="only ids below this (paging)")) -> dict[str, Any]:
        """Conflicts still detected (``current``) and closed ones (``past``) with their resolution,
        newest first, at most ``limit`` of each; ``next_before`` pages on."""
        return {
            **hub.conflicts.page(limit, before),
            "non_conforming": sorted(d.id for d in hub.drones.values() if not d.conforming),
            "events": list(hub.events)[-100:],
        }

    @app.get("/plans/{drone_id}", response_model=PlanOut)
    async def plan(drone_id: str) -> dict[str, Any]:
        """A drone's current plan (its own ENU frame, plan seconds), revision, rank (as flown, as
        declared, the authority's, what was overridden) and revision history."""
        view = hub.plan_view(drone_id)
        if view is None:
            raise HTTPException(status_code=404, detail=f"no drone {drone_id!r}")
        return view

    @app.get("/zones")
    async def zones_get() -> dict[str, Any]:
        """The UAS geographical zones in force (what the live page draws): per volume its outline
        in the hub frame (ENU m), floor and ceiling (ENU z m, null when open), restriction, and
        whether its zone applies now; ``version`` changes with every update."""
        return hub.zones.view(hub.origin)

    @app.put("/zones")
    async def zones_put(request: Request) -> dict[str, Any]:
        """Replace the zones in force with an ED-269 JSON or GeoJSON document (the body). Every
        drone whose plan now crosses an active prohibited zone is revised from the next cycle on
        (outside its freeze window). 422 with one line naming the feature and field when the
        document is not valid; the zones in force are kept then."""
        from ..zones import ZoneError, zones_from_document

        try:
            doc = await request.json()
        except ValueError as e:
            raise HTTPException(status_code=422, detail=f"PUT /zones: syntax: {e}") from None
        try:
            zones = zones_from_document(doc, "PUT /zones")
        except ZoneError as e:
            raise HTTPException(status_code=422, detail=str(e)) from None
        hub.zones.replace(zones, "PUT /zones")
        return {"version": hub.zones.version, "count": len(zones),
                "prohibited": sum(1 for z in zones if z.restriction == "PROHIBITED")}

    @app.get("/health")
    async def health() -> dict[str, Any]:
        """Liveness (always 200 while the hub serves); ``status`` degraded with the reasons."""
        return hub.health()

    @app.websocket("/ws/drone")
    async def drone_ws(ws: WebSocket) -> None:
        await drone_link(hub, ws)

    return app
