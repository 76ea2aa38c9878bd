"""MoveVerticesToFit (Algorithm 1, line 10): pull the mesh's surface onto what the cameras see.

Which vertices move, and how far: only boundary vertices (the cameras see the surface, never the
inside) and never the wheel-attached row.

* Surface fit: a boundary vertex whose nearest observed cross-section point lies within ``max_dist``
  is moved onto the observed surface there: held on the tangent line through that point (normal from
  the point's ``k`` nearest observed neighbours), free to slide along it, provided it lies over the
  observed surface (its offset along the tangent within 0.75x the local sample spacing + 0.5 mm;
  a vertex beyond the end of an observed run is not dragged onto the line's extension). Pinning each vertex to one
  observed point would freeze the surface's parametrisation: a wall that grows to twice its height
  would keep its vertices where they started and leave its new part bare; sliding lets ARAP spread the
  stretch along the wall.
* Growth: an observed point farther than ``cover_dist`` from every boundary vertex is surface the
  mesh has not reached (a rim that rose, a wall pushed out). It pulls its nearest boundary vertex, if
  within ``reach``, onto itself (a point constraint); when several points claim one vertex the nearest
  wins, so the vertex advances a step at a time.

Points with no vertex near them and no vertex within ``reach`` (an occluded part, or a stale one the
finger has not reached) are left to ARAP.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class FitConstraints:
    """Sliding constraints (vertex, unit normal, offset n . x) and point constraints (vertex, target)."""

    slide_idx: np.ndarray
    slide_normal: np.ndarray
    slide_offset: np.ndarray
    point_idx: np.ndarray
    point_pos: np.ndarray

    @property
    def n(self) -> int:
        return int(len(self.slide_idx) + len(self.point_idx))

    @classmethod
    def empty(cls) -> FitConstraints:
        z = np.zeros(0, dtype=np.int64)
        return cls(z, np.zeros((0, 2)), np.zeros(0), z.copy(), np.zeros((0, 2)))


def observed_normals(observed: np.ndarray, k: int = 6) -> np.ndarray:
    """Unit normals (N,2) of an observed section from the principal axis of each point's k neighbours."""
    k = min(k, len(observed))
    _, nn = cKDTree(observed).query(observed, k=k)
    nb = observed[nn.reshape(len(observed), k)]
    d = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", d, d)
    # smallest-eigenvalue eigenvector of a 2x2 symmetric matrix, in closed form
    a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
    theta = 0.5 * np.arctan2(2 * b, a - c)  # direction of the largest spread
    return np.column_stack([-np.sin(theta), np.cos(theta)])


def move_vertices_to_fit(
    vertices: np.ndarray,
    candidates: np.ndarray,
    observed: np.ndarray,
    max_dist: float = 0.004,
    cover_dist: float = 0.004,
    reach: float = 0.015,
) -> FitConstraints:
    """The fit's constraints for the ``candidates`` (boundary vertex indices) against ``observed`` (N,2)."""
    for name, v in (("max_dist", max_dist), ("cover_dist", cover_dist), ("reach", reach)):
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be positive, got {v}")
    obs = np.asarray(observed, dtype=float)
    cand = np.asarray(candidates, dtype=np.int64)
    if len(obs) < 2 or cand.size == 0:
        return FitConstraints.empty()
    vc = vertices[cand]
    # growth: uncovered observed points pull their nearest vertex onto themselves
    d_pv, nn_pv = cKDTree(vc).query(obs)
    far = np.flatnonzero((d_pv > cover_dist) & (d_pv <= reach))
    point_idx = np.zeros(0, dtype=np.int64)
    point_pos = np.zeros((0, 2))
    if far.size:
        order = far[np.lexsort((d_pv[far], nn_pv[far]))]
        first = np.ones(order.size, dtype=bool)
        first[1:] = nn_pv[order][1:] != nn_pv[order][:-1]
        win = order[first]
        point_idx, point_pos = cand[nn_pv[win]], obs[win]
    # surface: every other candidate near the observation slides on its tangent line
    tree = cKDTree(obs)
    d_vp, nn_vp = tree.query(vc, distance_upper_bound=max_dist)
    ok = np.isfinite(d_vp) & ~np.isin(cand, point_idx)
    nn_vp = np.where(ok, nn_vp, 0)
    normals = observed_normals(obs)
    n, p = normals[nn_vp], obs[nn_vp]
    # only over the observed surface, not beyond the end of an observed run: the vertex's offset
    # along the tangent must be within the local sample spacing
    gap = tree.query(obs, k=2)[0][:, 1]
    off = vc - p
    tangential = np.abs(off[:, 0] * n[:, 1] - off[:, 1] * n[:, 0])
    ok &= tangential <= 0.75 * gap[nn_vp] + 5e-4
    n, p = n[ok], p[ok]
    return FitConstraints(cand[ok], n, (n * p).sum(1), point_idx, point_pos)
