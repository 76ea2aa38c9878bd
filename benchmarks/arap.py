"""`ropotter bench arap`: our 2D smoothed ARAP vs Open3D's `Smoothed` ARAP and libigl, in one run.

The same ~500-vertex M0 (the cross-section of a cylindrical block, built by ``mesh_init``) and the
same constraints (the wheel-attached bottom row fixed, the top centre pressed down as a finger would)
go to both solvers for the same number of iterations from the same start (the rest shape). Open3D
works in 3D, so the mesh is embedded at z = 0. Timings are medians of round-robin repetitions (every solver sees the same load). ``ours_ms`` is one solve with a
fresh factorisation (a new constraint set, what an estimator step pays; M0's precomputation is done
once per session), ``ours_cold_ms`` adds that precomputation (everything Open3D redoes on each call),
``ours_warm_ms`` reuses a cached factor (an unchanged constraint set). Both results are scored by our Eq. 2 energy at its
best rotations (``SmoothedArap2D.energy``). Open3D's smoothing weight is chosen so that its per-
neighbour rotation coupling (4 alpha A / |N(k)|) equals ours (2 lambda (A_k + A_l) w_kl) on average.
``igl_max_diff_mm`` compares with libigl's ``arap`` (SPOKES) at lambda = 0.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--iters", type=int, default=10, help="local-global iterations for every solver")
    p.add_argument("--lam", type=float, default=0.1, help="smoothing weight lambda")
    p.add_argument("--depth-mm", type=float, default=6.0, help="how far the top centre is pressed down")
    p.add_argument("--reps", type=int, default=30, help="timing repetitions (median)")
    p.add_argument("--seed", type=int, default=0)


def block_section(rng: np.random.Generator, half_width=0.04, height=0.031, noise=3e-4) -> np.ndarray:
    """Observed cross-section of a cylindrical block: its top and both sides (the base is unseen)."""
    top = np.column_stack([rng.uniform(-half_width, half_width, 80), height + rng.normal(0, noise, 80)])
    sides = [
        np.column_stack([s * half_width + rng.normal(0, noise, 25), rng.uniform(0.003, height, 25)])
        for s in (-1, 1)
    ]
    return np.vstack([top, *sides])


def _interleaved_ms(fns: dict, reps: int) -> tuple[dict, dict]:
    """Median ms of each function, run round-robin so that all of them see the same machine load."""
    out = {k: f() for k, f in fns.items()}
    ts: dict = {k: [] for k in fns}
    for _ in range(reps):
        for k, f in fns.items():
            t0 = time.perf_counter()
            out[k] = f()
            ts[k].append(time.perf_counter() - t0)
    return {k: 1e3 * float(np.median(v)) for k, v in ts.items()}, out


def run(args: argparse.Namespace) -> dict:
    import open3d as o3d
    from tqdm import tqdm

    from ropotter_core.estimator.arap import SmoothedArap2D
    from ropotter_core.estimator.estimator import MeshEstimator
    from ropotter_core.estimator.mesh_init import build_initial_mesh
    from ropotter_core.types import Pose

    if args.iters < 1 or args.reps < 1:
        raise ValueError("--iters and --reps must be >= 1")
    rng = np.random.default_rng(args.seed)
    section = block_section(rng)
    m0 = build_initial_mesh(section)
    V, F = m0.vertices, m0.faces
    b = m0.boundary
    pressed = b[(V[b, 1] > V[:, 1].max() - 0.003) & (np.abs(V[b, 0]) < 0.012)]
    fixed = np.concatenate([m0.bottom, pressed])
    pos = V[fixed].copy()
    pos[len(m0.bottom):, 1] -= args.depth_mm * 1e-3
    bar = tqdm(total=5, desc="bench arap", leave=False)

    def ours_cold():
        return SmoothedArap2D(V, F, lam=args.lam).solve(fixed, pos, max_iter=args.iters, tol=0.0)

    solver = SmoothedArap2D(V, F, lam=args.lam)

    def ours_factor():
        solver._cache.clear()  # a new constraint set, as on most estimator steps
        return solver.solve(fixed, pos, max_iter=args.iters, tol=0.0)


    i, j = solver.edges.T
    deg = np.bincount(np.r_[i, j], minlength=len(V))
    coupling = solver.smooth_pair_weights  # 2 lambda (A_k + A_l) w_kl, per edge
    total_area = float(solver.face_areas.sum())
    alpha = float(np.mean(np.r_[coupling * deg[i], coupling * deg[j]]) / (4.0 * total_area))
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.column_stack([V, np.zeros(len(V))])), o3d.utility.Vector3iVector(F)
    )
    cpos = o3d.utility.Vector3dVector(np.column_stack([pos, np.zeros(len(pos))]))
    cidx = o3d.utility.IntVector(fixed.tolist())
    energy_kind = o3d.geometry.DeformAsRigidAsPossibleEnergy.Smoothed

    def open3d_solve():
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            return mesh.deform_as_rigid_as_possible(cidx, cpos, args.iters, energy=energy_kind, smoothed_alpha=alpha)

    def ours_warm():
        return solver.solve(fixed, pos, max_iter=args.iters, tol=0.0)

    bar.update()
    ms, out = _interleaved_ms(
        {"ours": ours_factor, "open3d": open3d_solve, "ours_cold": ours_cold, "ours_warm": ours_warm}, args.reps
    )
    ours_ms, open3d_ms, ours_cold_ms, ours_warm_ms = ms["ours"], ms["open3d"], ms["ours_cold"], ms["ours_warm"]
    sol, o3d_v = out["ours"], np.asarray(out["open3d"].vertices)
    bar.update()

    energy_ours = solver.energy(sol.vertices)
    energy_open3d = solver.energy(o3d_v[:, :2])
    bar.update()

    igl_diff = float("nan")
    try:
        import igl

        data = igl.ARAPData()
        data.energy = igl.ARAP_ENERGY_TYPE_SPOKES
        data.max_iter = args.iters
        igl.arap_precomputation(V, F.astype(np.int64), 2, fixed.astype(np.int32), data)
        U = igl.arap_solve(pos, data, V.copy())
        ours0 = SmoothedArap2D(V, F, lam=0.0).solve(fixed, pos, max_iter=args.iters, tol=0.0)
        igl_diff = 1e3 * float(np.abs(U - ours0.vertices).max())
    except ImportError:
        pass
    bar.update()

    # a whole estimator update: a finger pressing into the block's top centre, one step per tick
    est = MeshEstimator(section)
    z_top = float(section[:, 1].max())
    radius = est.finger.radius
    steps = []
    for k in range(40):
        pose = Pose(np.array([0.004, 0.0, z_top + radius - 0.0002 * (k + 1)]))
        trace_obs = section[section[:, 1] < z_top - 0.0002 * (k + 1)]
        t0 = time.perf_counter()
        e = est.step(trace_obs, pose, t=0.04 * k)
        steps.append(time.perf_counter() - t0)
        if not e.ok:
            raise RuntimeError(f"estimator step failed: {e.flags}")
    bar.update()
    bar.close()
    return {
        "n_vertices": int(len(V)),
        "n_faces": int(len(F)),
        "n_constraints": int(len(fixed)),
        "iters": int(args.iters),
        "lam": float(args.lam),
        "open3d_smoothed_alpha": alpha,
        "ours_ms": ours_ms,
        "ours_cold_ms": ours_cold_ms,
        "ours_warm_ms": ours_warm_ms,
        "open3d_ms": open3d_ms,
        "ratio": ours_ms / open3d_ms,
        "energy_ours": energy_ours,
        "energy_open3d": energy_open3d,
        "energy_ratio": energy_ours / energy_open3d,
        "estimator_step_ms": 1e3 * float(np.median(steps[5:])),
        "estimator_inverted": int(e.inverted),
        "igl_max_diff_mm": igl_diff,
    }
