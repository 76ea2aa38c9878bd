"""Voxel-grid reduction that can be merged: (key, sum, count) per occupied voxel.

Why not Open3D's ``voxel_down_sample``: the revolution merge reduces each frame as it arrives and then
merges the per-frame reductions, which needs the sums and counts, not just the centroids; keeping them
makes the merged centroid exactly the mean of every raw point in the voxel, whatever the frame split.
Keys pack three signed 21-bit voxel indices into one int64, so the grid spans +-1 million voxels per
axis (+-1 km at 1 mm): far beyond a pottery cell.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """One int64 key per (N, 3) point for a grid of cubes of side ``voxel`` metres."""
    if not np.isfinite(voxel) or voxel <= 0:
        raise ValueError(f"voxel size must be positive and finite, got {voxel}")
    ijk = np.floor(np.asarray(points, dtype=np.float64) / voxel).astype(np.int64) + _OFFSET
    if ijk.size and (ijk.min() < 0 or ijk.max() > _MASK):
        raise ValueError("points lie outside the voxel grid's range")
    return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]


@dataclass(frozen=True)
class VoxelSums:
    """Occupied voxels: sorted unique ``keys`` (M,), coordinate ``sums`` (M, 3), point ``counts`` (M,)."""

    keys: np.ndarray
    sums: np.ndarray
    counts: np.ndarray

    @classmethod
    def empty(cls) -> VoxelSums:
        return cls(np.empty(0, np.int64), np.empty((0, 3)), np.empty(0, np.int64))

    @classmethod
    def from_points(cls, points: np.ndarray, voxel: float, reduce: bool = True) -> VoxelSums:
        """Voxel sums of (N, 3) points. ``reduce=False`` keeps one entry per point (unsorted keys,
        counts of 1): a valid input to ``merge``, which adds equal keys anyway, and free to make."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(p) == 0:
            return cls.empty()
        keys = voxel_keys(p, voxel)
        if not reduce:
            return cls(keys, p, np.ones(len(p), np.int64))
        keys, inv = np.unique(keys, return_inverse=True)
        return cls._reduce(keys, inv, p, np.ones(len(p), np.int64))

    @staticmethod
    def _reduce(keys: np.ndarray, inv: np.ndarray, sums: np.ndarray, counts: np.ndarray) -> VoxelSums:
        m = len(keys)
        out = np.empty((m, 3))
        for j in range(3):
            out[:, j] = np.bincount(inv, weights=sums[:, j], minlength=m)
        return VoxelSums(keys, out, np.bincount(inv, weights=counts, minlength=m).astype(np.int64))

    @classmethod
    def merge(cls, parts: list[VoxelSums], max_dense_cells: int = 4_000_000) -> VoxelSums:
        """Combine reductions made on the same grid: equal keys add their sums and counts.

        When the occupied voxels fit a bounding box of at most ``max_dense_cells`` cells (a pot's
        revolution at 1.5 mm: ~10^5), the sums are accumulated with ``bincount`` over the box's flat
        index, which needs no sort and is several times faster than ``np.unique`` on the ~40k keys of
        a revolution; the result is identical (flat box order is sorted key order).
        """
        parts = [p for p in parts if len(p.keys)]
        if not parts:
            return cls.empty()
        keys = np.concatenate([p.keys for p in parts])
        sums = np.concatenate([p.sums for p in parts])
        counts = np.concatenate([p.counts for p in parts])
        i, j, k = keys >> (2 * _BITS), (keys >> _BITS) & _MASK, keys & _MASK
        lo = np.array([i.min(), j.min(), k.min()])
        shape = np.array([i.max(), j.max(), k.max()]) - lo + 1
        n_cells = int(np.prod(shape))
        if n_cells > max_dense_cells:
            uk, inv = np.unique(keys, return_inverse=True)
            return cls._reduce(uk, inv, sums, counts)
        flat = ((i - lo[0]) * shape[1] + (j - lo[1])) * shape[2] + (k - lo[2])
        cnt = np.bincount(flat, weights=counts, minlength=n_cells)
        occ = np.flatnonzero(cnt)
        # the sums go straight into the occupied voxels (rank of each point's cell among them): a
        # (M,) bincount instead of three over the whole box, each point added in the same order
        rank = np.empty(n_cells, np.intp)
        rank[occ] = np.arange(len(occ))
        inv = rank[flat]
        out = np.empty((len(occ), 3))
        for c in range(3):
            out[:, c] = np.bincount(inv, weights=sums[:, c], minlength=len(occ))
        oi, rem = np.divmod(occ, shape[1] * shape[2])
        oj, ok = np.divmod(rem, shape[2])
        uk = ((oi + lo[0]) << (2 * _BITS)) | ((oj + lo[1]) << _BITS) | (ok + lo[2])
        return VoxelSums(uk.astype(np.int64), out, cnt[occ].astype(np.int64))

    def centroids(self) -> np.ndarray:
        """(M, 3) mean of the points in each voxel."""
        return self.sums / self.counts[:, None]

    @property
    def n_points(self) -> int:
        return int(self.counts.sum())

    def __len__(self) -> int:
        return len(self.keys)
