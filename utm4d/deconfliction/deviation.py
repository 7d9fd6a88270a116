"""How far a resolution moved the plans: mean deviation (m) and added delay (s)."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..plans import Traffic


def _interpolate(points: np.ndarray, offsets: np.ndarray, plan: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Positions (m) of plans ``plan`` at ``times`` (s), linear, clamped to each plan's time span."""
    n_plans = offsets.shape[0] - 1
    owner = np.repeat(np.arange(n_plans), np.diff(offsets))
    t = points[:, 3]
    lo, hi = offsets[plan], offsets[plan + 1] - 1
    tq = np.clip(times, t[lo], t[hi])
    base = min(float(t.min()), float(tq.min()))
    span = max(float(t.max()), float(tq.max())) - base + 1.0
    key = owner * span + (t - base)
    idx = np.searchsorted(key, plan * span + (tq - base), side="right") - 1
    idx = np.clip(idx, lo, hi - 1)
    # one correction step each way against rounding in the combined key
    idx = np.where((idx < hi - 1) & (t[np.minimum(idx + 1, hi)] <= tq), idx + 1, idx)
    idx = np.where((idx > lo) & (t[idx] > tq), idx - 1, idx)
    t0, t1 = t[idx], t[idx + 1]
    f = np.clip((tq - t0) / (t1 - t0), 0.0, 1.0)
    return points[idx, :3] + f[:, None] * (points[idx + 1, :3] - points[idx, :3])


def mean_deviation(original: Traffic, revised_points: Any, revised_offsets: np.ndarray | None = None) -> float:
    """Mean over all original waypoints of the 3D distance (m) to the revised plan at the same time.

    ``revised_points`` is an (N', 4) array (rows grouped per plan like ``revised_offsets``, default
    the original's), or a :class:`Resolution` / :class:`Traffic` carrying its own offsets. Revised
    plans are linearly interpolated at the original arrival times (the time shift changes times).
    """
    if hasattr(revised_points, "points"):
        revised_offsets = getattr(revised_points, "offsets", None)
        revised_points = revised_points.points
    pts = np.asarray(revised_points, dtype=float)
    offsets = original.offsets if revised_offsets is None else np.asarray(revised_offsets)
    orig = original.points
    if orig.shape[0] == 0:
        return 0.0
    if pts.shape == orig.shape and np.array_equal(offsets, original.offsets) and np.array_equal(pts[:, 3], orig[:, 3]):
        pos = pts[:, :3]
    else:
        pos = _interpolate(pts, offsets, original.owner, orig[:, 3])
    return float(np.linalg.norm(pos - orig[:, :3], axis=1).mean())
