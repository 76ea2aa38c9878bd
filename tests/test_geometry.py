"""Geometry primitives: FPS (quick vs exact), voxel reduction, planar rotations."""

import numpy as np
import open3d as o3d
import pytest

from ropotter_core.geometry.fps import coverage_radius, exact_fps, farthest_point_sample
from ropotter_core.geometry.planar import rot_z, rotate_z, signed_angle, wrap_angle
from ropotter_core.geometry.voxel import VoxelSums, voxel_keys


def bowl_cloud(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    th = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(0, 0.06, n)
    r = np.where(rng.random(n) < 0.5, 0.05, 0.043) + 0.0005 * rng.standard_normal(n)
    return np.column_stack([r * np.cos(th), r * np.sin(th), z])


def brute_fps(p: np.ndarray, k: int) -> list[int]:
    idx = [0]
    d = np.linalg.norm(p - p[0], axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        idx.append(i)
        d = np.minimum(d, np.linalg.norm(p - p[i], axis=1))
    return idx


def test_exact_fps_matches_brute_force_and_open3d():
    p = bowl_cloud(800)
    idx = exact_fps(p, 64)
    assert idx.tolist() == brute_fps(p, 64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    ref = np.asarray(pcd.farthest_point_down_sample(64).points)
    # Open3D returns the samples in input order: compare the selected sets
    np.testing.assert_allclose(p[np.sort(idx)], ref)


@pytest.mark.parametrize("n", [3000, 12000])
def test_quick_fps_is_deterministic_distinct_and_covers_like_exact(n):
    p = bowl_cloud(n, seed=n)
    a = farthest_point_sample(p, 1024)
    b = farthest_point_sample(p.copy(), 1024)
    assert np.array_equal(a, b)
    assert len(np.unique(a)) == 1024 and a.min() >= 0 and a.max() < n
    exact = exact_fps(p, 1024)
    assert coverage_radius(p, p[a]) <= 1.10 * coverage_radius(p, p[exact])


def test_fps_small_input_returns_everything():
    p = bowl_cloud(100)
    assert farthest_point_sample(p, 1024).tolist() == list(range(100))
    assert farthest_point_sample(p, 1024, method="exact").tolist() == list(range(100))


def test_fps_works_in_2d():
    p = bowl_cloud(2000)[:, [0, 2]]
    idx = farthest_point_sample(p, 256)
    assert len(np.unique(idx)) == 256


@pytest.mark.parametrize(
    "bad",
    [np.empty((0, 3)), np.full((10, 3), np.nan), np.zeros(5), np.array([[0, 0, np.inf]] * 3)],
)
def test_fps_rejects_bad_points(bad):
    with pytest.raises(ValueError):
        farthest_point_sample(bad, 4)


def test_fps_rejects_bad_k_and_method():
    p = bowl_cloud(50)
    with pytest.raises(ValueError, match="k"):
        farthest_point_sample(p, 0)
    with pytest.raises(ValueError, match="method"):
        farthest_point_sample(p, 10, method="fast")


def test_voxel_sums_merge_equals_one_shot_reduction():
    p = bowl_cloud(5000)
    whole = VoxelSums.from_points(p, 0.002)
    parts = VoxelSums.merge([VoxelSums.from_points(c, 0.002) for c in np.array_split(p, 7)])
    assert np.array_equal(whole.keys, parts.keys)
    np.testing.assert_array_equal(whole.counts, parts.counts)
    np.testing.assert_allclose(whole.centroids(), parts.centroids(), atol=1e-15)
    assert parts.n_points == 5000


def test_voxel_centroids_are_means_of_their_points():
    p = bowl_cloud(3000)
    v = VoxelSums.from_points(p, 0.003)
    keys = voxel_keys(p, 0.003)
    for j in [0, len(v) // 2, len(v) - 1]:
        np.testing.assert_allclose(v.centroids()[j], p[keys == v.keys[j]].mean(axis=0))


def test_voxel_rejects_bad_size_and_handles_empty():
    with pytest.raises(ValueError, match="voxel"):
        voxel_keys(np.zeros((2, 3)), 0.0)
    assert len(VoxelSums.from_points(np.empty((0, 3)), 0.001)) == 0
    assert len(VoxelSums.merge([VoxelSums.empty(), VoxelSums.empty()])) == 0


def test_signed_angle_keeps_direction_and_rotation_roundtrip():
    ref = np.array([1.0, 0.0])
    for a in [-3.0, -0.5, 0.0, 0.7, 3.1]:
        v = 2.5 * np.array([np.cos(a), np.sin(a)])
        assert signed_angle(ref, v) == pytest.approx(a)
    p = bowl_cloud(10)
    np.testing.assert_allclose(rotate_z(rotate_z(p, 0.8), -0.8), p, atol=1e-15)
    np.testing.assert_allclose(rot_z(np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    assert wrap_angle(3 * np.pi) == pytest.approx(-np.pi)


def test_voxel_merge_dense_path_equals_sort_path():
    p = bowl_cloud(20000, seed=3)
    parts = [VoxelSums.from_points(c, 0.0015) for c in np.array_split(p, 9)]
    dense = VoxelSums.merge(parts)
    sort = VoxelSums.merge(parts, max_dense_cells=0)
    assert np.array_equal(dense.keys, sort.keys)
    np.testing.assert_array_equal(dense.counts, sort.counts)
    np.testing.assert_allclose(dense.sums, sort.sums, rtol=1e-12, atol=1e-15)
    # negative coordinates and a far-apart pair fall back to the sort path, same answer
    far = [VoxelSums.from_points(np.array([[-1.0, -1.0, -1.0]]), 0.001), parts[0]]
    a, b = VoxelSums.merge(far), VoxelSums.merge(far, max_dense_cells=0)
    assert np.array_equal(a.keys, b.keys)


def test_unreduced_parts_merge_like_reduced_ones():
    p = bowl_cloud(6000, seed=4)
    chunks = np.array_split(p, 5)
    a = VoxelSums.merge([VoxelSums.from_points(c, 0.002) for c in chunks])
    b = VoxelSums.merge([VoxelSums.from_points(c, 0.002, reduce=False) for c in chunks])
    single = VoxelSums.merge([VoxelSums.from_points(p, 0.002, reduce=False)])
    for other in (b, single):
        assert np.array_equal(a.keys, other.keys)
        np.testing.assert_array_equal(a.counts, other.counts)
        np.testing.assert_allclose(a.sums, other.sums, rtol=1e-12, atol=1e-15)
