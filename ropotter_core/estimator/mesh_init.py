"""The initial cross-section mesh M0 (Algorithm 1, lines 1-4): hull, interior augmentation, Delaunay.

AugmentInteriorPoints, as we do it: the hull's boundary is resampled at the mesh spacing h (every hull
edge split into equal pieces no longer than h), and the interior is filled with a hexagonal lattice of
spacing h whose points lie at least ``0.6 h`` inside the hull. That margin keeps every angle opposite a
boundary edge acute (a point nearer than h/2 to a boundary edge's midpoint would see it at more than
90 degrees), so all cotangent weights of M0 are non-negative and the ARAP energy is bounded below.

The cameras never see the clay's underside, so the hull of the first cross-section stops a little
above the wheel. Clay sits on the wheel (z = ``wheel_z``): the hull is closed down to the wheel by
adding the projections of its lowest points onto the wheel plane, and the vertices on that plane are
the "bottom row attached to the pottery wheel" that ARAP keeps fixed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, Delaunay, QhullError

from ropotter_core.estimator.arap import triangle_areas


@dataclass(frozen=True)
class CrossSectionMesh:
    """A triangle mesh over the clay's (x, z) cross-section, metres; faces counter-clockwise.

    ``bottom`` indexes the wheel-attached vertices, ``boundary`` the boundary loop in order.
    """

    vertices: np.ndarray
    faces: np.ndarray
    bottom: np.ndarray
    boundary: np.ndarray
    spacing: float


def validate_cross_section(points: np.ndarray, min_points: int = 8, name: str = "cross-section") -> np.ndarray:
    """(N,2) finite points with at least ``min_points`` rows, or a ValueError saying what is wrong."""
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"{name} points must have shape (N, 2), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} points contain NaN or infinite values")
    if p.shape[0] < min_points:
        raise ValueError(f"{name} has {p.shape[0]} points; at least {min_points} are needed to build a mesh")
    return p


def boundary_loop(faces: np.ndarray) -> np.ndarray:
    """Vertex indices of the (single, outer) boundary loop of a disc-like triangle mesh, in order."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(e, axis=1)
    uniq, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    directed = e[cnt[inv.ravel()] == 1]  # CCW faces: boundary edges run counter-clockwise
    nxt = dict(zip(directed[:, 0].tolist(), directed[:, 1].tolist(), strict=True))
    if not nxt:
        raise ValueError("mesh has no boundary")
    start = int(directed[:, 0].min())
    loop = [start]
    v = nxt[start]
    while v != start:
        loop.append(v)
        v = nxt.get(v)
        if v is None or len(loop) > len(nxt):
            raise ValueError("mesh boundary is not a single closed loop")
    return np.asarray(loop, dtype=np.int64)


def _hull(points: np.ndarray, what: str) -> ConvexHull:
    try:
        return ConvexHull(points)
    except QhullError as e:
        raise ValueError(f"{what} has a degenerate convex hull (points collinear or coincident)") from e


def _simplify(corners: np.ndarray, min_edge: float) -> np.ndarray:
    """Drop the flattest corners of a convex polygon until no edge is shorter than ``min_edge``.

    A noisy hull has clusters of nearly collinear corners; resampling each tiny edge would put
    vertices a fraction of a millimetre apart and make slivers.
    """
    c = corners.copy()
    while len(c) > 3:
        nxt = np.roll(c, -1, axis=0)
        short = np.flatnonzero(np.linalg.norm(nxt - c, axis=1) < min_edge)
        if short.size == 0:
            break
        prv = np.roll(c, 1, axis=0)
        d1, d2 = c - prv, nxt - c
        turn = np.abs(np.arctan2(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0], (d1 * d2).sum(1)))
        k = short[0]
        drop = k if turn[k] <= turn[(k + 1) % len(c)] else (k + 1) % len(c)
        c = np.delete(c, drop, axis=0)
    return c


def build_initial_mesh(
    cross_section: np.ndarray,
    spacing: float = 0.0025,
    wheel_z: float = 0.0,
    bottom_band: float = 0.006,
    min_points: int = 8,
) -> CrossSectionMesh:
    """M0 from the first cross-section (N,2): convex hull, augmentation (module doc), Delaunay."""
    if not np.isfinite(spacing) or spacing <= 0:
        raise ValueError(f"spacing must be positive, got {spacing}")
    p = validate_cross_section(cross_section, min_points)
    hull = _hull(p, "cross-section")
    hv = p[hull.vertices]
    width, height = np.ptp(hv, axis=0)
    if min(width, height) < 2 * spacing or hull.volume < 4 * spacing**2:
        raise ValueError(
            f"cross-section hull is degenerate: {width * 1e3:.1f} x {height * 1e3:.1f} mm, "
            f"needs at least {2 * spacing * 1e3:.1f} mm each way"
        )
    if hv[:, 1].min() < wheel_z - spacing:
        raise ValueError(f"cross-section reaches {(wheel_z - hv[:, 1].min()) * 1e3:.1f} mm below the wheel")
    # close the hull down onto the wheel plane
    low = hv[hv[:, 1] <= hv[:, 1].min() + bottom_band]
    proj = np.column_stack([low[:, 0], np.full(len(low), wheel_z)])
    hull = _hull(np.vstack([hv, proj]), "cross-section")
    corners = _simplify(hull.points[hull.vertices], 0.5 * spacing)  # counter-clockwise

    ring = []
    for a, b in zip(corners, np.roll(corners, -1, axis=0), strict=True):
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing - 1e-9)))
        s = np.arange(k)[:, None] / k
        ring.append(a + s * (b - a))
    ring = np.vstack(ring)

    lo, hi = corners.min(0), corners.max(0)
    dz = spacing * np.sqrt(3) / 2
    rows = np.arange(lo[1], hi[1] + dz, dz)
    xs = np.arange(lo[0] - spacing, hi[0] + spacing, spacing)
    lattice = np.vstack([np.column_stack([xs + (0.5 * spacing if r % 2 else 0.0), np.full(len(xs), z)])
                         for r, z in enumerate(rows)])
    eq = hull.equations  # unit outward normals: n . x + d <= 0 inside
    depth = -(lattice @ eq[:, :2].T + eq[:, 2]).max(axis=1)  # distance inside the hull
    interior = lattice[depth >= 0.6 * spacing]

    verts = np.vstack([ring, interior])
    tri = Delaunay(verts)
    faces = tri.simplices.astype(np.int64)
    area = triangle_areas(verts, faces)
    faces = np.where((area < 0)[:, None], faces[:, [0, 2, 1]], faces)
    faces = faces[np.abs(area) > 1e-6 * spacing**2]
    used = np.unique(faces)
    remap = np.full(len(verts), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    verts, faces = verts[used], remap[faces]
    bottom = np.flatnonzero(verts[:, 1] <= wheel_z + 1e-9)
    if bottom.size < 2:
        raise ValueError("mesh has no wheel-attached bottom row")
    return CrossSectionMesh(verts, faces, bottom, boundary_loop(faces), float(spacing))
