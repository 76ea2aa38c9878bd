"""RealSense source through pyrealsense2 itself: a software_device carries the frames, librealsense's
syncer pairs them and rs.align aligns them, and our source reads them like a real camera's."""

from __future__ import annotations

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2")

from ropotter_core.cameras.calibration import Calibration, CameraCalibration  # noqa: E402
from ropotter_core.cameras.clock import ClockConfig, ClockSync  # noqa: E402
from ropotter_core.cameras.realsense import (  # noqa: E402
    CameraNotFoundError,
    RealSenseCamera,
    RealSenseConfig,
    RealSenseSource,
    list_devices,
    resolve_serials,
)
from ropotter_core.cameras.software import SoftwareCamera  # noqa: E402
from ropotter_core.types import CameraFrame, CameraIntrinsics, CameraSource  # noqa: E402

K = CameraIntrinsics(96, 72, 90.0, 90.0, 48.0, 36.0)
FPS = 25
DT = 1.0 / FPS


def scene_frame(k: int, t: float, scale: float = 0.0001) -> CameraFrame:
    """A smooth tilted plane with a bump and a hole, and a colour pattern that changes each frame."""
    u, v = np.meshgrid(np.arange(K.width), np.arange(K.height))
    z = 0.45 + 0.0006 * u + 0.0003 * v - 0.04 * (((u - 50) ** 2 + (v - 30) ** 2) < 12**2)
    depth = np.rint(z / scale).astype(np.uint16)
    depth[:5] = 0  # no return
    color = np.stack([(u * 2 + k) % 256, (v * 3) % 256, np.full_like(u, 40 + k)], axis=-1).astype(np.uint8)
    return CameraFrame("sim", depth, scale, color, K, np.eye(4), t, k)


def make_camera(
    serial: str = "SW0001", drift_ppm: float = 0.0, **cfg
) -> tuple[SoftwareCamera, RealSenseCamera]:
    sw = SoftwareCamera(serial, K, fps=FPS, depth_units=0.0001, drift_ppm=drift_ppm)
    cam = RealSenseCamera(serial, sw.opener, RealSenseConfig(width=K.width, height=K.height, fps=FPS, **cfg))
    cam.open()
    return sw, cam


def run_frames(sw, cam, n, t0=10.0, latency=0.002):
    sent, got = [], []
    for k in range(n):
        f = scene_frame(k, t0 + k * DT)
        sw.push(f)
        sent.append(f)
        got.extend(cam.poll(f.t + latency))
    return sent, got


def test_no_camera_connected_lists_devices_found():
    found = list_devices()
    assert found == []  # no RealSense on this machine
    with pytest.raises(CameraNotFoundError, match=r"no RealSense camera connected \(devices found: none\)"):
        RealSenseSource.open(["123456"])
    with pytest.raises(CameraNotFoundError, match="devices found: none"):
        resolve_serials(None, found)


def test_missing_serial_lists_the_devices_found():
    found = [("111", "Intel RealSense D415"), ("222", "Intel RealSense D415")]
    assert resolve_serials(None, found) == ["111", "222"]
    assert resolve_serials(["222"], found) == ["222"]
    with pytest.raises(CameraNotFoundError) as e:
        resolve_serials(["111", "999"], found)
    msg = str(e.value)
    assert "['999']" in msg and "111 (Intel RealSense D415)" in msg and "222 (Intel RealSense D415)" in msg


def test_software_device_frames_come_back_aligned_and_stamped():
    sw, cam = make_camera()
    sent, got = run_frames(sw, cam, 8)
    # the syncer cannot pair the very first frames (it does not know both streams yet): dropped, flagged
    h = cam.health()
    assert h.incomplete >= 1 and h.frames == len(got) >= 6
    assert h.timestamp_domain == "hardware_clock" and h.connected
    by_index = {f.index: f for f in sent}
    for f in got:
        src = by_index[f.index]
        assert f.camera_id == "SW0001"
        assert f.depth.dtype == np.uint16 and f.color.dtype == np.uint8
        assert f.intrinsics == K
        np.testing.assert_array_equal(f.color, src.color)
        assert f.depth_scale == pytest.approx(0.0001, rel=1e-6)
        # rs.align re-projects every pixel; with identical intrinsics it keeps values, leaving a few
        # holes and, rarely, a neighbour's value where rounded pixel footprints overlap
        valid = (f.depth > 0) & (src.depth > 0)
        assert valid.sum() > 0.9 * (src.depth > 0).sum()
        assert np.mean(f.depth[valid] == src.depth[valid]) > 0.99
        assert np.mean(f.depth[src.depth == 0] > 0) < 0.02  # no-return stays no-return
        # hardware clock -> cell clock: the offset comes from the first frames (2 ms transport latency)
        assert f.t == pytest.approx(src.t + 0.002, abs=1e-6)
    assert [f.index for f in got] == sorted(f.index for f in got)
    pts, cols = got[-1].to_points()
    assert len(pts) == len(cols) == (got[-1].depth > 0).sum()


