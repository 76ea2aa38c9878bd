"""Which pixels of a static camera can hold clay: raw-depth windows per pixel, cached per camera.

The cameras do not move relative to the wheel during an episode, so whether a pixel's ray can reach
the clay's keep-cylinder (radius ``radius``, heights ``z_lo`` to ``z_hi``, from ``crop``) and at
which raw depths is known before any frame arrives. A ray meets that convex region on one segment,
so each candidate pixel gets one window of raw uint16 depths ``[lo, lo + span]``; a frame then costs
a gather and a wrap-around subtraction on the candidate pixels' raw depths, and the float arithmetic
(heights, x and y) runs only on the few thousand returns inside a window instead of all 76,800.

Exactness: the windows are a superset. They are computed in float64 for the region grown by
``GROW`` (1 mm) and widened by 2 raw units, far beyond the float32 rounding of the height
(~1e-7 m) and of the depth (~1e-7 relative), and the pipeline's own tests (the float32 height
window here, the crop's float64 height, radius and finger tests after) still decide every point. A
pixel outside its window is one those tests would drop, so the cropped clay is bit-identical to
testing every pixel (tested, and replayed bit-for-bit on a recorded session).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ropotter_core.perception.backproject import pixel_rays
from ropotter_core.types import CameraFrame

GROW = 1e-3  # m added to the cylinder's radius and to both ends of its height range
MARGIN_RAW = 2  # raw depth units added to both ends of each pixel's window
_RAW_MAX = 65535


@dataclass(frozen=True)
class ClayWindows:
    """Per pixel of one camera (flat index), the raw depths that can be clay: ``k`` can be only when
    ``uint16(k - lo) <= span`` (the subtraction wraps, so one comparison tests both ends; ``lo >= 1``,
    so a missing return never passes). Pixels whose ray misses the region get the window [65535,
    65535] (a saturated return, which the exact tests then drop); ``n_candidates`` counts the others.
    """

    lo: np.ndarray
    span: np.ndarray
    n_candidates: int

    def select(self, raw: np.ndarray) -> np.ndarray:
        """Ascending flat indices of the pixels whose (H * W,) uint16 ``raw`` depth is in its window."""
        return np.flatnonzero((raw - self.lo) <= self.span)


def _segment_in_cylinder(
    rays: np.ndarray, o: np.ndarray, radius: float, z_lo: float, z_hi: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per ray, the depth interval [d0, d1] (m along the camera's z) inside the grown region; empty
    intervals have d0 > d1. Rays parallel to the wheel plane or to the axis are handled exactly."""
    rx, ry, rz = rays
    n = rays.shape[1]
    inf = np.full(n, np.inf)
    lo, hi = -inf, inf.copy()
    # slab z_lo < oz + rz d < z_hi
    flat = np.abs(rz) < 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (z_lo - GROW - o[2]) / rz
        b = (z_hi + GROW - o[2]) / rz
    s0, s1 = np.minimum(a, b), np.maximum(a, b)
    inside_slab = (z_lo - GROW < o[2]) & (o[2] < z_hi + GROW)
    lo = np.where(flat, -np.inf if inside_slab else np.inf, s0)
    hi = np.where(flat, np.inf if inside_slab else -np.inf, s1)
    # cylinder (ox + rx d)^2 + (oy + ry d)^2 < R^2
    R = radius + GROW
    qa = rx * rx + ry * ry
    qb = 2.0 * (o[0] * rx + o[1] * ry)
    qc = o[0] ** 2 + o[1] ** 2 - R * R
    axial = qa < 1e-18
    disc = qb * qb - 4.0 * qa * qc
    with np.errstate(divide="ignore", invalid="ignore"):
        root = np.sqrt(np.maximum(disc, 0.0))
        c0 = (-qb - root) / (2.0 * qa)
        c1 = (-qb + root) / (2.0 * qa)
    miss = (disc < 0) & ~axial
    c0 = np.where(axial, -np.inf if qc < 0 else np.inf, np.where(miss, np.inf, c0))
    c1 = np.where(axial, np.inf if qc < 0 else -np.inf, np.where(miss, -np.inf, c1))
    return np.maximum(lo, c0), np.minimum(hi, c1)


