import numpy as np
import pytest

from ropotter_core.types import FingerGeometry, Pose


def test_pose_matrix_round_trip():
    rng = np.random.default_rng(0)
    q = rng.normal(size=4)
    p = Pose(rng.normal(size=3), q)
    back = Pose.from_matrix(p.matrix())
    assert np.allclose(back.matrix(), p.matrix())
    assert np.isclose(np.linalg.norm(p.quat_wxyz), 1.0)


def test_pose_rejects_nan():
    with pytest.raises(ValueError, match="position"):
        Pose(np.array([np.nan, 0, 0]))
    with pytest.raises(ValueError, match="quaternion"):
        Pose(np.zeros(3), np.zeros(4))


def test_finger_capsule_distance():
    f = FingerGeometry(radius=0.0075, length=0.1)
    pose = Pose(np.array([0.02, 0.0, 0.05]))  # pointing down, tip centre at z = 5 cm
    pts = np.array([[0.02, 0, 0.05 - 0.0075], [0.02, 0, 0.08], [0.04, 0, 0.08], [0.02, 0, 0.0]])
    d = f.signed_distance(pts, pose)
    assert np.isclose(d[0], 0.0, atol=1e-12)  # the very tip
    assert np.isclose(d[1], -0.0075)  # on the axis
    assert np.isclose(d[2], 0.02 - 0.0075)
    assert d[3] > 0
    surf = f.surface_points(pose)
    assert np.allclose(f.signed_distance(surf, pose), 0.0, atol=1e-9)


def test_finger_rejects_bad_geometry():
    with pytest.raises(ValueError, match="radius"):
        FingerGeometry(radius=-1)
