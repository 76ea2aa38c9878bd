"""Depth image -> points in the wheel frame, with the per-pixel rays cached per camera.

``CameraFrame.to_points`` recomputes the pixel grid and its rotation into W on every call; a camera's
intrinsics and extrinsics do not change between frames, so we keep each pixel's ray in W (the point at
unit depth, minus the camera centre) and a frame costs one gather and one multiply-add. The result is
the same as ``to_points`` (tested).
"""

from __future__ import annotations

import numpy as np

from ropotter_core.types import CameraFrame


class RayCache:
    """Per-camera pixel rays in W; a camera whose intrinsics or extrinsics change gets new rays."""

    def __init__(self, max_cameras: int = 8) -> None:
        self._rays: dict[str, tuple[bytes, np.ndarray]] = {}
        self.max_cameras = max_cameras

    def rays(self, frame: CameraFrame) -> np.ndarray:
        K = frame.intrinsics
        T = np.asarray(frame.T_W_C, dtype=np.float64)
        h, w = frame.depth.shape
        key = T.tobytes() + np.array([K.fx, K.fy, K.cx, K.cy, h, w], dtype=np.float64).tobytes()
        hit = self._rays.get(frame.camera_id)
        if hit is not None and hit[0] == key:
            return hit[1]
        v, u = np.mgrid[0:h, 0:w]
        pc = np.stack([(u.ravel() - K.cx) / K.fx, (v.ravel() - K.cy) / K.fy, np.ones(h * w)], axis=1)
        rays = pc @ T[:3, :3].T
        if len(self._rays) >= self.max_cameras and frame.camera_id not in self._rays:
            self._rays.pop(next(iter(self._rays)))
        self._rays[frame.camera_id] = (key, rays)
        return rays

    def points(self, frame: CameraFrame) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) points in W of the pixels with a depth return, and their (N, 3) uint8 colours."""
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
        z = flat[idx].astype(np.float64) * float(frame.depth_scale)
        rays = self.rays(frame)
        T = np.asarray(frame.T_W_C, dtype=np.float64)
        pts = rays[idx] * z[:, None] + T[:3, 3]
        return pts, color.reshape(-1, 3)[idx]
