"""UAS geographical zones (EUROCAE ED-269): no-fly and restricted volumes, when they apply, and
which plans fly through them.

One module per concern:

* :mod:`.model` - the file formats (ED-269 JSON, plain GeoJSON) as pydantic models;
* :mod:`.load` - files in, :class:`Zone` records (geodetic) out, one-line :class:`ZoneError`;
* :mod:`.schedule` - applicability periods and daily schedules as absolute time windows;
* :mod:`.index` - zones in the plans' ENU frame (pymap3d) as prisms, in a shapely STRtree;
* :mod:`.detect` - exact segment-vs-prism entry and exit times during each zone's applicability.

Resolution around zones lives with the other resolvers, in :mod:`utm4d.deconfliction.zones`.
"""

from .detect import ZoneDetection, ZonePieces, detect_zones, merge_events, zone_pieces
from .index import NOTICES, PROHIBITED, ZoneIndex, common_origin
from .load import Period, Volume, Zone, ZoneError, load_zones, zones_from_document
from .model import RESTRICTIONS
from .schedule import active_windows, plan_starts

__all__ = [
    "NOTICES", "PROHIBITED", "RESTRICTIONS", "Period", "Volume", "Zone", "ZoneDetection", "ZoneError",
    "ZoneIndex", "ZonePieces", "active_windows", "common_origin", "detect_zones", "load_zones",
    "merge_events", "plan_starts", "zone_pieces", "zones_from_document",
]
