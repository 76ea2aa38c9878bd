"""RoPotter-Mesh, Algorithm 1: finger trace, fit, contact push, ARAP update, ablations, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from ropotter_core.estimator.arap import triangle_areas
from ropotter_core.estimator.contact import finger_trace, push_out
from ropotter_core.estimator.estimator import MeshEstimator, MeshEstimatorConfig
from ropotter_core.estimator.fit import move_vertices_to_fit, observed_normals
from ropotter_core.types import FingerGeometry, Pose
from tests.test_arap import block_section

FINGER = FingerGeometry()


def tilted(x: float, z: float, tilt: float = 0.0) -> Pose:
    c, s = np.cos(tilt / 2), np.sin(tilt / 2)
    return Pose(np.array([x, 0.01, z]), np.array([c, s, 0.0, 0.0]))  # tilted about x, off the plane


@pytest.mark.parametrize("tilt", [0.0, 0.5])
def test_trace_is_the_finger_revolved_about_the_axis(tilt):
    """A point of the section is inside the trace iff some rotation of it about the axis is in the finger."""
    pose = tilted(0.012, 0.02, tilt)
    trace = finger_trace(FINGER, pose, n_samples=33)
    rng = np.random.default_rng(3)
    xz = np.column_stack([rng.uniform(-0.03, 0.03, 3000), rng.uniform(0.0, 0.06, 3000)])
    phi = np.linspace(0, 2 * np.pi, 720, endpoint=False)
    r = np.abs(xz[:, 0])
    pts = np.stack([np.outer(r, np.cos(phi)), np.outer(r, np.sin(phi)), np.repeat(xz[:, 1:], len(phi), 1)], -1)
    sd = FINGER.signed_distance(pts.reshape(-1, 3), pose).reshape(len(xz), len(phi)).min(1)
    clear = np.abs(sd) > 2e-4  # away from the surface, where angular sampling decides
    assert clear.mean() > 0.9
    assert np.array_equal(trace.contains(xz)[clear], (sd < 0)[clear])
    # mirrored halves: x and -x are the same clay
    assert np.array_equal(trace.contains(xz), trace.contains(xz * [-1, 1]))


def test_push_leaves_every_vertex_outside_without_crossing_the_axis():
    trace = finger_trace(FINGER, Pose(np.array([0.004, 0.0, 0.02])))
    rng = np.random.default_rng(4)
    v = np.column_stack([rng.uniform(-0.015, 0.015, 4000), rng.uniform(0.008, 0.03, 4000)])
    out, pushed = push_out(v, trace, margin=1e-4)
    assert pushed.sum() > 500
    sd, _ = trace.closest(out)
    assert np.all(sd[pushed] >= 1e-4 - 1e-9)
    assert np.array_equal(out[~pushed], v[~pushed])
    assert np.all(np.sign(out[pushed, 0]) * np.sign(v[pushed, 0]) >= 0)
    fixed = np.zeros(len(v), dtype=bool)
    fixed[::2] = True
    out2, pushed2 = push_out(v, trace, movable=~fixed)
    assert not pushed2[fixed].any() and np.array_equal(out2[fixed], v[fixed])


def test_fit_slides_near_vertices_and_pulls_vertices_towards_new_surface():
    V = np.array([[0.0, 0.011], [0.003, 0.0095], [0.006, 0.0105], [0.012, 0.003], [0.05, 0.0]])
    line = np.column_stack([np.linspace(-0.002, 0.008, 11), np.full(11, 0.01)])
    new = np.array([[0.016, 0.006]])  # 5 mm from vertex 3: surface the mesh has not reached
    fit = move_vertices_to_fit(V, np.arange(5), np.vstack([line, new]), max_dist=0.002, cover_dist=0.004)
    assert fit.point_idx.tolist() == [3] and np.allclose(fit.point_pos, new)
    assert sorted(fit.slide_idx.tolist()) == [0, 1, 2]  # vertex 4 is out of reach of everything
    assert np.allclose(np.abs(fit.slide_normal[:, 1]), 1.0, atol=1e-6)
    assert np.allclose(fit.slide_offset * np.sign(fit.slide_normal[:, 1]), 0.01)
    assert np.allclose(np.abs(observed_normals(line)), [0.0, 1.0], atol=1e-9)


def test_sliding_constraints_hold_vertices_on_their_lines():
    from ropotter_core.estimator.arap import SmoothedArap2D
    from ropotter_core.estimator.mesh_init import build_initial_mesh

    m0 = build_initial_mesh(block_section(np.random.default_rng(0)))
    V = m0.vertices
    arap = SmoothedArap2D(V, m0.faces, lam=0.1)
    top = m0.boundary[V[m0.boundary, 1] > V[:, 1].max() - 1e-3]
    # the top may slide sideways but must come down 3 mm; one corner is pinned
    n = np.tile([0.0, 1.0], (len(top), 1))
    d = V[top, 1] - 0.003
    sol = arap.solve_sliding(m0.bottom, V[m0.bottom], top, n, d, weight=1e4, max_iter=40, tol=0.0)
    assert np.abs(sol.vertices[top, 1] - d).max() < 1e-4
    assert np.all(np.diff(sol.energies) <= 1e-12 * sol.energies[0])
    plain = arap.solve(m0.bottom, V[m0.bottom], max_iter=5)
    none = arap.solve_sliding(m0.bottom, V[m0.bottom], np.zeros(0, int), np.zeros((0, 2)), np.zeros(0), max_iter=5)
    assert np.allclose(plain.vertices, none.vertices)
    with pytest.raises(ValueError, match="both fixed and sliding"):
        arap.solve_sliding(m0.bottom, V[m0.bottom], m0.bottom[:1], n[:1], d[:1])


def section_points():
    return np.column_stack([np.linspace(0, 0.01, 5), np.zeros(5)])


def press_session(config: MeshEstimatorConfig, steps: int = 40, step_mm: float = 0.2, x: float = 0.004):
    """A finger pressing into the top of a block, 0.2 mm a tick; the cameras see the block's sides (the
    top, where the clay moves, is left to contact and ARAP)."""
    section = block_section(np.random.default_rng(0))
    est = MeshEstimator(section, config=config)
    z_top = float(section[:, 1].max())
    sides = section[section[:, 1] < z_top - 0.004]
    out, poses = [], []
    for k in range(steps):
        poses.append(Pose(np.array([x, 0.0, z_top + FINGER.radius - step_mm * 1e-3 * (k + 1)])))
        out.append(est.step(sides, poses[-1], t=0.04 * k))
    return est, out, poses


@pytest.mark.parametrize("x", [0.0, 0.004, 0.015])
def test_demo_typical_contact_pushes_invert_no_triangle(x):
    est, out, poses = press_session(MeshEstimatorConfig(), x=x)
    pose = poses[-1]
    assert all(e.ok and e.inverted == 0 for e in out)
    last = out[-1]
    assert sum(e.n_contact for e in out) > 0 and last.n_anchors > len(est.m0.bottom)
    trace = finger_trace(FINGER, pose)
    assert np.all(trace.closest(last.vertices)[0] > -1e-6)  # nothing left inside the finger
    assert np.all(triangle_areas(last.vertices, last.faces) > 0)
    assert np.allclose(last.vertices[est.m0.bottom], est.m0.vertices[est.m0.bottom])  # wheel-attached


def test_ablations_do_what_they_say():
    _, prop, poses = press_session(MeshEstimatorConfig(), steps=25)
    _, no_contact, _ = press_session(MeshEstimatorConfig(use_contact=False), steps=25)
    est_na, no_arap, _ = press_session(MeshEstimatorConfig(use_arap=False), steps=25)
    trace = finger_trace(FINGER, poses[-1])
    assert (trace.closest(no_contact[-1].vertices)[0] < -1e-3).sum() > 5  # clay left inside the finger
    assert no_contact[-1].n_contact == 0
    # without ARAP an interior vertex moves only when the finger reaches it
    m0 = est_na.m0.vertices
    moved = np.linalg.norm(no_arap[-1].vertices - m0, axis=1) > 0
    interior = np.setdiff1d(np.arange(len(m0)), est_na.m0.boundary)
    touched = np.any([finger_trace(FINGER, p).contains(m0) for p in poses], axis=0)
    assert moved[interior].any() and not (moved & ~touched)[interior].any()
    # with ARAP the interior follows the push
    moved_p = np.linalg.norm(prop[-1].vertices - est_na.m0.vertices, axis=1) > 1e-4
    assert moved_p[interior].sum() > 20


def test_bad_input_raises_at_init_and_is_flagged_during_a_session():
    rng = np.random.default_rng(5)
    with pytest.raises(ValueError, match="at least"):
        MeshEstimator(rng.uniform(0, 0.03, (4, 2)))
    with pytest.raises(ValueError, match="degenerate"):
        MeshEstimator(np.column_stack([np.linspace(-0.04, 0.04, 40), np.full(40, 0.03)]))
    bad = block_section(rng)
    bad[0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        MeshEstimator(bad)
    with pytest.raises(ValueError, match="fit_max_dist"):
        MeshEstimatorConfig(fit_max_dist=0.0)
    with pytest.raises(ValueError, match="reach"):
        move_vertices_to_fit(section_points(), np.arange(3), section_points(), reach=-1.0)

    section = block_section(rng)
    est = MeshEstimator(section)
    good = est.step(section, Pose(np.array([0.0, 0.0, section[:, 1].max() + 0.007])), t=0.1)
    assert good.ok
    failed = est.step(bad, Pose(np.array([0.0, 0.0, 0.03])), t=0.2)
    assert not failed.ok and failed.flags[0] == "mesh_step_failed" and "NaN" in failed.flags[1]
    assert np.array_equal(failed.vertices, good.vertices)
    assert np.array_equal(est.estimate.vertices, good.vertices) and est.failed_steps == 1
    few = est.step(section[:2], None, t=0.3)
    assert few.ok and "few_observed_points" in few.flags
    again = est.step(section, None, t=0.4)
    assert again.ok


def test_finger_comes_from_the_joint_angles_when_given():
    """Algorithm 1 line 7: FK of q places the finger; q wins over a stale pose; bad q is a flagged step."""
    from ropotter_core.robot import FR3Kinematics
    from ropotter_core.types import RobotState

    kin = FR3Kinematics(finger=FINGER)
    section = block_section(np.random.default_rng(0))
    z_top = float(section[:, 1].max())
    target = Pose(np.array([0.004, 0.0, z_top + FINGER.radius - 0.003]))
    ik = kin.ik(target)
    assert ik.success
    by_pose, by_q, by_state = (MeshEstimator(section, config=MeshEstimatorConfig(), kinematics=kin) for _ in range(3))
    sides = section[section[:, 1] < z_top - 0.004]
    a = by_pose.step(sides, kin.finger_pose(ik.q), t=0.04)
    stale = Pose(np.array([0.0, 0.0, 0.2]))  # far above the clay: no contact if it were used
    b = by_q.step(sides, stale, t=0.04, q=ik.q)
    c = by_state.step(sides, RobotState(ik.q, stale, 0.04), t=0.04)
    assert a.n_contact > 0 and np.array_equal(a.vertices, b.vertices) and np.array_equal(a.vertices, c.vertices)
    bad = by_q.step(sides, None, t=0.08, q=np.full(7, np.nan))
    assert not bad.ok and "finite" in bad.flags[1] and np.array_equal(bad.vertices, b.vertices)
    with pytest.raises(ValueError, match="finger_pose"):
        MeshEstimator(section, kinematics=object())
