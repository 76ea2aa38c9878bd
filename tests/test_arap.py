"""The 2D smoothed ARAP solver and the initial mesh M0."""

from __future__ import annotations

import numpy as np
import pytest

from ropotter_core.estimator.arap import SmoothedArap2D, triangle_areas
from ropotter_core.estimator.mesh_init import boundary_loop, build_initial_mesh


def block_section(rng: np.random.Generator, half_width=0.04, height=0.031, noise=3e-4) -> np.ndarray:
    """What the cameras see of a cylindrical block's cross-section: top and both sides, not the base."""
    top = np.column_stack([rng.uniform(-half_width, half_width, 60), height + rng.normal(0, noise, 60)])
    sides = [
        np.column_stack([s * half_width + rng.normal(0, noise, 20), rng.uniform(0.003, height, 20)])
        for s in (-1, 1)
    ]
    return np.vstack([top, *sides])


@pytest.fixture(scope="module")
def m0():
    return build_initial_mesh(block_section(np.random.default_rng(0)))


def rot(th: float) -> np.ndarray:
    return np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])


def test_m0_is_a_clean_delaunay_mesh_on_the_wheel(m0):
    V, F = m0.vertices, m0.faces
    assert 300 < len(V) < 800
    assert np.all(triangle_areas(V, F) > 0)
    assert np.allclose(V[m0.bottom, 1], 0.0) and len(m0.bottom) >= 10
    # the bottom row spans the block's width
    assert np.ptp(V[m0.bottom, 0]) > 0.07
    arap = SmoothedArap2D(V, F, lam=0.1)
    assert arap.clamped_weights == 0 and arap.weights.min() >= 0.0
    assert set(boundary_loop(F).tolist()) == set(np.unique(arap.boundary_edges).tolist())
    # every vertex within the hull of the observed points, closed down to the wheel
    assert V[:, 1].max() < 0.0325 and V[:, 0].min() > -0.0415


@pytest.mark.parametrize("lam", [0.0, 0.1, 1.0])
def test_rigid_motion_of_all_constraints_moves_the_mesh_rigidly(m0, lam):
    V = m0.vertices
    arap = SmoothedArap2D(V, m0.faces, lam=lam)
    R, t = rot(0.4), np.array([0.012, -0.03])
    fixed = np.unique(np.concatenate([m0.bottom, m0.boundary[::9]]))
    sol = arap.solve(fixed, V[fixed] @ R.T + t, max_iter=200, tol=1e-12)
    assert np.abs(sol.vertices - (V @ R.T + t)).max() < 1e-7
    assert sol.energy < 1e-8 * arap.energy(V + np.array([0.0, 0.05]) * V[:, :1])  # ~0 vs a shear
    assert np.allclose(np.angle(np.exp(1j * (sol.angles - 0.4))), 0.0, atol=1e-5)


def push_top(m0, depth=0.006):
    V = m0.vertices
    top = np.flatnonzero(V[:, 1] > V[:, 1].max() - 1e-6)
    mid = top[np.abs(V[top, 0]) < 0.012]
    fixed = np.concatenate([m0.bottom, mid])
    pos = V[fixed].copy()
    pos[len(m0.bottom):, 1] -= depth
    return fixed, pos


@pytest.mark.parametrize("lam", [0.0, 0.3])
def test_energy_never_increases_across_iterations(m0, lam):
    arap = SmoothedArap2D(m0.vertices, m0.faces, lam=lam)
    fixed, pos = push_top(m0)
    sol = arap.solve(fixed, pos, max_iter=40, tol=0.0)
    e = sol.energies
    assert len(e) > 10
    assert np.all(np.diff(e) <= 1e-12 * e[0])
    assert e[-1] < 0.5 * e[0]
    # the reported energy is the one energy function at the returned rotations
    assert sol.energy == pytest.approx(arap.energy(sol.vertices, sol.angles), rel=1e-9)
    # and those rotations are (nearly) the best for the returned vertices
    assert arap.energy(sol.vertices) <= sol.energy * (1 + 1e-9)


def test_agrees_with_libigl_spokes_at_lambda_zero(m0):
    igl = pytest.importorskip("igl")
    V, F = m0.vertices, m0.faces
    fixed, pos = push_top(m0)
    sol = SmoothedArap2D(V, F, lam=0.0).solve(fixed, pos, max_iter=50, tol=0.0)
    data = igl.ARAPData()
    data.energy = igl.ARAP_ENERGY_TYPE_SPOKES
    data.max_iter = 50
    igl.arap_precomputation(V, F.astype(np.int64), 2, fixed.astype(np.int32), data)
    U = igl.arap_solve(pos, data, V.copy())
    assert np.abs(U - sol.vertices).max() < 1e-9  # metres


def test_smoothing_couples_neighbouring_rotations(m0):
    fixed, pos = push_top(m0, 0.008)
    rough = SmoothedArap2D(m0.vertices, m0.faces, lam=0.0)
    smooth = SmoothedArap2D(m0.vertices, m0.faces, lam=5.0)
    a0 = rough.solve(fixed, pos, max_iter=60).angles
    a1 = smooth.solve(fixed, pos, max_iter=60).angles
    i, j = rough.edges.T

    def roughness(a):
        return np.abs(np.angle(np.exp(1j * (a[i] - a[j])))).mean()

    assert roughness(a1) < 0.8 * roughness(a0)


