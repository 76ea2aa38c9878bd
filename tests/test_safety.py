"""Safety layer: box, floor, tilt, step/speed limits, e-stop latch, dead-man, refusals; and a property
test that random input sequences never take the (kinematically simulated) finger outside the limits."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ropotter_core.control.safety import SafetyConfig, SafetyLayer, tilt_of
from ropotter_core.robot import KinematicSimBackend
from ropotter_core.robot.kinematics import FR3Kinematics
from ropotter_core.types import Pose, PoseTarget

DT = 0.04
HOME = Pose(np.array([0.0, 0.0, 0.10]))


def pt(p, rot=None, t=0.0, source="test"):
    rot = rot or Rotation.identity()
    return PoseTarget(Pose.from_rotation(np.asarray(p, float), rot), source, t)


def settle(s, current=HOME, t=0.0):
    """First tick: nothing moves (dt = 0), establishes the reference."""
    return s.filter(None, current, t)


def test_out_of_box_target_is_clamped_with_a_reason():
    s = SafetyLayer(SafetyConfig(max_step=1.0, max_linear_speed=100.0))
    settle(s)
    d = s.filter(pt([0.5, -0.5, 0.10]), HOME, DT)
    assert d.pose is not None
    assert np.allclose(d.pose.position[:2], [0.12, -0.12])
    assert any("workspace box" in r for r in d.reasons)
    assert not s.violations(d.pose)


def test_finger_never_below_wheel_surface():
    s = SafetyLayer(SafetyConfig(max_step=1.0, max_linear_speed=100.0))
    settle(s)
    d = s.filter(pt([0.0, 0.0, -0.05]), HOME, DT)
    assert s.lowest_point_z(d.pose) >= s.config.floor_margin - 1e-12
    assert np.isclose(d.pose.position[2], s.config.floor_margin + s.finger.radius)


def test_tilt_is_clamped_to_the_limit():
    s = SafetyLayer(SafetyConfig(max_angle_step=math.pi, max_angular_speed=100.0))
    settle(s)
    d = s.filter(pt([0.0, 0.0, 0.10], Rotation.from_euler("y", 80, degrees=True)), HOME, DT)
    assert np.isclose(tilt_of(d.pose), s.config.max_tilt, atol=1e-9)
    assert any("tilt clamped" in r for r in d.reasons)


def test_step_and_rotation_per_tick_are_limited():
    cfg = SafetyConfig()
    s = SafetyLayer(cfg)
    settle(s)
    d = s.filter(pt([0.1, 0.0, 0.10], Rotation.from_euler("x", 30, degrees=True)), HOME, DT)
    step = np.linalg.norm(d.pose.position - HOME.position)
    assert np.isclose(step, min(cfg.max_step, cfg.max_linear_speed * DT))
    ang = (HOME.rotation.inv() * d.pose.rotation).magnitude()
    assert np.isclose(ang, min(cfg.max_angle_step, cfg.max_angular_speed * DT))
    assert any("step limited" in r for r in d.reasons) and any("rotation limited" in r for r in d.reasons)


def test_late_tick_does_not_allow_a_bigger_jump():
    s = SafetyLayer()
    settle(s)
    d = s.filter(pt([0.1, 0.0, 0.10]), HOME, 5.0)  # 5 s since the last tick
    assert np.linalg.norm(d.pose.position - HOME.position) <= s.config.max_step + 1e-12


def test_estop_stops_at_once_and_latches_until_reset():
    s = SafetyLayer()
    settle(s)
    s.estop("test")
    d = s.filter(pt([0.0, 0.0, 0.11]), HOME, DT)
    assert d.pose is None and d.estopped and d.stop_now
    d = s.filter(pt([0.0, 0.0, 0.11]), HOME, 2 * DT)
    assert d.pose is None and d.estopped and not d.stop_now
    assert "e-stop latched" in d.reasons[0]
    s.reset_estop(HOME)
    d = s.filter(pt([0.0, 0.0, 0.101]), HOME, 3 * DT)
    assert d.pose is not None and not d.estopped


def test_deadman_holds_after_200_ms_of_silence():
    s = SafetyLayer()
    settle(s)
    assert s.filter(pt([0.0, 0.0, 0.10]), HOME, 0.04).pose is not None
    assert not s.filter(None, HOME, 0.20).held  # 160 ms silent: not yet
    d = s.filter(None, HOME, 0.25)  # 210 ms silent
    assert d.held and d.pose is None and "dead-man" in d.reasons[0]
    assert s.filter(pt([0.0, 0.0, 0.10]), HOME, 0.29).pose is not None


def test_refuses_what_is_not_a_pose_target():
    s = SafetyLayer()
    settle(s)
    d = s.filter({"x": float("nan")}, HOME, DT)
    assert d.pose is None and "refused" in d.reasons[0]
    with pytest.raises(ValueError):
        s.filter(None, HOME, float("nan"))


def test_nan_poses_cannot_even_be_built():
    with pytest.raises(ValueError, match="finite"):
        Pose(np.array([np.nan, 0.0, 0.0]))


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="box_min"):
        SafetyConfig(box_min=(0.1, 0, 0), box_max=(0.0, 1, 1))
    with pytest.raises(ValueError, match="max_tilt"):
        SafetyConfig(max_tilt=2.0)
    with pytest.raises(ValueError, match="max_step"):
        SafetyConfig(max_step=-1.0)


# -- property: random input sequences never take the finger outside the limits ----------------------

coord = st.floats(-1.0, 1.0, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
command = st.one_of(
    st.none(),
    st.tuples(coord, coord, st.floats(-0.5, 0.8), angle, angle, angle),
)

_kin = FR3Kinematics()


def assert_within_limits(s, pose, prev, dt, tol=2e-4):
    """Static limits hold for the measured pose; its motion per tick is bounded by twice the command
    step (an accelerating arm may catch up on a command it lagged behind, never more)."""
    lo, hi = s._lo, s._hi
    assert np.all(pose.position >= lo - tol) and np.all(pose.position <= hi + tol), pose.position
    assert s.lowest_point_z(pose) >= s.config.floor_margin - tol
    assert tilt_of(pose) <= s.config.max_tilt + 1e-3
    if prev is not None:
        assert np.linalg.norm(pose.position - prev.position) <= 2 * s.config.max_step + tol


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(command, min_size=5, max_size=40), st.floats(0.01, 0.3))
def test_property_random_inputs_keep_the_sim_finger_in_limits(seq, jitter):
    backend = KinematicSimBackend(_kin, velocity_scale=1.0, max_acceleration=20.0)
    s = SafetyLayer(finger=_kin.finger)
    start = Pose(np.array([0.0, 0.0, 0.10]))
    backend.reset(_kin.ik(start, backend.q).q)
    t, prev, last_cmd = 0.0, None, None
    for i, c in enumerate(seq):
        dt = DT * (1.0 + jitter * ((i % 3) - 1))
        t += dt
        backend.advance(dt)
        pose = backend.state().finger_pose
        assert_within_limits(s, pose, prev, dt)
        prev = pose
        tgt = None if c is None else pt(c[:3], Rotation.from_euler("xyz", c[3:]), t)
        d = s.filter(tgt, pose, t)
        if d.pose is not None:
            assert not s.violations(d.pose)
            if last_cmd is not None:
                assert np.linalg.norm(d.pose.position - last_cmd.position) <= s.config.max_step + 1e-9
            last_cmd = d.pose
            backend.command(PoseTarget(d.pose, "prop", t))
    for _ in range(10):  # let it arrive at the last command
        backend.advance(DT)
        assert_within_limits(s, backend.state().finger_pose, None, DT)
