"""The cell: time, wheel, frames at the cameras' rate, bad input, reset."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ropotter_core.cell import Cell, CellConfig, ClayConfig, DepthNoise, bowl_trajectory, default_cameras
from ropotter_core.types import Pose


@pytest.fixture()
def cell():
    return Cell(CellConfig(cameras=tuple(default_cameras(noise=DepthNoise(enabled=False)))))


def test_step_advances_wheel_and_renders_at_25_hz(cell):
    ticks = [cell.step(0.04) for _ in range(5)]
    assert cell.t == pytest.approx(0.2)
    assert cell.wheel_angle == pytest.approx(2 * np.pi * 3.0 * 0.2)
    for k, tick in enumerate(ticks, start=1):
        assert [f.camera_id for f in tick.frames] == ["top", "side"]
        assert all(f.t == pytest.approx(k / 25) and f.index == k for f in tick.frames)
        assert tick.wheel_angle == pytest.approx(2 * np.pi * 3.0 * k * 0.04)


def test_frames_follow_the_camera_clock_not_the_tick(cell):
    n = [len(cell.step(0.01).frames) for _ in range(8)]
    assert n == [0, 0, 0, 2, 0, 0, 0, 2]
    tick = cell.step(0.1)  # (0.08, 0.18]: frames 3 and 4 are due; only the newest is rendered
    assert [f.index for f in tick.frames] == [4, 4]
    assert tick.frames[0].t == pytest.approx(0.16)
    assert tick.wheel_angle == pytest.approx(2 * np.pi * 3.0 * 0.18)


def test_finger_moves_and_carves(cell):
    v0 = cell.clay_state().volume
    cell.step(0.04, Pose(np.array([0.0, 0.0, 0.06])))
    for z in np.linspace(0.06, 0.02, 30):
        tick = cell.step(0.04, Pose(np.array([0.0, 0.0, z])))
    assert tick.finger_pose is cell.finger_pose
    assert tick.clay.opening_diameter > 0.014
    assert tick.clay.volume == pytest.approx(v0, rel=1e-9)
    cell.step(0.04)  # None: the finger stays
    assert cell.finger_pose.position[2] == pytest.approx(0.02)
    cell.park_finger()
    assert cell.finger_pose is None


def _snapshot(cell):
    return (
        cell.t,
        cell.clay.version,
        cell.finger_pose,
        cell.clay_state().profile.copy(),
        dict(cell._next_frame),
    )


def _same(a, b):
    assert a[0] == b[0] and a[1] == b[1] and a[2] is b[2] and a[4] == b[4]
    np.testing.assert_array_equal(a[3], b[3])


def test_bad_input_is_rejected_and_state_is_unchanged(cell):
    cell.step(0.04, Pose(np.array([0.0, 0.0, 0.06])))
    before = _snapshot(cell)
    with pytest.raises(ValueError, match="below the wheel"):
        cell.step(0.04, Pose(np.array([0.0, 0.0, 0.005])))
    with pytest.raises(ValueError, match="finite"):
        Pose(np.array([np.nan, 0.0, 0.05]))
    with pytest.raises(ValueError, match="finite"):
        Pose(np.array([0.0, np.inf, 0.05]))
    with pytest.raises(ValueError, match="dt"):
        cell.step(0.0)
    with pytest.raises(ValueError, match="dt"):
        cell.step(float("nan"))
    with pytest.raises(ValueError, match="mass_kg"):
        cell.reset(mass_kg=0.0)
    with pytest.raises(ValueError, match="mass_kg"):
        cell.reset(mass_kg=-0.3)
    with pytest.raises(ValueError, match="max_height|fit"):
        cell.reset(mass_kg=20.0)
    with pytest.raises(ValueError, match="shape"):
        cell.reset(shape="teapot")
    _same(before, _snapshot(cell))


def test_lump_that_does_not_fit_the_wheel():
    with pytest.raises(ValueError, match="fit the wheel"):
        Cell(CellConfig(clay=ClayConfig(lump_radius=0.2)))


def test_reset(cell):
    cell.step(0.04, Pose(np.array([0.0, 0.0, 0.06])))
    cell.step(0.04, Pose(np.array([0.0, 0.0, 0.03])))
    cell.reset(mass_kg=0.25, shape="frustum", seed=3)
    assert cell.t == 0.0 and cell.finger_pose is None
    assert cell.clay_state().volume == pytest.approx(0.25 / 1900.0, rel=1e-12)
    assert cell.config.clay.shape == "frustum" and cell.config.seed == 3
    assert [f.index for f in cell.step(0.04).frames] == [1, 1]


def test_tick_is_frozen_and_render_frames_is_now(cell):
    tick = cell.step(0.04)
    with pytest.raises(dataclasses.FrozenInstanceError):
        tick.t = 1.0
    frames = cell.render_frames()
    assert [f.camera_id for f in frames] == ["top", "side"]
    assert all(f.t == cell.t for f in frames)


def test_same_seed_same_frames():
    def run(seed):
        c = Cell(CellConfig(seed=seed))
        traj = bowl_trajectory("wide", c.config.clay, c.config.finger)
        for i in range(1, 40):
            tick = c.step(0.04, traj(2.0 + i * 0.25))
        return tick.frames[0].depth, tick.clay.profile

    (d1, p1), (d2, p2), (d3, _) = run(1), run(1), run(2)
    np.testing.assert_array_equal(d1, d2)
    np.testing.assert_array_equal(p1, p2)
    assert not np.array_equal(d1, d3)
