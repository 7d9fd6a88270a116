"""Monitoring (paper section 3.1.1): loss-of-separation detection between 4D plans.

Pure numeric core: arrays in, arrays out. A conflict is a pair of waypoints of different plans
with |t_i - t_j| < tau and |p_i - p_j| < safety_distance (both strict).
"""

from __future__ import annotations

import numpy as np


def detect_exhaustive(
    points: np.ndarray, owner: np.ndarray, safety_distance: float, tau: float, chunk: int = 2048
) -> np.ndarray:
    """All conflicting waypoint pairs by comparing every pair: the baseline and the test oracle.

    ``points`` (N, 4) x, y, z (m), t (s); ``owner`` (N,) plan index. Returns (K, 2) int64 global row
    indices with i < j, sorted lexicographically. Memory is bounded by ``chunk`` x N.
    """
    points = np.asarray(points, dtype=np.float64)
    owner = np.asarray(owner)
    n = points.shape[0]
    out = []
    d2max = safety_distance * safety_distance
    for s in range(0, n, chunk):
        a = points[s : s + chunk]
        dt = np.abs(a[:, None, 3] - points[None, :, 3])
        d2 = ((a[:, None, :3] - points[None, :, :3]) ** 2).sum(axis=2)
        hit = (dt < tau) & (d2 < d2max) & (owner[s : s + chunk, None] != owner[None, :])
        hit &= (np.arange(s, s + a.shape[0])[:, None] < np.arange(n)[None, :])
        i, j = np.nonzero(hit)
        out.append(np.stack([i + s, j], axis=1))
    pairs = np.concatenate(out, axis=0) if out else np.empty((0, 2), dtype=np.int64)
    return pairs.astype(np.int64, copy=False)
