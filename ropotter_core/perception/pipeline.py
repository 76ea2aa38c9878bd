"""The perception pipeline, one camera frame at a time: what the console, recorder and replay call.

Per frame (``Perception.process(frame, finger_pose)``): back-project the depth image into W, find the
markers and the wheel angle, crop to the clay (wheel, markers, background, finger at the frame's
robot state), de-rotate the clay points by -angle into the reference orientation and add them to the
revolution buffer; when the wheel has turned once since the window opened, the buffer emits a merged
Observation (1,024 FPS points, the RoPotter-2D cross-section, coverage, point count, flags).

Bad frames never touch the buffer: a frame older than the newest accepted one (``out_of_order``),
one with no depth returns (``empty``), NaN or infinite points or timestamp (``non_finite``), or no
visible marker (``markers_lost``: no angle is invented, its points are not merged) comes back as a
flagged FrameResult with ``accepted`` False. Wrong types (not a CameraFrame, a finger pose that is not
a Pose) are programming errors and raise ValueError.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ropotter_core.geometry.planar import rotate_z
from ropotter_core.perception.backproject import RayCache
from ropotter_core.perception.crop import CropConfig, clay_mask
from ropotter_core.perception.markers import (
    AngleEstimate,
    MarkerConfig,
    MarkerDetection,
    WheelAngleTracker,
    detect_markers,
    marker_masks,
)
from ropotter_core.perception.revolution import Revolution, RevolutionConfig, RevolutionMerger
from ropotter_core.types import CameraFrame, FingerGeometry, Observation, Pose


@dataclass(frozen=True)
class PerceptionConfig:
    finger: FingerGeometry = field(default_factory=FingerGeometry)
    markers: MarkerConfig = field(default_factory=MarkerConfig)
    crop: CropConfig = field(default_factory=CropConfig)
    revolution: RevolutionConfig = field(default_factory=RevolutionConfig)
    expected_rate_hz: float = 3.0  # the wheel's nominal rate, the unwrapping prior (+ is counter-clockwise)


@dataclass(frozen=True)
class FrameResult:
    """What one frame gave: its wheel angle (None when lost), its clay points and, when this frame
    closed a revolution, the merged Observation."""

    t: float
    camera_id: str
    index: int
    angle: float | None  # unwrapped wheel angle since the reference frame, rad
    markers: tuple[str, ...]  # markers the angle came from
    detections: dict[str, MarkerDetection]
    n_points: int  # valid depth returns
    clay_points: np.ndarray  # (n_clay, 3) in W at the frame's time, cropped
    accepted: bool  # joined the revolution buffer
    flags: tuple[str, ...] = ()
    revolution: Revolution | None = None

    @property
    def observation(self) -> Observation | None:
        return None if self.revolution is None else self.revolution.observation


_EMPTY = np.empty((0, 3))


class Perception:
    """Marker tracking, cropping, de-rotation and the revolution merge, for a stream of frames."""

    def __init__(self, config: PerceptionConfig | None = None) -> None:
        self.config = config or PerceptionConfig()
        self._rays = RayCache()
        self.reset()

    def reset(self) -> None:
        """Forget the reference, the track and the buffer (new clay, new session)."""
        self.tracker = WheelAngleTracker(self.config.expected_rate_hz)
        self.merger = RevolutionMerger(self.config.revolution)
        self.last_t: float | None = None
        self.last_observation: Observation | None = None
        self.n_frames = 0
        self.n_rejected = 0

    @property
    def wheel_angle(self) -> float | None:
        """The latest measured wheel angle (rad, unwrapped), None before the first."""
        return self.tracker.angle

    def process(self, frame: CameraFrame, finger_pose: Pose | None) -> FrameResult:
        """One camera frame with the finger pose at the frame's time (None: no finger in view)."""
        if not isinstance(frame, CameraFrame):
            raise ValueError(f"frame must be a CameraFrame, got {type(frame).__name__}")
        cfg = self.config
        # only heights where a marker or clay can be: the splash pan, the wheel's rim band and the
        # background never become points (the crop would drop them anyway)
        z_range = (-cfg.markers.max_height, cfg.crop.max_height)
        if not (np.all(np.isfinite(frame.T_W_C)) and np.isfinite(frame.depth_scale)):
            # corrupt calibration: every point would be NaN; let the checks below refuse the frame
            n = int(np.count_nonzero(frame.depth))
            points, colors, n_valid = np.full((n, 3), np.nan), np.zeros((n, 3), np.uint8), n
        else:
            points, colors, n_valid = self._rays.points(frame, z_range)
        return self._process(points, colors, frame.t, finger_pose, frame.camera_id, frame.index, n_valid)

    def process_points(
        self,
        points: np.ndarray,
        colors: np.ndarray,
        t: float,
        finger_pose: Pose | None,
        camera_id: str = "",
        index: int = 0,
    ) -> FrameResult:
        """The same on an already back-projected coloured cloud: (N, 3) points in W, (N, 3) uint8."""
        return self._process(points, colors, t, finger_pose, camera_id, index, None)

    def _process(
        self,
        points: np.ndarray,
        colors: np.ndarray,
        t: float,
        finger_pose: Pose | None,
        camera_id: str,
        index: int,
        n_valid: int | None,
    ) -> FrameResult:
        if finger_pose is not None and not isinstance(finger_pose, Pose):
            raise ValueError(f"finger_pose must be a Pose or None, got {type(finger_pose).__name__}")
        points = np.asarray(points, dtype=np.float64)
        colors = np.asarray(colors)
        if points.ndim != 2 or points.shape[1] != 3 or colors.shape != points.shape:
            raise ValueError(f"points and colors must both be (N, 3), got {points.shape} and {colors.shape}")
        self.n_frames += 1
        n_returns = len(points) if n_valid is None else n_valid

        def rejected(flag: str, n: int = 0) -> FrameResult:
            self.n_rejected += 1
            self.merger.note_dropped()
            return FrameResult(float(t), camera_id, index, None, (), {}, n, _EMPTY, False, (flag,))

        if not np.isfinite(t):
            return rejected("non_finite")
        if self.last_t is not None and t < self.last_t:
            return rejected("out_of_order", n_returns)
        if n_returns == 0:
            return rejected("empty")
        if not np.all(np.isfinite(points)):
            return rejected("non_finite", n_returns)

        cfg = self.config
        masks = marker_masks(points, colors, cfg.markers)
        detections = detect_markers(points, masks, cfg.markers)
        est: AngleEstimate = self.tracker.update(detections, float(t))
        any_marker = np.zeros(len(points), dtype=bool)
        for m in masks.values():
            any_marker |= m
        keep = clay_mask(points, cfg.crop, cfg.finger, finger_pose, exclude=any_marker)
        clay = points[keep]
        self.last_t = float(t)
        if est.angle is None:
            self.n_rejected += 1
            self.merger.note_dropped()
            return FrameResult(
                float(t), camera_id, index, None, (), detections, n_returns, clay, False, est.flags
            )
        rev = self.merger.add(rotate_z(clay, -est.angle), est.angle, float(t), camera_id, finger_pose)
        if rev is not None:
            self.last_observation = rev.observation
        return FrameResult(
            float(t), camera_id, index, est.angle, est.markers, detections, n_returns, clay, True,
            est.flags, rev,
        )
