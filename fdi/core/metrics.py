"""Flock metrics (docs/design.md §4.12): cohesion, spacing, separation."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def velocity_spread(v: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Largest distance of a robot's velocity from the mean velocity (m/s), over ``mask``."""
    v = np.asarray(v, dtype=float)
    if mask is not None:
        v = v[mask]
    if v.shape[0] == 0:
        return 0.0
    return float(np.linalg.norm(v - v.mean(axis=0), axis=1).max())


def nearest_neighbour_distances(p: np.ndarray) -> np.ndarray:
    """Each robot's distance to its nearest other robot (inf for a lone robot)."""
    p = np.asarray(p, dtype=float)
    if p.shape[0] < 2:
        return np.full(p.shape[0], np.inf)
    dist, _ = cKDTree(p).query(p, k=2)
    return dist[:, 1]


def min_pair_distance(p: np.ndarray) -> float:
    """The smallest distance between any two robots."""
    return float(nearest_neighbour_distances(p).min()) if len(p) > 1 else float("inf")


def min_distance_between(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance from a robot of set ``a`` to a robot of set ``b`` (index arrays)."""
    a = np.asarray(a, dtype=np.intp)
    b = np.asarray(b, dtype=np.intp)
    if a.size == 0 or b.size == 0:
        return float("inf")
    dist, _ = cKDTree(p[b]).query(p[a], k=1)
    return float(np.min(dist))
