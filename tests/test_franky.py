"""FrankyBackend against an embedded franky-sim (real libfranka protocol, MuJoCo FR3).

Checks: commanded finger poses are reached within 2 mm; 25 Hz commands move the arm smoothly; a reflex
and a lost connection are reported in the state and recovered without a crash; our FK agrees with
franky's own O_T_EE; a short random-input run through the safety layer stays inside the limits.
"""

import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

franky = pytest.importorskip("franky")
pytest.importorskip("franky_sim")

from ropotter_core.control.safety import SafetyLayer, tilt_of  # noqa: E402
from ropotter_core.robot.franky_backend import FrankyBackend  # noqa: E402
from ropotter_core.robot.franky_sim_server import EmbeddedFrankySim  # noqa: E402
from ropotter_core.robot.kinematics import FR3Kinematics  # noqa: E402
from ropotter_core.types import Pose, PoseTarget, RobotBackend  # noqa: E402

PERIOD = 0.04


@pytest.fixture(scope="module")
def kin():
    return FR3Kinematics()


@pytest.fixture(scope="module")
def sim():
    s = EmbeddedFrankySim()
    s.start()
    yield s
    s.stop()


@pytest.fixture(scope="module")
def backend(sim, kin):
    b = FrankyBackend(sim.hostname, kin, relative_dynamics_factor=0.3)
    yield b
    b.close()


def wait_until(backend, goal, tol=0.002, timeout=6.0):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        backend.advance(0.0)
        e = np.linalg.norm(backend.state().finger_pose.position - goal)
        if e < tol:
            return e
        time.sleep(0.02)
    return np.linalg.norm(backend.state().finger_pose.position - goal)


def test_is_a_backend_and_fk_matches_franky(backend, kin):
    assert isinstance(backend, RobotBackend)
    s = backend.state()
    assert s.ok and s.q.shape == (7,)
    st = backend.robot.state
    O_T_EE = np.array(st.O_T_EE.matrix)
    F_T_EE = np.array(st.F_T_EE.matrix)
    flange_B = O_T_EE @ np.linalg.inv(F_T_EE)
    assert np.allclose(kin.flange_pose_base(np.array(st.q)).matrix(), flange_B, atol=1e-4)


@pytest.mark.parametrize("goal", [[0.03, -0.04, 0.09], [-0.05, 0.05, 0.05]])
def test_commanded_poses_are_reached_within_2_mm(backend, goal):
    goal = np.array(goal)
    backend.command(PoseTarget(Pose(goal), "test", 0.0))
    err = wait_until(backend, goal)
    assert err < 0.002, f"{err * 1e3:.2f} mm off"
    s = backend.state()
    assert s.ok and np.degrees(tilt_of(s.finger_pose)) < 1.0


def test_25_hz_commands_move_the_arm_smoothly(backend):
    start = np.array([0.0, 0.0, 0.08])
    backend.command(PoseTarget(Pose(start), "test", 0.0))
    wait_until(backend, start, tol=3e-4)  # settled, not just passing through (franky-sim's PD overshoots)
    time.sleep(0.3)
    pos, t_next = [], time.monotonic()
    n = 50
    for k in range(n):  # a 2 s, 30 mm sweep in x at 25 Hz
        p = start + np.array([0.03 * k / (n - 1), 0.0, 0.0])
        backend.command(PoseTarget(Pose(p), "test", 0.0))
        t_next += PERIOD
        time.sleep(max(0.0, t_next - time.monotonic()))
        backend.advance(PERIOD)
        pos.append(backend.state().finger_pose.position)
    pos = np.array(pos)
    v = np.diff(pos[:, 0]) / PERIOD
    mid = v[10:-5]
    assert backend.state().ok
    # franky blends each preempting motion into the running one: the finger only ever moves forward,
    # stays on the line, and does not stop and restart between commands (how fast it keeps up depends
    # on how fast franky-sim's 1 kHz thread runs on a loaded machine, so speed is not asserted)
    assert np.all(mid > -0.001), f"the arm moved backwards: {np.round(mid * 1e3, 1)}"
    stops = np.sum((mid[:-1] < 1e-4) & (mid[1:] > 1e-3))
    assert stops <= 2, f"stop-and-go between 25 Hz commands: {np.round(mid * 1e3, 1)} mm/s"
    # off-line error while moving: joint-space blending plus franky-sim's PD tracking lag (a few mm at
    # 20 mm/s); the end pose is then reached within 2 mm
    assert np.abs(pos[:, 1:] - start[1:]).max() < 0.006
    assert wait_until(backend, start + [0.03, 0, 0]) < 0.002


