"""Depth image -> points in the wheel frame, with the per-pixel rays cached per camera.

``CameraFrame.to_points`` recomputes the pixel grid and its rotation into W on every call; a camera's
intrinsics and extrinsics do not change between frames, so we keep each pixel's ray in W (the point at
unit depth, minus the camera centre) and a frame costs one gather and one multiply-add. The result is
the same as ``to_points`` (tested).
"""

from __future__ import annotations

import numpy as np

from ropotter_core.types import CameraFrame


def pixel_rays(K, T: np.ndarray, h: int, w: int) -> np.ndarray:
    """(3, H*W) float64 rays in W of every pixel (the point at unit depth minus the camera centre),
    one contiguous row per axis."""
    v, u = np.mgrid[0:h, 0:w]
    pc = np.stack([(u.ravel() - K.cx) / K.fx, (v.ravel() - K.cy) / K.fy, np.ones(h * w)], axis=0)
    return np.ascontiguousarray(np.asarray(T, dtype=np.float64)[:3, :3] @ pc)


class RayCache:
    """Per-camera pixel rays in W; a camera whose intrinsics or extrinsics change gets new rays."""

    def __init__(self, max_cameras: int = 8) -> None:
        self._rays: dict[str, tuple[bytes, np.ndarray]] = {}
        self._rz32: dict[str, np.ndarray] = {}
        self.max_cameras = max_cameras

    def rays(self, frame: CameraFrame) -> np.ndarray:
        K = frame.intrinsics
        T = np.asarray(frame.T_W_C, dtype=np.float64)
        h, w = frame.depth.shape
        key = T.tobytes() + np.array([K.fx, K.fy, K.cx, K.cy, h, w], dtype=np.float64).tobytes()
        hit = self._rays.get(frame.camera_id)
        if hit is not None and hit[0] == key:
            return hit[1]
        rays = pixel_rays(K, T, h, w)
        if len(self._rays) >= self.max_cameras and frame.camera_id not in self._rays:
            self._rays.pop(next(iter(self._rays)))
        self._rays[frame.camera_id] = (key, rays)
        self._rz32[frame.camera_id] = rays[2].astype(np.float32)
        return rays

    def points(
        self, frame: CameraFrame, z_range: tuple[float, float] | None = None
    ) -> tuple[np.ndarray, np.ndarray, int]:
        """(N, 3) points in W of the pixels with a depth return, their (N, 3) uint8 colours and the
        number of returns. With ``z_range`` only points with z_lo < z < z_hi (heights in W) are made:
        the height is computed first, for every return, and x, y only for the points kept."""
        depth = np.asarray(frame.depth)
        if depth.ndim != 2:
            raise ValueError(f"frame depth must be (H, W), got shape {depth.shape}")
        color = np.asarray(frame.color)
        if color.shape[:2] != depth.shape or color.ndim != 3 or color.shape[2] != 3:
            raise ValueError(f"frame color must be (H, W, 3) matching depth {depth.shape}, got {color.shape}")
        if np.shape(frame.T_W_C) != (4, 4):
            raise ValueError(f"frame T_W_C must be 4x4, got shape {np.shape(frame.T_W_C)}")
        flat = depth.ravel()
        idx = np.flatnonzero(flat)
        n_valid = len(idx)
        d = flat[idx].astype(np.float64) * float(frame.depth_scale)
        rays = self.rays(frame)
        o = np.asarray(frame.T_W_C, dtype=np.float64)[:3, 3]
        zw = rays[2, idx] * d + o[2]
        if z_range is not None:
            keep = (zw > z_range[0]) & (zw < z_range[1])
            if not keep.all():
                idx, d, zw = idx[keep], d[keep], zw[keep]
        pts = np.empty((len(idx), 3))
        pts[:, 0] = rays[0, idx] * d + o[0]
        pts[:, 1] = rays[1, idx] * d + o[1]
        pts[:, 2] = zw
        return pts, color.reshape(-1, 3)[idx], n_valid

    def heights(self, frame: CameraFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel indices with a return, their depth along the ray (m) and their height z in W (m)."""
        depth = np.asarray(frame.depth)
        flat = depth.ravel()
        idx = np.flatnonzero(flat)
        d = flat[idx] * float(frame.depth_scale)
        rays = self.rays(frame)
        zw = rays[2, idx] * d + float(frame.T_W_C[2][3])
        return idx, d, zw

    def image_heights(self, frame: CameraFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Whole-image float32 depth (m) and height in W (m), and the mask of pixels with a return.

        Contiguous float32 arithmetic over every pixel is cheaper than gathering the returns first;
        the caller selects its pixels with one ``flatnonzero`` per selection (0.01 mm resolution
        at these distances, far below the depth noise).
        """
        self.rays(frame)
        flat = np.asarray(frame.depth).ravel()
        d = flat.astype(np.float32)
        d *= np.float32(frame.depth_scale)
        zw = self._rz32[frame.camera_id] * d
        zw += np.float32(frame.T_W_C[2][3])
        return d, zw, flat != 0

    def xyz(self, frame: CameraFrame, idx: np.ndarray, d: np.ndarray, zw: np.ndarray) -> np.ndarray:
        """(N, 3) points in W of pixels ``idx`` at depths ``d`` with heights ``zw`` (from ``heights``)."""
        rays = self.rays(frame)
        o = np.asarray(frame.T_W_C, dtype=np.float64)[:3, 3]
        pts = np.empty((len(idx), 3))
        pts[:, 0] = rays[0, idx] * d + o[0]
        pts[:, 1] = rays[1, idx] * d + o[1]
        pts[:, 2] = zw
        return pts