def test_points_land_in_the_wheel_frame_through_the_calibration():
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down from 0.6 m
    T[:3, 3] = [0.0, 0.0, 0.6]
    cal = Calibration((CameraCalibration("SW0001", T),), {"green": np.array([1.0, 0, 0])})
    sw = SoftwareCamera("SW0001", K, fps=FPS, depth_units=0.0001)
    src = RealSenseSource.open(
        ["SW0001"], cal, RealSenseConfig(width=96, height=72, fps=FPS), opener=sw.opener
    )
    assert isinstance(src, CameraSource)
    frames = []
    for k in range(4):
        f = scene_frame(k, k * DT)
        sw.push(f)
        frames += src.frames(f.t)
    f = frames[-1]
    np.testing.assert_array_equal(f.T_W_C, T)
    pw, _ = f.to_points()
    pc, _ = CameraFrame(**{**f.__dict__, "T_W_C": np.eye(4)}).to_points()
    np.testing.assert_allclose(pw, pc @ T[:3, :3].T + T[:3, 3])
    assert pw[:, 2].max() < 0.6 - 0.3  # the plane lies below the camera in W
    src.close()


def test_calibration_for_other_serials_is_refused_with_both_lists():
    cal = Calibration((CameraCalibration("AAA", np.eye(4)), CameraCalibration("BBB", np.eye(4))), {})
    sw = SoftwareCamera("CCC", K, fps=FPS)
    with pytest.raises(ValueError) as e:
        RealSenseSource.open(["CCC"], cal, RealSenseConfig(width=96, height=72, fps=FPS), opener=sw.opener)
    assert "['AAA', 'BBB']" in str(e.value) and "['CCC']" in str(e.value)
    assert sw.open_count == 0  # refused before any device was touched


def test_frame_number_gaps_are_counted_as_missing_not_filled():
    sw, cam = make_camera()
    got = []
    for k in list(range(5)) + list(range(8, 12)):  # frames 5..7 never sent
        f = scene_frame(k, 1.0 + k * DT)
        sw.push(f, frame_number=k)
        got += cam.poll(f.t)
    assert [f.index for f in got if f.index >= 4] == [4, 8, 9, 10, 11]
    h = cam.health()
    assert h.missing == 3 and any("3 frame(s) missing before frame 8" in p for p in h.problems)


def test_out_of_order_and_bad_timestamps_are_rejected_and_stream_continues():
    sw, cam = make_camera()
    got = []
    for k in range(6):
        f = scene_frame(k, 2.0 + k * DT)
        sw.push(f)
        got += cam.poll(f.t)
    last = got[-1]
    # a frame whose hardware stamp goes backwards, then one that is not a number: dropped, flagged
    for k, hw in ((6, sw.hw_ms(2.0 + 2 * DT)), (7, float("nan"))):
        got_bad = []
        sw.push(scene_frame(k, 2.0 + k * DT), hw_ms=hw)
        got_bad += cam.poll(2.0 + k * DT)
        assert all(f.index not in (6, 7) for f in got_bad)
    after = []
    for k in range(8, 14):
        f = scene_frame(k, 2.0 + k * DT)
        sw.push(f)
        after += cam.poll(f.t)
    assert after and all(f.t > last.t for f in after)
    assert np.all(np.diff([f.t for f in after]) > 0)
    h = cam.health()
    assert h.rejected + h.incomplete >= 2  # librealsense's syncer may already unpair the bad ones
    assert h.frames == len(got) + len(after)


def test_a_camera_that_stops_is_reported_and_reconnected():
    sw, cam = make_camera()
    _, got = run_frames(sw, cam, 5, t0=0.0)
    t = 5 * DT
    sw.delivering = False  # the camera goes silent
    sw.fail_opens = 1  # and the first reopen fails (cable out)
    while t < 1.5:
        assert cam.poll(t) == []
        t += DT
    h = cam.health()
    assert any("stopped delivering" in p for p in h.problems)
    assert any("reconnect failed" in p for p in h.problems)
    assert h.missing >= int((1.0 - 0.1) * FPS)
    while t < 4.5 and not cam.connected:
        cam.poll(t)
        t += DT
    h = cam.health()
    assert cam.connected and h.reconnects == 1
    sw.delivering = True  # the reconnected device restarts its clock and frame numbers
    _, after = run_frames(sw, cam, 6, t0=t)
    assert after and after[0].t >= t
    assert cam.health().frames == len(got) + len(after)


def test_exposure_is_set_on_the_sensors_and_bad_values_refused():
    sw, cam = make_camera(color_exposure_us=1000.0)
    assert cam.exposure() == {"depth": None, "color": 1000.0}
    cam.set_exposure(color_us=500.0, depth_us=3000.0)
    assert cam.exposure() == {"depth": 3000.0, "color": 500.0}
    assert sw.color_sensor.get_option(rs.option.exposure) == 5.0  # RGB exposure counts 100 us steps
    with pytest.raises(ValueError, match="color exposure 5e\\+06 us outside"):
        cam.set_exposure(color_us=5e6)
    assert cam.exposure() == {"depth": 3000.0, "color": 500.0} and cam.config.color_exposure_us == 500.0
    with pytest.raises(ValueError, match="depth_exposure_us"):
        cam.set_exposure(depth_us=-1.0)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"fps": 0}, "fps"),
        ({"width": 12.5}, "width"),
        ({"depth_units": 0.0}, "depth_units"),
        ({"color_exposure_us": float("nan")}, "color_exposure_us"),
    ],
)
def test_config_rejects_bad_values(kw, match):
    with pytest.raises(ValueError, match=match):
        RealSenseConfig(**kw)


