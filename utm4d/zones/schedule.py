"""When a zone applies: its ED-269 applicability periods expanded into absolute time windows."""

from __future__ import annotations

import math
from datetime import timezone
from typing import Any, Sequence

import numpy as np

from .load import Period

DAY = 86400.0  # s
_EPOCH_WEEKDAY = 3  # 1970-01-01 was a Thursday (0 = Monday)


def merge_windows(w: np.ndarray) -> np.ndarray:
    """Union of (W, 2) [start, end) windows: sorted, disjoint, non-touching."""
    w = w[w[:, 1] > w[:, 0]]
    if w.shape[0] <= 1:
        return w
    w = w[np.argsort(w[:, 0], kind="stable")]
    reach = np.maximum.accumulate(w[:, 1])
    new = np.r_[True, w[1:, 0] > reach[:-1]]
    starts = np.flatnonzero(new)
    ends = np.r_[starts[1:], w.shape[0]] - 1
    return np.column_stack([w[starts, 0], reach[ends]])


def active_windows(periods: Sequence[Period], t_lo: float, t_hi: float) -> np.ndarray:
    """The (W, 2) UTC epoch windows (s) in which a zone with these ``periods`` applies, clipped
    to [t_lo, t_hi], merged. A daily window is taken on the days it names in the zone's local
    time; one that ends at or before its start runs past midnight into the next day."""
    out: list[tuple[float, float]] = []
    for p in periods:
        a, b = max(p.start, t_lo), min(p.end, t_hi)
        if not a < b:
            continue
        if not p.schedule:
            out.append((a, b))
            continue
        for s in p.schedule:
            first = math.floor((a + s.offset_s) / DAY) - 1
            last = math.floor((b + s.offset_s) / DAY) + 1
            length = s.end_s - s.start_s if s.end_s > s.start_s else s.end_s + DAY - s.start_s
            for d in range(first, last + 1):
                if (d + _EPOCH_WEEKDAY) % 7 not in s.days:
                    continue
                w0 = d * DAY - s.offset_s + s.start_s
                w0, w1 = max(w0, a), min(w0 + length, b)
                if w0 < w1:
                    out.append((w0, w1))
    return merge_windows(np.asarray(out, dtype=float).reshape(-1, 2))


def plan_starts(plans: Sequence[Any]) -> np.ndarray:
    """(P,) UTC epoch s of each plan's t = 0 (its ``start``; NaN without one). A start without a
    time zone is UTC."""
    out = np.full(len(plans), np.nan)
    for k, p in enumerate(plans):
        s = getattr(p, "start", None)
        if s is not None:
            out[k] = (s if s.tzinfo is not None else s.replace(tzinfo=timezone.utc)).timestamp()
    return out
