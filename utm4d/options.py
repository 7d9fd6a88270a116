"""Command-line ``NAME=VALUE`` options parsed into numbers (``fly --follower-option``,
``sim --param``): one parser, one set of checks and messages."""

from __future__ import annotations

import math
from typing import Callable, Sequence


def parse_number_options(flag: str, items: Sequence[str] | None,
                         refuse: Callable[[str], str | None]) -> dict[str, float]:
    """``NAME=VALUE`` texts of option ``flag`` as {NAME: finite number}; ``refuse(NAME)`` says why a
    name is not taken (None: taken). ValueError naming the text (also ``utm4d sim --param``)."""
    out: dict[str, float] = {}
    for item in items or []:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"{flag} {item!r}: expected NAME=VALUE")
        why = refuse(key)
        if why is not None:
            raise ValueError(f"{flag} {item!r}: {why}")
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"{flag} {item!r}: expected a number after '='") from None
        if not math.isfinite(value):
            raise ValueError(f"{flag} {item!r}: expected a finite number")
        out[key] = value
    return out
