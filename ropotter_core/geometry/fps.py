"""Farthest point sampling (FPS): the 1,024-point observation and the fixed-size cross-section.

Two implementations with one contract: distinct indices into the input, the same for the same input.

- ``method="quick"`` (default): fpsample's bucket QuickFPS with KD-line windows (compiled). Why not
  exact FPS: every exact FPS pays one pass over all N points per sample; Open3D's
  ``farthest_point_down_sample`` does that in C++ (about 3 us per sample at 3k points here) and a numpy
  loop cannot beat it (about 7 us per sample, bound by per-call overhead). QuickFPS visits only the
  KD-tree buckets whose bound can still change, so it is 3-6x faster than Open3D on our clouds.
  Trade-off: its KD-line windows make the choice of each next point approximate, so the indices differ
  from exact FPS; the quantity FPS is for, the coverage radius (largest distance from an input point
  to its nearest sample), matched exact FPS within 1 % on bowl-shaped clouds of 3k-50k points
  (``tests/test_geometry.py`` checks it stays within 10 %).
- ``method="exact"``: vanilla FPS in numpy (float64 squared distances, ties to the lowest index), the
  reference the tests compare against and the fallback when fpsample is missing.
"""

from __future__ import annotations

import numpy as np

try:  # compiled QuickFPS; pinned in pyproject.toml
    import fpsample as _fpsample
except ImportError:  # pragma: no cover - exercised only on installs without fpsample
    _fpsample = None


def _validate(points: np.ndarray, k: int, start: int) -> np.ndarray:
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] < 1:
        raise ValueError(f"points must be (N, D), got shape {p.shape}")
    if p.shape[0] == 0:
        raise ValueError("points is empty: nothing to sample")
    if not np.all(np.isfinite(p)):
        raise ValueError("points contain NaN or infinite values")
    if int(k) != k or k < 1:
        raise ValueError(f"k must be a positive integer, got {k}")
    if not 0 <= start < p.shape[0]:
        raise ValueError(f"start index {start} is outside [0, {p.shape[0]})")
    return p


def exact_fps(points: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """Vanilla FPS: indices (min(k, N),) of the greedy farthest-point sequence from ``start``."""
    p = _validate(points, k, start).astype(np.float64)
    n = p.shape[0]
    k = min(int(k), n)
    p = p - p.mean(axis=0)
    cols = [np.ascontiguousarray(p[:, j]) for j in range(p.shape[1])]
    d = np.full(n, np.inf)
    tmp = np.empty(n)
    acc = np.empty(n)
    idx = np.empty(k, dtype=np.int64)
    i = start
    idx[0] = i
    for j in range(1, k):
        acc.fill(0.0)
        for c in cols:
            np.subtract(c, c[i], out=tmp)
            np.multiply(tmp, tmp, out=tmp)
            acc += tmp
        np.minimum(d, acc, out=d)
        i = int(np.argmax(d))
        idx[j] = i
    return idx


def _kdline_height(n: int) -> int:
    # fpsample's guidance: h=3 for small workloads, 5-7 medium, 9 large (bucket size 2**h).
    if n < 5_000:
        return 3
    if n < 60_000:
        return 5
    return 7


def farthest_point_sample(points: np.ndarray, k: int, method: str = "quick") -> np.ndarray:
    """Indices of ``min(k, N)`` farthest-point samples of ``points`` (N, D), deterministic.

    When N <= k every point is returned (in input order), so callers can always pad to k. Exact FPS
    starts from index 0; QuickFPS picks its own start inside its KD-tree (fpsample does not honour a
    start index reliably), which is still deterministic for the same input.
    """
    p = _validate(points, k, 0)
    n = p.shape[0]
    if n <= k:
        return np.arange(n, dtype=np.int64)
    if method == "exact" or (method == "quick" and _fpsample is None):
        return exact_fps(p, k, 0)
    if method != "quick":
        raise ValueError(f"method must be 'quick' or 'exact', got {method!r}")
    p32 = np.ascontiguousarray(p - p.mean(axis=0), dtype=np.float32)
    idx = _fpsample.bucket_fps_kdline_sampling(p32, int(k), h=_kdline_height(n), start_idx=0)
    return np.asarray(idx, dtype=np.int64)


def coverage_radius(points: np.ndarray, samples: np.ndarray) -> float:
    """Largest distance from any point to its nearest sample: the quality FPS maximises."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(np.asarray(samples)).query(np.asarray(points))
    return float(d.max())
