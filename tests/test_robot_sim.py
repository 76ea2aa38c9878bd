"""The kinematic FR3 backend: reaches targets, respects velocity/acceleration/joint limits, stops at once."""

import numpy as np
import pytest

from ropotter_core.robot import KinematicSimBackend
from ropotter_core.robot.kinematics import READY_Q, FR3Kinematics
from ropotter_core.types import Pose, PoseTarget, RobotBackend


@pytest.fixture(scope="module")
def kin():
    return FR3Kinematics()


def target(p):
    return PoseTarget(Pose(np.asarray(p, float)), "test", 0.0)


def test_is_a_robot_backend(kin):
    assert isinstance(KinematicSimBackend(kin), RobotBackend)


def test_reaches_a_commanded_pose_under_limits(kin):
    b = KinematicSimBackend(kin, velocity_scale=0.5, max_acceleration=4.0)
    goal = np.array([0.05, -0.04, 0.08])
    b.command(target(goal))
    dq_prev = b.dq.copy()
    for _ in range(200):
        b.advance(0.04)
        assert np.all(np.abs(b.dq) <= b.v_max + 1e-9)
        assert np.all(np.abs(b.dq - dq_prev) <= 4.0 * 0.04 + 1e-9)
        assert kin.within_limits(b.q)
        dq_prev = b.dq.copy()
    s = b.state()
    assert np.linalg.norm(s.finger_pose.position - goal) < 2e-4
    assert np.isclose(s.t, 200 * 0.04)
    assert s.ok


def test_does_not_move_without_advance(kin):
    b = KinematicSimBackend(kin)
    q = b.q.copy()
    b.command(target([0.05, 0.0, 0.1]))
    assert np.array_equal(b.state().q, q)


def test_stop_halts_immediately(kin):
    b = KinematicSimBackend(kin)
    b.command(target([0.06, 0.06, 0.05]))
    for _ in range(5):
        b.advance(0.04)
    assert np.abs(b.dq).max() > 0
    b.stop()
    q = b.q.copy()
    b.advance(0.5)
    assert np.allclose(b.q, q)


def test_unreachable_target_is_refused_and_reported(kin):
    b = KinematicSimBackend(kin)
    goal_before = b.q_goal.copy()
    b.command(target([1.5, 0.0, 0.1]))
    s = b.state()
    assert not s.ok and "refused" in s.error
    assert np.array_equal(b.q_goal, goal_before)
    assert b.recover() and b.state().ok


def test_bad_arguments(kin):
    with pytest.raises(ValueError, match="velocity_scale"):
        KinematicSimBackend(kin, velocity_scale=0.0)
    with pytest.raises(ValueError, match="joint limits"):
        KinematicSimBackend(kin, q0=np.zeros(7))  # joint 4 must be negative
    b = KinematicSimBackend(kin)
    with pytest.raises(ValueError, match="dt"):
        b.advance(float("nan"))
    with pytest.raises(ValueError, match="PoseTarget"):
        b.command(Pose(np.zeros(3)))
    assert np.allclose(b.q, READY_Q)
