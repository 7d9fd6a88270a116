"""The UTM hub (paper section 3, Fig. 4, ground segment): drone link, live monitoring and deconfliction.

A package of small modules, imports flowing one way (each imports only those above it):

- :mod:`~utm4d.hub.config`: :class:`HubConfig` and defaults;
- :mod:`~utm4d.hub.margin`: what the tracking margin covers (the error measured on real PX4);
- :mod:`~utm4d.hub.auth`: the tokens file (the authority over priorities and max speeds), the read token;
- :mod:`~utm4d.hub.frames`: plan ENU frames <-> the hub frame;
- :mod:`~utm4d.hub.cycle`: the pure numeric monitoring cycle (estimate, detect, resolve, splice);
- :mod:`~utm4d.hub.state`: drones, samples, revisions, the bounded conflict book;
- :mod:`~utm4d.hub.journal`: the SQLite journal (its faults never hang the hub);
- :mod:`~utm4d.hub.liveview`: the live traffic view and replay;
- :mod:`~utm4d.hub.service`: :class:`Hub`, its state changes and its monitoring loop;
- :mod:`~utm4d.hub.link`: the drone WebSocket;
- :mod:`~utm4d.hub.api`: the FastAPI app (read API, routes);
- :mod:`~utm4d.hub.server`: :class:`HubServer` (uvicorn).
"""

from .auth import Authority, Grant, TokenStore, add_drone, ensure_tokens_file, read_tokens
from .config import DEFAULT_HORIZON, DEFAULT_MARGIN, DEFAULT_TELEMETRY_PERIOD, SPEED_SLACK, HubConfig
from .cycle import CycleResult, DroneSnapshot, PairEvent, estimate_trajectory, monitoring_cycle, splice_revision
from .frames import enu_to_frame
from .journal import Journal
from .margin import MEASURED, margin_report
from .server import HubServer
from .service import Hub
from .state import ConflictRecord, Drone, Sample

__all__ = [
    "Authority", "ConflictRecord", "CycleResult", "DEFAULT_HORIZON", "DEFAULT_MARGIN", "DEFAULT_TELEMETRY_PERIOD",
    "Drone", "DroneSnapshot", "Grant", "Hub", "HubConfig", "HubServer", "Journal", "MEASURED", "PairEvent", "SPEED_SLACK",
    "Sample", "TokenStore", "add_drone", "ensure_tokens_file", "enu_to_frame", "estimate_trajectory",
    "margin_report", "monitoring_cycle", "read_tokens", "splice_revision",
]
