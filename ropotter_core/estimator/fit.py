"""MoveVerticesToFit (Algorithm 1, line 10): pull the mesh's surface onto what the cameras see.

Which vertices move: only boundary vertices (the cameras see the surface, never the inside), never
the wheel-attached row. A boundary vertex moves onto its nearest observed cross-section point when
that point is at most ``max_dist`` away and the vertex is also the nearest such candidate of that
point (mutual nearest neighbours): each observed point takes at most one vertex, so vertices never
collapse onto one point, and a vertex farther than ``max_dist`` from every observation (an occluded
part, or a stale one the finger has not reached) is left to ARAP. Moved vertices become ARAP
constraints.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def move_vertices_to_fit(
    vertices: np.ndarray, candidates: np.ndarray, observed: np.ndarray, max_dist: float = 0.004
) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the moved vertices and their targets (k,2), from ``candidates`` (vertex indices)."""
    if max_dist <= 0 or not np.isfinite(max_dist):
        raise ValueError(f"max_dist must be positive, got {max_dist}")
    obs = np.asarray(observed, dtype=float)
    cand = np.asarray(candidates, dtype=np.int64)
    if obs.shape[0] == 0 or cand.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 2))
    d, nn = cKDTree(obs).query(vertices[cand], distance_upper_bound=max_dist)
    ok = np.isfinite(d)
    cand, d, nn = cand[ok], d[ok], nn[ok]
    if cand.size == 0:
        return cand, np.zeros((0, 2))
    # keep, for every observed point, only its nearest candidate vertex
    order = np.lexsort((d, nn))
    first = np.ones(order.size, dtype=bool)
    first[1:] = nn[order][1:] != nn[order][:-1]
    keep = order[first]
    return cand[keep], obs[nn[keep]]
