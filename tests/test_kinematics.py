"""FR3 + finger kinematics: FK/IK round trips, joint limits, frames, reachability of the clay region."""

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation

from ropotter_core.robot.kinematics import READY_Q, FR3Kinematics, default_T_W_B, fr3_urdf_path
from ropotter_core.types import FingerGeometry, Pose


@pytest.fixture(scope="module")
def kin():
    return FR3Kinematics()


def random_q(kin, rng):
    return kin.q_lower + (kin.q_upper - kin.q_lower) * rng.uniform(0.1, 0.9, 7)


def test_reduced_model_has_seven_arm_joints(kin):
    assert kin.model.nq == 7
    assert all("finger" not in n for n in kin.model.names)
    assert np.all(kin.q_lower < kin.q_upper)


def test_finger_frame_is_flange_plus_finger_length_and_flipped(kin):
    q = READY_Q
    fl = kin.flange_pose(q).matrix()
    fi = kin.finger_pose(q).matrix()
    L = kin.finger.length + kin.finger.mount_offset
    # the tip sits L along the flange's +z; F's +z points back at the flange
    assert np.allclose(fi[:3, 3], fl[:3, 3] + L * fl[:3, 2], atol=1e-9)
    assert np.allclose(fi[:3, 2], -fl[:3, 2], atol=1e-9)
    assert np.allclose(fi[:3, 3] + L * fi[:3, 2], fl[:3, 3], atol=1e-9)


def test_fk_matches_plain_pinocchio_and_base_pose(kin):
    q = READY_Q
    full = pin.buildModelFromUrdf(str(fr3_urdf_path()))
    d = full.createData()
    qf = np.concatenate([q, [0.0, 0.0]])
    pin.framesForwardKinematics(full, d, qf)
    flange_B = d.oMf[full.getFrameId("fr3_link8")].homogeneous
    assert np.allclose(kin.flange_pose_base(q).matrix(), flange_B, atol=1e-9)
    T_W_B = default_T_W_B().matrix()
    assert np.allclose(kin.flange_pose(q).matrix(), T_W_B @ flange_B, atol=1e-9)


def test_base_pose_is_configurable():
    a = FR3Kinematics()
    shift = Pose(np.array([-0.6, 0.1, -0.3]), Rotation.from_euler("z", 20, degrees=True).as_quat()[[3, 0, 1, 2]])
    b = FR3Kinematics(T_W_B=shift)
    pa, pb = a.finger_pose(READY_Q), b.finger_pose(READY_Q)
    expect = shift.matrix() @ np.linalg.inv(default_T_W_B().matrix()) @ pa.matrix()
    assert np.allclose(pb.matrix(), expect, atol=1e-9)
    with pytest.raises(ValueError):
        b.set_base(np.eye(4))


def test_surface_points_follow_the_finger(kin):
    q = READY_Q
    pts = kin.finger_surface_points(q)
    d = kin.finger.signed_distance(pts, kin.finger_pose(q))
    assert np.abs(d).max() < 1e-9
    assert pts.shape[1] == 3 and len(pts) > 100


@pytest.mark.parametrize("roll_free", [True, False])
def test_fk_ik_round_trip_from_random_configurations(roll_free):
    kin = FR3Kinematics(roll_free=roll_free)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q_true = random_q(kin, rng)
        target = kin.finger_pose(q_true)
        q0 = np.clip(q_true + rng.normal(0, 0.15, 7), kin.q_lower, kin.q_upper)
        res = kin.ik(target, q0)
        assert res.success, res.reason
        got = kin.finger_pose(res.q)
        assert np.linalg.norm(got.position - target.position) < 2e-4
        z_err = np.arccos(np.clip(got.rotation.as_matrix()[:, 2] @ target.rotation.as_matrix()[:, 2], -1, 1))
        assert z_err < 2e-3
        if not roll_free:
            assert (got.rotation.inv() * target.rotation).magnitude() < 2e-3
        assert kin.within_limits(res.q)


def test_clay_region_reachable_pointing_down_and_tilted(kin):
    q = READY_Q.copy()
    for x in (-0.08, 0.08):
        for y in (-0.08, 0.08):
            for z in (0.0, 0.12):
                for tilt, az in ((0, 0), (30, 0), (30, 90), (30, 180), (30, 270)):
                    rot = Rotation.from_euler("zy", [az, tilt], degrees=True)
                    res = kin.ik(Pose.from_rotation(np.array([x, y, z]), rot), q)
                    assert res.success, (x, y, z, tilt, az, res.reason)
                    assert kin.within_limits(res.q)


def test_unreachable_target_fails_honestly_within_limits(kin):
    res = kin.ik(Pose(np.array([2.0, 0.0, 0.1])), READY_Q)
    assert not res.success
    assert res.position_error > 0.5
    assert "did not converge" in res.reason
    assert kin.within_limits(res.q)


def test_bad_input_raises_clear_errors(kin):
    with pytest.raises(ValueError, match="7 joint"):
        kin.finger_pose(np.zeros(6))
    with pytest.raises(ValueError, match="finite"):
        kin.finger_pose(np.full(7, np.nan))
    with pytest.raises(ValueError, match="Pose"):
        kin.ik(np.zeros(3), READY_Q)


def test_custom_finger_geometry_changes_the_tip():
    long = FR3Kinematics(finger=FingerGeometry(length=0.15))
    short = FR3Kinematics()
    d = long.finger_pose(READY_Q).position - short.finger_pose(READY_Q).position
    assert np.isclose(np.linalg.norm(d), 0.05, atol=1e-9)