def test_reflex_is_reported_and_recovered(backend, sim):
    goal = np.array([0.05, 0.0, 0.10])
    backend.command(PoseTarget(Pose(np.array([-0.05, 0.0, 0.10])), "test", 0.0))
    wait_until(backend, np.array([-0.05, 0.0, 0.10]))
    backend.command(PoseTarget(Pose(goal), "test", 0.0))
    time.sleep(0.1)
    assert sim.inject_reflex(timeout=4.0)
    t_end = time.monotonic() + 2.0
    while backend.state().ok and time.monotonic() < t_end:
        backend.advance(PERIOD)
        time.sleep(0.01)
    s = backend.state()
    assert not s.ok and "reflex" in s.error
    d0 = np.linalg.norm(s.finger_pose.position - goal)
    backend.command(PoseTarget(Pose(goal), "test", 0.0))  # refused while in error
    time.sleep(0.3)
    d1 = np.linalg.norm(backend.state().finger_pose.position - goal)
    assert d1 > d0 - 0.005 and d1 > 0.01  # the arm settles where the reflex stopped it, no further
    assert backend.recover()
    assert backend.state().ok
    backend.command(PoseTarget(Pose(goal), "test", 0.0))
    assert wait_until(backend, goal) < 0.002


_raw = st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-0.2, 0.4),
                 st.floats(-3.2, 3.2), st.floats(-3.2, 3.2), st.floats(-3.2, 3.2))


@settings(max_examples=3, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.lists(st.one_of(st.none(), _raw), min_size=10, max_size=20))
def test_property_random_inputs_through_safety_stay_in_limits(backend, kin, seq):
    """Short (franky-sim runs in real time): random targets at 25 Hz, the measured finger stays inside."""
    s = SafetyLayer(finger=kin.finger)
    t0 = time.monotonic()
    t_next = t0
    for c in seq:
        stt = backend.state()
        assert stt.ok, stt.error
        assert not s.violations(stt.finger_pose, tol=5e-4), s.violations(stt.finger_pose, tol=5e-4)
        tgt = None if c is None else PoseTarget(
            Pose.from_rotation(np.array(c[:3]), Rotation.from_euler("xyz", c[3:])), "random", 0.0)
        d = s.filter(tgt, stt.finger_pose, time.monotonic() - t0)
        if d.pose is not None:
            assert not s.violations(d.pose)
            backend.command(PoseTarget(d.pose, "random", 0.0))
        t_next += PERIOD
        time.sleep(max(0.0, t_next - time.monotonic()))
        backend.advance(PERIOD)
    time.sleep(0.3)
    assert not s.violations(backend.state().finger_pose, tol=5e-4)


def test_lost_connection_is_reported_and_recovered(kin):
    sim = EmbeddedFrankySim()
    sim.start()
    b = FrankyBackend(sim.hostname, kin, relative_dynamics_factor=0.3)
    try:
        goal = np.array([0.0, 0.02, 0.09])
        b.command(PoseTarget(Pose(goal), "test", 0.0))
        time.sleep(0.2)
        q_last = b.state().q
        sim.stop()
        t_end = time.monotonic() + 3.0
        while b.state().ok and time.monotonic() < t_end:
            b.advance(PERIOD)
            time.sleep(0.02)
        s = b.state()
        assert not s.ok and "connection lost" in s.error
        assert np.allclose(s.q, q_last, atol=0.05)  # the last known joints, not garbage
        b.command(PoseTarget(Pose(goal), "test", 0.0))  # refused, no exception
        assert not b.recover()  # nothing to reconnect to yet: reported, not raised
        sim2 = EmbeddedFrankySim(s.q)
        sim2.start()
        try:
            assert b.recover(), b.error
            assert b.state().ok
            b.command(PoseTarget(Pose(goal), "test", 0.0))
            assert wait_until(b, goal) < 0.002
        finally:
            b.close()
            sim2.stop()
    finally:
        sim.stop()
