"""What the hub's tracking margin covers (issue 25 item 3): the tracking error measured on real PX4.

The hub separates plans by delta + margin so that the *flown* distance stays >= delta while both
drones of a pair are off their plans. The worst that can happen to a pair is the two errors in
opposite directions, so the margin must cover twice the worst error of one drone, in steady
flight and in the transient after a revision. :data:`MEASURED` holds those errors as measured on
real PX4 SITL (SIH quadrotor, the default ``trajectory`` follower, still air). Each figure names
the command that reproduces it. :func:`margin_report` is what ``utm4d serve`` says about its
margin at start-up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class TrackingError:
    """One measured worst tracking error (m) of the default follower on real PX4 SITL."""

    what: str
    worst_m: float  # m, the largest distance to the plan flown, over all flights
    flights: int
    command: str
    date: str


MEASURED: tuple[TrackingError, ...] = (
    TrackingError("steady flight (the 8 s before a revision's change)", 0.35, 9,
                  "python sitl/revision_transient.py --build ../shared/px4-sitl --flights 3 --out out/transient2; "
                  "--report --out out/transient2", "2026-12-24"),
    TrackingError("after a revision (12.5 m lateral, vertical or a 5 s delay, to the plan's end)", 0.52, 9,
                  "python sitl/revision_transient.py --build ../shared/px4-sitl --flights 3 --out out/transient2; "
                  "--report --out out/transient2", "2026-12-24"),
    TrackingError("the ring, eight drones revised through one point (whole flights)", 0.94, 8,
                  "utm4d demo --scenario 4 --px4 ../shared/px4-sitl --json", "2026-12-24"),
)


def needed_margin(measured: tuple[TrackingError, ...] = MEASURED) -> float:
    """m: twice the worst measured error of one drone (both drones of a pair err at once)."""
    return 2.0 * max(m.worst_m for m in measured)


def margin_report(margin: float, measured: tuple[TrackingError, ...] = MEASURED) -> tuple[bool, str]:
    """(whether ``margin`` m covers the measured tracking errors, one line saying so)."""
    need = needed_margin(measured)
    worst = max(measured, key=lambda m: m.worst_m)
    covers = margin >= need - 1e-9
    text = (f"tracking margin {margin:g} m {'covers' if covers else 'does NOT cover'} twice the worst tracking "
            f"error measured on real PX4 SITL with the trajectory follower ({worst.worst_m:.2f} m, {worst.what}, "
            f"{worst.flights} flights, {worst.date}; needs >= {need:.2f} m; docs/feasibility.md)")
    if not covers:
        text += f": raise --margin to {math.ceil(need * 10.0 - 1e-9) / 10.0:.1f} m or more"
    return covers, text