def test_clock_offset_from_first_frames_and_drift_tracked():
    rng = np.random.default_rng(3)
    drift = 80e-6  # the camera's crystal runs 80 ppm fast
    clock = ClockSync(ClockConfig(bucket_s=1.0))
    errs = []
    for k in range(60 * FPS):
        t = 100.0 + k * DT
        hw = (t - 100.0) * (1 + drift) + 7.0
        recv = t + 0.004 + rng.exponential(0.006)  # latency >= 4 ms, sometimes much more
        errs.append(clock.observe(hw, recv) - t)
    errs = np.array(errs)
    # the constant 4 ms minimum latency is unobservable; everything else is removed
    assert abs(np.median(errs[-250:]) - 0.004) < 0.0015
    assert abs(clock.drift * 1e6 + 80) < 10  # cell runs slower than the camera: -80 ppm
    assert np.all(np.abs(errs[FPS * 10 :] - 0.004) < 0.003)
    assert np.all(np.diff(errs[FPS * 10 :]) > -0.003)


def test_clock_rejects_backward_and_non_finite_stamps_without_state_change():
    clock = ClockSync()
    clock.observe(1.0, 5.0)
    for hw in (0.5, 1.0, float("inf"), 100.0):
        assert clock.check(hw)
        with pytest.raises(ValueError):
            clock.observe(hw, 6.0)
    assert clock.last_hw == 1.0 and clock.map(1.04) == pytest.approx(5.04)
    with pytest.raises(ValueError, match="n_init"):
        ClockConfig(n_init=0)


def test_two_cameras_come_out_in_time_order_despite_late_delivery():
    cfg = RealSenseConfig(width=K.width, height=K.height, fps=FPS)
    a = SoftwareCamera("AAA", K, fps=FPS, depth_units=0.0001)
    b = SoftwareCamera("BBB", K, fps=FPS, depth_units=0.0001)
    openers = {"AAA": a.opener, "BBB": b.opener}
    src = RealSenseSource.open(["AAA", "BBB"], None, cfg, opener=lambda s, c: openers[s](s, c))
    out, pending_b = [], []
    for k in range(40):
        t = 3.0 + k * DT
        a.push(scene_frame(k, t))
        pending_b.append(scene_frame(k, t))
        if k < 5 or k % 4 == 3:  # B's USB delivers in bursts: three frames at once, late
            for f in pending_b:
                b.push(f)
            pending_b = []
        out += src.frames(t)
    ts = [f.t for f in out]
    assert ts == sorted(ts)
    got = {(f.camera_id, f.index) for f in out}
    assert {i for c, i in got if c == "BBB"} >= set(range(2, 36))  # none lost, pairing aside
    assert {i for c, i in got if c == "AAA"} >= set(range(2, 36))
    src.close()


def test_a_device_clock_that_restarts_is_resynchronised_after_a_few_frames():
    sw, cam = make_camera()
    got = []
    for k in range(8):
        f = scene_frame(k, 5.0 + k * DT)
        sw.push(f)
        got += cam.poll(f.t)
    # firmware reset: the hardware clock and the frame numbers start again from 0
    after = []
    for j in range(10):
        f = scene_frame(100 + j, 5.0 + (8 + j) * DT)
        sw.push(f, hw_ms=j * 1000.0 / FPS, frame_number=j)
        after += cam.poll(f.t)
    h = cam.health()
    assert any("resynchronised" in p for p in h.problems)
    n_dropped = cam.config.resync_after - 1
    assert h.rejected >= n_dropped
    assert after and after[0].t > got[-1].t
    assert [f.t for f in after] == sorted(f.t for f in after)
    assert after[-1].t == pytest.approx(5.0 + 17 * DT, abs=0.01)  # back on the cell's clock


def test_clock_drift_is_tracked_through_the_device():
    """A camera crystal 300 ppm fast: untracked, frame times would be 6 ms off after 20 s."""
    sw, cam = make_camera(drift_ppm=300.0)
    rng = np.random.default_rng(5)
    err = []
    small = scene_frame(0, 0.0)
    for k in range(int(20 * FPS)):
        t = 50.0 + k * DT
        sw.push(CameraFrame("sim", small.depth, small.depth_scale, small.color, K, np.eye(4), t, k))
        for f in cam.poll(t + 0.002 + rng.exponential(0.004)):
            err.append(f.t - (50.0 + f.index * DT))
    err = np.array(err)
    assert len(err) > 480
    assert np.all(np.abs(err[-100:] - 0.002) < 0.0012)
    assert cam.health().drift_ppm == pytest.approx(-300, abs=30)
