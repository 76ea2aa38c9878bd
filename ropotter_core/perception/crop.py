"""Which back-projected points are clay: crop the wheel, the markers, the background and the finger.

Kept: points above the wheel surface by more than ``wheel_clearance`` (depth noise on the wheel must
not pass for clay), inside a cylinder of ``radius`` about the wheel axis and below ``max_height``
(the background: table, cell walls, the arm's links), not marker-coloured, and outside the finger
grown by ``finger_margin`` at the frame's finger pose (Algorithm 1, line 8: the finger is a capsule,
so its convex hull is itself and the test is exact). The margin covers depth noise on the finger's
surface and the finger's motion within a frame's exposure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ropotter_core.types import FingerGeometry, Pose


@dataclass(frozen=True)
class CropConfig:
    wheel_clearance: float = 0.003  # m above the wheel surface z = 0
    radius: float = 0.12  # m, keep-cylinder about the axis (inside the marker ring)
    max_height: float = 0.25  # m
    finger_margin: float = 0.004  # m added to the finger's radius

    def __post_init__(self) -> None:
        for name in ("radius", "max_height"):
            if not getattr(self, name) > 0:
                raise ValueError(f"crop {name} must be positive, got {getattr(self, name)}")
        for name in ("wheel_clearance", "finger_margin"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"crop {name} must be >= 0, got {getattr(self, name)}")
        if self.max_height <= self.wheel_clearance:
            raise ValueError("crop max_height must be above wheel_clearance")


_SEGMENTS: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def _finger_segment(finger: FingerGeometry, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """``finger.segment(pose)``, remembered for the last few poses: both cameras of a tick, and the
    merge, ask for the same pose, and SciPy's rotation costs more than the whole crop."""
    key = (finger, pose.position.tobytes(), pose.quat_wxyz.tobytes())
    hit = _SEGMENTS.get(key)
    if hit is None:
        if len(_SEGMENTS) >= 8:
            _SEGMENTS.clear()  # atomic, so callers in other threads stay safe
        hit = _SEGMENTS[key] = finger.segment(pose)
    return hit


def clay_mask(
    points: np.ndarray,
    cfg: CropConfig,
    finger: FingerGeometry | None = None,
    finger_pose: Pose | None = None,
    exclude: np.ndarray | None = None,
) -> np.ndarray:
    """Boolean mask of the (N, 3) points in W that are clay. ``exclude`` marks points already known
    not to be (the markers; the pipeline drops marker-coloured points before)."""
    return clay_mask_xyz(points[:, 0], points[:, 1], points[:, 2], cfg, finger, finger_pose, exclude)


def clay_mask_xyz(
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    cfg: CropConfig,
    finger: FingerGeometry | None = None,
    finger_pose: Pose | None = None,
    exclude: np.ndarray | None = None,
) -> np.ndarray:
    """``clay_mask`` on the coordinates as three (N,) arrays (what the pipeline holds before it
    builds the cloud): the same comparisons per coordinate, without an (N, 3) array's row-wise
    reductions."""
    keep = (z > cfg.wheel_clearance) & (z < cfg.max_height)
    keep &= x**2 + y**2 < cfg.radius**2
    if exclude is not None:
        keep &= ~exclude
    if finger is not None and finger_pose is not None and keep.any():
        drop_finger(keep, x, y, z, cfg, finger, finger_pose)
    return keep


def drop_finger(
    keep: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray, cfg: CropConfig, finger: FingerGeometry,
    finger_pose: Pose,
) -> None:
    """Clear ``keep`` (in place) where the kept points lie inside the finger grown by the margin: the
    last test of ``clay_mask_xyz``, exposed so replay can run it in another process than the rest
    (on the points that passed the others it decides each point exactly as there)."""
    # exact capsule test only for the points inside the capsule's bounding box
    a, b = _finger_segment(finger, finger_pose)
    grow = finger.radius + cfg.finger_margin
    lo, hi = np.minimum(a, b) - grow, np.maximum(a, b) + grow
    box = keep & (x >= lo[0]) & (x <= hi[0])
    box &= (y >= lo[1]) & (y <= hi[1])
    box &= (z >= lo[2]) & (z <= hi[2])
    idx = np.flatnonzero(box)
    if len(idx):  # FingerGeometry.contains, reusing the segment computed above
        px, py, pz = x[idx], y[idx], z[idx]
        p = np.empty((len(idx), 3))
        p[:, 0], p[:, 1], p[:, 2] = px, py, pz
        ab = b - a
        s = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
        # |p - (a + s ab)| per coordinate: the same sums in the same order as np.linalg.norm
        dx, dy, dz = px - (a[0] + s * ab[0]), py - (a[1] + s * ab[1]), pz - (a[2] + s * ab[2])
        inside = np.sqrt((dx**2 + dy**2) + dz**2) < grow
        keep[idx[inside]] = False


def inside_revolved_finger(
    points: np.ndarray, finger: FingerGeometry, finger_pose: Pose, margin: float = 0.0, n_samples: int = 64
) -> np.ndarray:
    """Mask of (N, 3) points (any orientation about the axis) inside the finger revolved about z.

    A turning clay sees the finger sweep a solid of revolution: everything within ``radius`` of the
    circle each axis point traces. In the (r, z) half-plane that is the union of discs of that radius
    about the axis points' (r, z), sampled at ``n_samples`` points along the axis (for a 7.5 mm finger
    100 mm long, the union's boundary is exact to 0.1 mm). Clay cannot be there once the finger has
    passed, so merged points inside are stale views from before the finger carved them.
    """
    a, b = _finger_segment(finger, finger_pose)
    s = np.linspace(0.0, 1.0, n_samples)[:, None]
    axis = a + s * (b - a)
    centres = np.column_stack([np.hypot(axis[:, 0], axis[:, 1]), axis[:, 2]])
    p = np.asarray(points)
    r, z = np.hypot(p[:, 0], p[:, 1]), p[:, 2]
    grow = finger.radius + margin
    lo, hi = centres.min(axis=0) - grow, centres.max(axis=0) + grow
    cand = np.flatnonzero((r >= lo[0]) & (r <= hi[0]) & (z >= lo[1]) & (z <= hi[1]))
    out = np.zeros(len(points), dtype=bool)
    if len(cand) > 64:  # only points a k-d tree finds near a disc (a hair beyond it: exact after)
        from scipy.spatial import cKDTree

        rz = np.empty((len(cand), 2))
        rz[:, 0], rz[:, 1] = r[cand], z[cand]
        dist, _ = cKDTree(centres).query(rz, distance_upper_bound=grow * (1 + 1e-6) + 1e-12)
        cand = cand[np.isfinite(dist)]
    if len(cand):  # squared distance to the nearest disc centre: dr^2 + dz^2, as a sum over (r, z)
        dr = r[cand, None] - centres[None, :, 0]
        dz = z[cand, None] - centres[None, :, 1]
        d2 = (dr * dr + dz * dz).min(axis=1)
        out[cand] = d2 < grow**2
    return out
