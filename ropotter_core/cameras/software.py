"""A pyrealsense2 ``software_device`` fed with ``CameraFrame`` images: the RealSense path without a camera.

Why: the only way to run librealsense's own syncer and ``rs.align`` here (no camera is connected) is a
software device. ``SoftwareCamera`` declares a depth sensor (z16) and a colour sensor (rgb8) with the
frame's intrinsics, identity depth-to-colour extrinsics, an exposure option on each sensor, and pushes
images in with a hardware timestamp; ``RealSenseCamera`` reads the resulting framesets through exactly
the code it uses for a real device. Nothing here decodes frames for the consumer.

The device clock starts at 0 ms on its first frame (as a camera's does at power-up) and may run
fast or slow by ``drift_ppm``, so clock mapping is exercised. librealsense's syncer pairs depth and
colour by timestamp and expects them ``1000 / fps`` ms apart: push at the declared ``fps``. The very
first pair comes out unpaired (the syncer does not yet know both streams), as with a real device.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ropotter_core.cameras.realsense import RealSenseConfig, _rs
from ropotter_core.types import CameraFrame, CameraIntrinsics


def _rs_intrinsics(K: CameraIntrinsics) -> Any:
    rs = _rs()
    i = rs.intrinsics()
    i.width, i.height = K.width, K.height
    i.fx, i.fy, i.ppx, i.ppy = K.fx, K.fy, K.cx, K.cy
    i.model = rs.distortion.none
    i.coeffs = [0.0] * 5
    return i


def _option_range(lo: float, hi: float, step: float, default: float) -> Any:
    # set fields by name: pyrealsense2 2.59's constructor stores step and default swapped
    r = _rs().option_range()
    r.min, r.max, r.step, r.default = lo, hi, step, default
    return r


class SoftwareStream:
    """What ``RealSenseCamera`` reads: the syncer's framesets and the device's sensors."""

    def __init__(self, camera: SoftwareCamera) -> None:
        self.serial = camera.serial
        self._camera = camera

    def poll(self) -> Any | None:
        if not self._camera.delivering:
            return None
        fs = self._camera.syncer.poll_for_frames()
        return fs if fs else None

    def sensors(self) -> dict[str, Any]:
        return {"depth": self._camera.depth_sensor, "color": self._camera.color_sensor}

    def close(self) -> None:
        self._camera.stop()


class SoftwareCamera:
    """One simulated RealSense: a software_device with depth + colour sensors and a syncer."""

    def __init__(
        self,
        serial: str,
        intrinsics: CameraIntrinsics,
        fps: int = 25,
        depth_units: float = 0.001,
        drift_ppm: float = 0.0,
        queue_size: int = 64,
    ) -> None:
        _rs()  # fail early with the install hint when pyrealsense2 is missing
        if not serial:
            raise ValueError("software camera serial must be non-empty")
        if fps <= 0 or not np.isfinite(depth_units) or depth_units <= 0:
            raise ValueError(f"software camera needs fps > 0 and depth_units > 0, got {fps}, {depth_units}")
        self.serial = serial
        self.intrinsics = intrinsics
        self.fps = int(fps)
        self.depth_units = float(depth_units)
        self.drift_ppm = float(drift_ppm)
        self.queue_size = queue_size
        self.delivering = True  # tests clear it to simulate a camera that goes silent
        self.open_count = 0
        self.fail_opens = 0  # tests set it to make the next opens fail (unplugged)
        self._build()

    def _build(self) -> None:
        rs = _rs()
        K = _rs_intrinsics(self.intrinsics)
        dev = rs.software_device()
        dev.register_info(rs.camera_info.serial_number, self.serial)
        dev.register_info(rs.camera_info.name, "RoPotter software D415")
        self.depth_sensor = dev.add_sensor("Depth")
        self.color_sensor = dev.add_sensor("Color")
        streams = {}
        # exposure ranges as a D415 reports them: depth in us, RGB in 100 us steps
        for kind, sensor, fmt, bpp, uid, exp_max, exp_default in (
            (rs.stream.depth, self.depth_sensor, rs.format.z16, 2, 0, 165000, 8500),
            (rs.stream.color, self.color_sensor, rs.format.rgb8, 3, 1, 10000, 166),
        ):
            vs = rs.video_stream()
            vs.type, vs.index, vs.uid = kind, 0, uid
            vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = (
                self.intrinsics.width,
                self.intrinsics.height,
                self.fps,
                bpp,
                fmt,
            )
            vs.intrinsics = K
            streams[kind] = sensor.add_video_stream(vs, True)
            sensor.add_option(rs.option.enable_auto_exposure, _option_range(0, 1, 1, 1), True)
            sensor.add_option(rs.option.exposure, _option_range(1, exp_max, 1, exp_default), True)
        self.depth_sensor.add_read_only_option(rs.option.depth_units, self.depth_units)
        ex = rs.extrinsics()
        ex.rotation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
        ex.translation = [0.0, 0.0, 0.0]
        streams[rs.stream.depth].register_extrinsics_to(streams[rs.stream.color], ex)
        dev.create_matcher(rs.matchers.default)
        self.device = dev
        self._profiles = {k: p.as_video_stream_profile() for k, p in streams.items()}
        self.syncer = rs.syncer(self.queue_size)
        self._started = False
        self._t0: float | None = None
        self._number = 0

    def start(self) -> None:
        if self._started:
            return
        rs = _rs()
        self.depth_sensor.open(self._profiles[rs.stream.depth])
        self.color_sensor.open(self._profiles[rs.stream.color])
        self.depth_sensor.start(self.syncer)
        self.color_sensor.start(self.syncer)
        self._started = True

    def stop(self) -> None:
        if not self._started:
            return
        for s in (self.color_sensor, self.depth_sensor):
            s.stop()
            s.close()
        self._started = False

    def power_cycle(self) -> None:
        """A fresh device (new clock from 0, new frame numbers), as after unplugging."""
        self.stop()
        self._build()

    def opener(self, serial: str, config: RealSenseConfig) -> SoftwareStream:
        """Use as ``RealSenseCamera(opener=...)``: opens (and reopens) this device."""
        if serial != self.serial:
            raise ValueError(f"software camera {self.serial} asked to open {serial}")
        if self.fail_opens > 0:
            self.fail_opens -= 1
            raise RuntimeError(f"camera {serial} not connected")
        if (config.width, config.height) != (self.intrinsics.width, self.intrinsics.height):
            raise ValueError(
                f"camera {serial} streams {self.intrinsics.width}x{self.intrinsics.height}, "
                f"asked for {config.width}x{config.height}"
            )
        if self.open_count:
            self.power_cycle()
        self.open_count += 1
        self.start()
        return SoftwareStream(self)

    def hw_ms(self, t: float) -> float:
        """This device's clock (ms) at cell time ``t``."""
        if self._t0 is None:
            self._t0 = t
        return (t - self._t0) * 1000.0 * (1.0 + self.drift_ppm * 1e-6)

    def push(self, frame: CameraFrame, hw_ms: float | None = None, frame_number: int | None = None) -> None:
        """Send a frame's depth and colour into the device, stamped with its hardware clock at ``frame.t``."""
        rs = _rs()
        if not self._started:
            raise RuntimeError(f"software camera {self.serial} is not started (open it first)")
        K = self.intrinsics
        if frame.depth.shape != (K.height, K.width) or frame.color.shape != (K.height, K.width, 3):
            raise ValueError(
                f"frame {frame.depth.shape}/{frame.color.shape} does not match camera {K.width}x{K.height}"
            )
        depth = frame.depth
        if not np.isclose(frame.depth_scale, self.depth_units):
            depth = np.clip(np.rint(depth * (frame.depth_scale / self.depth_units)), 0, 65535)
        depth = np.ascontiguousarray(depth, dtype=np.uint16)
        color = np.ascontiguousarray(frame.color, dtype=np.uint8)
        ts = self.hw_ms(frame.t) if hw_ms is None else float(hw_ms)
        n = self._number if frame_number is None else int(frame_number)
        self._number = n + 1
        for sensor, kind, pixels, bpp in (
            (self.depth_sensor, rs.stream.depth, depth, 2),
            (self.color_sensor, rs.stream.color, color, 3),
        ):
            f = rs.software_video_frame()
            f.pixels = pixels
            f.bpp = bpp
            f.stride = bpp * K.width
            f.timestamp = ts
            f.domain = rs.timestamp_domain.hardware_clock
            f.frame_number = n
            f.profile = self._profiles[kind]
            if kind == rs.stream.depth:
                f.depth_units = self.depth_units
            sensor.on_video_frame(f)
