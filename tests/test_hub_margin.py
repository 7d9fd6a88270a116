"""What the hub's margin covers (issue 25 item 3): the measured tracking errors and the start-up line."""

from __future__ import annotations

from utm4d.hub import DEFAULT_MARGIN, MEASURED, margin_report
from utm4d.hub.margin import TrackingError, needed_margin


def test_the_margin_must_cover_twice_the_worst_measured_error():
    table = (TrackingError("steady", 0.4, 3, "cmd", "2026-12-24"), TrackingError("after a revision", 1.1, 3, "cmd", "2026-12-24"))
    assert needed_margin(table) == 2.2
    ok, text = margin_report(2.5, table)
    assert ok and text.startswith("tracking margin 2.5 m covers") and "1.10 m, after a revision" in text
    ok, text = margin_report(2.0, table)
    assert not ok and "does NOT cover" in text and text.endswith("raise --margin to 2.2 m or more")


def test_the_measured_table_names_its_commands_and_the_default_is_judged_on_it():
    assert MEASURED and all(m.worst_m > 0 and m.flights > 0 and m.command and m.date for m in MEASURED)
    ok, text = margin_report(DEFAULT_MARGIN)
    assert ok == (DEFAULT_MARGIN >= needed_margin())