def test_factor_is_cached_per_constraint_set(m0):
    arap = SmoothedArap2D(m0.vertices, m0.faces, lam=0.1)
    fixed, pos = push_top(m0)
    first = arap.solve(fixed, pos, max_iter=5)
    arap.solve(fixed[::-1], pos[::-1] + 1e-4, init=first.vertices, init_angles=first.angles, max_iter=5)
    assert arap.factorisations == 1
    arap.solve(fixed[:-1], pos[:-1], max_iter=5)
    assert arap.factorisations == 2


def test_bad_input_is_a_clear_error(m0):
    V, F = m0.vertices, m0.faces
    arap = SmoothedArap2D(V, F, lam=0.1)
    fixed, pos = push_top(m0)
    bad = pos.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        arap.solve(fixed, bad)
    with pytest.raises(ValueError, match="duplicate"):
        arap.solve(np.r_[fixed, fixed[:1]], np.vstack([pos, pos[:1]]))
    with pytest.raises(ValueError, match="0.."):
        arap.solve(np.r_[fixed, len(V)], np.vstack([pos, pos[:1]]))
    with pytest.raises(ValueError, match="rows"):
        arap.solve(fixed, pos[:-1])
    with pytest.raises(ValueError, match="degenerate"):
        SmoothedArap2D(np.array([[0, 0], [1, 0], [2, 0.0]]), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="lam"):
        SmoothedArap2D(V, F, lam=-1.0)
    with pytest.raises(ValueError, match="outside"):
        SmoothedArap2D(V, F + len(V))


def test_m0_bad_input_is_a_clear_error():
    rng = np.random.default_rng(1)
    with pytest.raises(ValueError, match="at least"):
        build_initial_mesh(rng.uniform(0, 0.03, (5, 2)))
    with pytest.raises(ValueError, match="degenerate"):
        build_initial_mesh(np.column_stack([np.linspace(-0.04, 0.04, 30), np.full(30, 0.02)]))
    with pytest.raises(ValueError, match="degenerate"):
        build_initial_mesh(np.column_stack([np.linspace(-0.04, 0.04, 30), rng.uniform(0.02, 0.021, 30)]))
    cs = block_section(rng)
    cs[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        build_initial_mesh(cs)
    with pytest.raises(ValueError, match="shape"):
        build_initial_mesh(np.zeros((20, 3)))


def test_line_search_inverts_no_triangle_the_plain_step_would(m0):
    """A deep push (20 mm into a 31 mm block): the plain global step folds a triangle that was
    positively oriented at the start; with ``no_flip`` none is, and the energy still never increases."""
    arap = SmoothedArap2D(m0.vertices, m0.faces, lam=0.1)
    fixed, pos = push_top(m0, depth=0.02)
    start = m0.vertices.copy()
    start[fixed] = pos
    ok0 = triangle_areas(start, m0.faces) > 0
    none = (np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0))
    plain = arap.solve_sliding(fixed, pos, *none, max_iter=30, tol=0.0)
    safe = arap.solve_sliding(fixed, pos, *none, max_iter=30, tol=0.0, no_flip=True)
    assert (ok0 & (triangle_areas(plain.vertices, m0.faces) <= 0)).sum() >= 1
    assert not (ok0 & (triangle_areas(safe.vertices, m0.faces) <= 0)).any()
    assert np.all(np.diff(safe.energies) <= 1e-12 * safe.energies[0])
    assert safe.energy < safe.energies[0]
    assert np.allclose(safe.vertices[fixed], pos)


@pytest.mark.parametrize("lam", [0.0, 0.1])
def test_cell_scales_make_a_scaled_copy_the_rest_shape(m0, lam):
    """With every cell's rest shape scaled by s, constraints on a scaled, rotated copy give exactly that
    copy (energy ~0), and a non-uniform scale still never raises the energy across iterations."""
    V = m0.vertices
    arap = SmoothedArap2D(V, m0.faces, lam=lam)
    s, R, t = 0.6, rot(0.3), np.array([0.01, 0.002])
    target = s * V @ R.T + t
    fixed = np.unique(np.concatenate([m0.bottom, m0.boundary[::9]]))
    none = np.zeros(0, np.int64)
    sol = arap.solve_sliding(fixed, target[fixed], none, np.zeros((0, 2)), np.zeros(0), scale=np.full(len(V), s),
                             max_iter=300, tol=1e-13)
    assert np.abs(sol.vertices - target).max() < 1e-7 and sol.energy < 1e-12
    unscaled = arap.solve_sliding(fixed, target[fixed], none, np.zeros((0, 2)), np.zeros(0), max_iter=300, tol=1e-13)
    assert unscaled.energy > 1e3 * max(sol.energy, 1e-16)
    radial = np.sqrt(0.02 / np.maximum(np.abs(V[:, 0]), 0.01))
    pushed, pos = push_top(m0)
    bumpy = arap.solve_sliding(pushed, pos, none, np.zeros((0, 2)), np.zeros(0), scale=radial, max_iter=30, tol=0.0)
    assert np.all(np.diff(bumpy.energies) <= 1e-12 * bumpy.energies[0])
    with pytest.raises(ValueError, match="scale"):
        arap.solve_sliding(fixed, target[fixed], none, np.zeros((0, 2)), np.zeros(0), scale=np.zeros(len(V)))
