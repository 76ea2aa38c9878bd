"""Calibration maths on synthetic marker tracks: plane + circle fit, phase, save/load by serial."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ropotter_core.cameras.calibration import (
    Calibration,
    CameraCalibration,
    MarkerObservation,
    calibrate_camera,
    combine,
    fit_circle_2d,
    fit_plane,
)

RPS = 3.0
FPS = 25.0


def pose(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def camera_looking_at_wheel(eye) -> np.ndarray:
    """OpenCV camera at ``eye`` (W) looking at the wheel centre."""
    eye = np.asarray(eye, float)
    z = -eye / np.linalg.norm(eye)
    x = np.cross(z, [0, 0, 1.0]) if abs(z[2]) < 0.99 else np.array([1.0, 0, 0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = eye
    return T


def tracks(T_R_W, serial="A", seconds=2.0, noise=0.001, occlude=0.2, seed=0, phase0=0.0):
    """Marker centroids as a camera reporting frame R would see them; True wheel angle = phase0 + w t."""
    rng = np.random.default_rng(seed)
    obs = []
    for k in range(int(seconds * FPS)):
        t = k / FPS
        th = phase0 + 2 * np.pi * RPS * t
        for name, off, r in (("green", 0.0, 0.13), ("blue", np.pi, 0.131)):
            if rng.random() < occlude:
                continue
            pw = np.array([r * np.cos(th + off), r * np.sin(th + off), 0.0]) + rng.normal(0, noise, 3)
            obs.append(MarkerObservation(serial, t, name, T_R_W[:3, :3] @ pw + T_R_W[:3, 3]))
    return obs


def axis_errors(T_est, T_true):
    """(origin distance from the true axis / origin, m; axis angle, deg) of the wheel frame seen from the camera."""
    W_in_C_est = np.linalg.inv(T_est)  # T_C_W
    W_in_C_true = np.linalg.inv(T_true)
    d = np.linalg.norm(W_in_C_est[:3, 3] - W_in_C_true[:3, 3])
    cosang = np.clip(W_in_C_est[:3, 2] @ W_in_C_true[:3, 2], -1, 1)
    return d, np.degrees(np.arccos(cosang))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_true_pose_from_perturbed_extrinsics(seed):
    rng = np.random.default_rng(seed)
    T_W_C = camera_looking_at_wheel([0.05, -0.45, 0.35])
    T_R_W = pose(rng.normal(0, 0.08, 3), rng.normal(0, 0.02, 3))  # the reported frame is off by this
    T_R_C = T_R_W @ T_W_C
    cal, fit = calibrate_camera("A", tracks(T_R_W, seed=seed), T_R_C, t_ref=0.0)
    d, ang = axis_errors(cal.T_W_C, T_W_C)
    assert d < 0.001 and ang < 0.5
    # x points to green at t_ref, so the whole pose matches, in-plane rotation included
    R_err = Rotation.from_matrix(cal.T_W_C[:3, :3] @ T_W_C[:3, :3].T).magnitude()
    assert np.degrees(R_err) < 0.5
    assert fit.omega == pytest.approx(2 * np.pi * RPS, rel=1e-3)
    assert fit.radii["green"] == pytest.approx(0.13, abs=5e-4) and fit.radii["blue"] == pytest.approx(
        0.131, abs=5e-4
    )
    assert abs(abs(fit.marker_phase["blue"]) - np.pi) < np.radians(0.5)
    assert fit.rms_m < 0.003


def test_two_cameras_agree_on_the_reference_direction():
    T_R_W = pose([0.03, -0.02, 0.4], [0.01, 0.0, -0.01])
    cams = []
    for serial, eye, seed in (("TOP", [0.0, -0.1, 0.6], 3), ("SIDE", [0.5, 0.1, 0.25], 4)):
        T_W_C = camera_looking_at_wheel(eye)
        cal, _ = calibrate_camera(
            serial, tracks(T_R_W, serial, seed=seed, phase0=0.7), T_R_W @ T_W_C, t_ref=0.0
        )
        cams.append((cal, T_W_C))
    # with the wheel at 0.7 rad at t_ref, both recovered frames are the true W turned by 0.7 rad
    Rz = pose([0, 0, 0.7], [0, 0, 0])
    for cal, T_W_C in cams:
        np.testing.assert_allclose(cal.T_W_C, np.linalg.inv(Rz) @ T_W_C, atol=2e-3)
    both = combine([c for c, _ in cams], t_ref=0.0, source="test")
    np.testing.assert_allclose(both.reference_directions["green"], [1, 0, 0], atol=1e-9)
    assert both.reference_directions["blue"][0] == pytest.approx(-1.0, abs=1e-4)


def test_plane_and_circle_fits():
    th = np.linspace(0, 2 * np.pi, 20, endpoint=False)
    xy = np.column_stack([0.1 + 0.2 * np.cos(th), -0.3 + 0.2 * np.sin(th)])
    c, r = fit_circle_2d(xy)
    np.testing.assert_allclose(c, [0.1, -0.3], atol=1e-12)
    assert r == pytest.approx(0.2)
    P = np.column_stack([xy, np.zeros(20)]) @ Rotation.from_rotvec([0.3, 0, 0]).as_matrix().T
    _, n, rms = fit_plane(P)
    assert abs(n @ Rotation.from_rotvec([0.3, 0, 0]).apply([0, 0, 1])) == pytest.approx(1.0)
    assert rms < 1e-12
    with pytest.raises(ValueError, match="collinear"):
        fit_plane(np.column_stack([np.arange(5.0), np.zeros(5), np.zeros(5)]))
    with pytest.raises(ValueError, match="at least 3"):
        fit_circle_2d(xy[:2])


def test_bad_tracks_are_refused():
    T = np.eye(4)
    with pytest.raises(ValueError, match="at least 6"):
        calibrate_camera("A", tracks(T, seconds=0.08, occlude=0.0), T)
    only_blue = [o for o in tracks(T) if o.marker == "blue"]
    with pytest.raises(ValueError, match="green marker was never seen"):
        calibrate_camera("A", only_blue, T)
    with pytest.raises(ValueError, match="marker must be one of"):
        MarkerObservation("A", 0.0, "red", np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        MarkerObservation("A", 0.0, "green", np.array([np.nan, 0, 0]))


def test_save_load_round_trip_and_serial_check(tmp_path):
    cal = Calibration(
        (
            CameraCalibration("111", pose([0.1, 0.2, 0.3], [0.1, 0.2, 0.5]), rms_m=0.001, n_points=80),
            CameraCalibration("222", pose([1.0, 0, 0], [0.4, 0, 0.2])),
        ),
        {"green": np.array([1.0, 0, 0]), "blue": np.array([-1.0, 0, 0])},
        t_ref=1.5,
        source="sim",
    )
    path = cal.save(tmp_path / "cal.json")
    d = json.loads(path.read_text())
    assert d["serials"] == ["111", "222"]
    back = Calibration.load(path, serials=["222", "111"])
    for a, b in zip(cal.cameras, back.cameras, strict=True):
        assert a.serial == b.serial
        np.testing.assert_allclose(a.T_W_C, b.T_W_C, atol=1e-15)
    assert back.t_ref == 1.5 and back.source == "sim"
    np.testing.assert_allclose(back.T_W_C("222"), cal.T_W_C("222"))
    with pytest.raises(ValueError) as e:
        Calibration.load(path, serials=["111", "333"])
    assert "['111', '222']" in str(e.value) and "['111', '333']" in str(e.value)
    with pytest.raises(FileNotFoundError):
        Calibration.load(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        Calibration.load(tmp_path / "bad.json")
    (tmp_path / "old.json").write_text(json.dumps({"version": 99}))
    with pytest.raises(ValueError, match="not a RoPotter calibration"):
        Calibration.load(tmp_path / "old.json")
    with pytest.raises(ValueError, match="proper rotation"):
        CameraCalibration("x", np.diag([1.0, 1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="twice"):
        Calibration((CameraCalibration("x", np.eye(4)), CameraCalibration("x", np.eye(4))), {})