def clay_windows(
    rays: np.ndarray, origin: np.ndarray, depth_scale: float, radius: float, z_lo: float, z_hi: float
) -> ClayWindows:
    """The clay windows of a camera with (3, N) float64 ``rays`` (point at unit depth minus the
    camera centre ``origin``, in W) whose raw depths scale by ``depth_scale`` (m per unit)."""
    rays = np.asarray(rays, dtype=np.float64)
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    n = rays.shape[1]
    if not (np.isfinite(depth_scale) and depth_scale > 0):  # no geometry to exploit: every return
        return ClayWindows(np.ones(n, np.uint16), np.full(n, _RAW_MAX - 1, np.uint16), n)
    d0, d1 = _segment_in_cylinder(rays, o, radius, z_lo, z_hi)
    with np.errstate(invalid="ignore", over="ignore"):
        k0 = np.floor(d0 / depth_scale) - MARGIN_RAW
        k1 = np.ceil(d1 / depth_scale) + MARGIN_RAW
    k0 = np.clip(np.nan_to_num(k0, nan=1.0, posinf=_RAW_MAX + 1, neginf=1.0), 1, _RAW_MAX + 1)
    k1 = np.clip(np.nan_to_num(k1, nan=_RAW_MAX, posinf=_RAW_MAX, neginf=0.0), 0, _RAW_MAX)
    hit = k0 <= k1
    lo = np.where(hit, k0, _RAW_MAX).astype(np.uint16)
    span = np.where(hit, k1 - k0, 0).astype(np.uint16)
    return ClayWindows(lo, span, int(np.count_nonzero(hit)))


def pair_view(color: np.ndarray, offset: int) -> np.ndarray:
    """(N,) little-endian uint16 of channels ``offset`` and ``offset + 1`` of each pixel of a
    C-contiguous (H, W, 3) uint8 image, without a copy (reads stay inside the image)."""
    if offset not in (0, 1):
        raise ValueError(f"channel pair offset must be 0 or 1, got {offset}")
    n = color.size // 3
    return np.ndarray((n,), dtype="<u2", buffer=color, offset=offset, strides=(3,))


@dataclass(frozen=True)
class CameraPixels:
    """What every frame of a static camera shares: rays in W, origin, the float32 height terms of the
    dense path, the clay windows and the colour pair of the marker pre-test. Read-only arrays."""

    key: bytes
    rays: np.ndarray  # (3, H*W) float64
    rz32: np.ndarray  # (H*W,) float32
    origin: np.ndarray  # (3,) float64
    oz32: np.float32
    scale32: np.float32
    clay: ClayWindows
    pair: int  # byte offset of the colour pair (MarkerColorTable.maybe)


_CAMERAS: dict[bytes, CameraPixels] = {}  # process-wide: replays open a fresh Perception per episode


def camera_key(frame: CameraFrame, extra: bytes = b"") -> bytes:
    """Bytes that change whenever the calibration, image size or depth scale does."""
    K = frame.intrinsics
    h, w = frame.depth.shape
    T = np.asarray(frame.T_W_C, dtype=np.float64)
    return T.tobytes() + np.array([K.fx, K.fy, K.cx, K.cy, h, w, frame.depth_scale]).tobytes() + extra


def camera_pixels(frame: CameraFrame, key: bytes, radius: float, z_lo: float, z_hi: float, pair) -> CameraPixels:
    """The camera's ``CameraPixels`` for ``key`` (from ``camera_key`` with the crop's bounds in it),
    built on first use; ``pair(color)`` picks the colour pair from this first frame."""
    hit = _CAMERAS.get(key)
    if hit is not None:
        return hit
    T = np.asarray(frame.T_W_C, dtype=np.float64)
    h, w = frame.depth.shape
    rays = pixel_rays(frame.intrinsics, T, h, w)
    clay = clay_windows(rays, T[:3, 3], float(frame.depth_scale), radius, z_lo, z_hi)
    rz32 = rays[2].astype(np.float32)
    for a in (rays, rz32, clay.lo, clay.span):
        a.setflags(write=False)
    cam = CameraPixels(key, rays, rz32, T[:3, 3].copy(), np.float32(frame.T_W_C[2][3]),
                       np.float32(frame.depth_scale), clay, int(pair(frame.color)))
    if len(_CAMERAS) >= 8:  # ~2.4 MB each at 320 x 240
        _CAMERAS.clear()  # atomic: other threads see either the old entries or none
    _CAMERAS[key] = cam
    return cam
