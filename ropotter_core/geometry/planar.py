"""Rotations about the wheel axis (z) and signed angles in the wheel plane."""

from __future__ import annotations

import numpy as np


def rot_z(theta: float) -> np.ndarray:
    """3x3 rotation by ``theta`` radians about +z (counter-clockwise seen from above)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotate_z(points: np.ndarray, theta: float) -> np.ndarray:
    """Rotate (N, 3) points by ``theta`` about the z axis through the origin."""
    return np.asarray(points) @ rot_z(theta).T


def signed_angle(ref: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """Signed angle (rad, in (-pi, pi]) that turns 2D ``ref`` onto ``vec``: atan2(cross, dot).

    Unlike arccos of the dot product this keeps the direction of rotation; neither vector needs to
    be unit length. Broadcasts over leading axes.
    """
    r = np.asarray(ref, dtype=float)
    v = np.asarray(vec, dtype=float)
    cross = r[..., 0] * v[..., 1] - r[..., 1] * v[..., 0]
    dot = r[..., 0] * v[..., 0] + r[..., 1] * v[..., 1]
    return np.arctan2(cross, dot)


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi
