"""Wheel angle from the green and blue rim markers (the paper's Sec. IV-A, with atan2 instead of arccos).

Detection: a point belongs to a marker when it lies near the wheel plane (|z| < ``max_height``) and its
chromaticity (colour divided by its brightness) is within ``chroma_tol`` of the marker's. Chromaticity
ignores shading and exposure, which change brightness but not hue; pixels too dark to have a reliable
hue (brightness < ``min_brightness``) are ignored. The centroid is taken in the wheel plane (x, y) as a
robust mean: the mean of the candidates within ``cluster_radius`` of their median, so a few stray
pixels of the same colour elsewhere cannot drag it.

Angle: the first frame with a marker sets the reference direction of every marker it sees (angle 0).
Later frames measure each visible marker's signed angle atan2(r0 x r, r0 . r) against its own
reference and fuse them by a count-weighted circular mean. A marker first seen later gets its
reference from the angle measured on the other one, so either marker can carry the track alone.
Unwrapping: the measured angle is wrapped to (-pi, pi]; the unwrapped angle is the wrapped value plus
the multiple of 2 pi closest to the prediction ``last + rate * dt``. ``rate`` starts at the expected
wheel rate and follows the measured rate (exponential smoothing), so frames 43 deg apart (3 rev/s at
25 Hz) unwrap without ambiguity as long as the rate is known to better than +-6 rev/s; after a gap
longer than ``max_gap_s`` the frame is flagged ``unwrap_uncertain``. Both markers lost: no angle, the
frame is flagged ``markers_lost`` and the tracker's state is left as it was.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ropotter_core.cell.wheel import MARKER_COLORS
from ropotter_core.geometry.planar import signed_angle, wrap_angle

# defaults: the simulated cell's marker colours (the contract the cell renders); real markers: configure
DEFAULT_MARKER_COLORS: dict[str, tuple[int, int, int]] = dict(MARKER_COLORS)


@dataclass(frozen=True)
class MarkerConfig:
    colors: dict[str, tuple[int, int, int]] = field(default_factory=lambda: dict(DEFAULT_MARKER_COLORS))
    chroma_tol: float = 0.12  # max distance in normalised rgb (r, g, b) / (r + g + b)
    min_brightness: int = 60  # r + g + b below this has no reliable hue
    max_height: float = 0.008  # m above or below the wheel plane
    min_points: int = 6  # fewer candidate points: marker not seen
    cluster_radius: float = 0.03  # m around the median for the robust centroid

    def __post_init__(self) -> None:
        if not self.colors:
            raise ValueError("marker colors must name at least one marker")
        for name, c in self.colors.items():
            if len(c) != 3 or sum(c) <= 0 or min(c) < 0 or max(c) > 255:
                raise ValueError(f"marker color {name!r} must be an RGB triple in 0..255, got {c}")
        for name in ("chroma_tol", "max_height", "cluster_radius"):
            if not getattr(self, name) > 0:
                raise ValueError(f"marker {name} must be positive, got {getattr(self, name)}")
        if self.min_points < 1:
            raise ValueError(f"marker min_points must be >= 1, got {self.min_points}")

    def chromas(self) -> np.ndarray:
        c = np.array([self.colors[k] for k in self.colors], dtype=np.float64)
        return c / c.sum(axis=1, keepdims=True)


@dataclass(frozen=True)
class MarkerDetection:
    """One marker's robust centroid: ``xy`` in the wheel plane (m), ``z`` its mean height, ``n`` points."""

    name: str
    xy: np.ndarray
    z: float
    n: int


def marker_masks(points: np.ndarray, colors: np.ndarray, cfg: MarkerConfig) -> dict[str, np.ndarray]:
    """Boolean mask per marker over the (N, 3) points with (N, 3) uint8 colours."""
    n = len(points)
    near = np.abs(points[:, 2]) < cfg.max_height
    idx = np.flatnonzero(near)
    masks = {k: np.zeros(n, dtype=bool) for k in cfg.colors}
    if len(idx) == 0:
        return masks
    c = colors[idx].astype(np.float32)
    s = c.sum(axis=1)
    bright = s >= cfg.min_brightness
    chroma = c / np.maximum(s, 1.0)[:, None]
    ref = cfg.chromas().astype(np.float32)
    d2 = ((chroma[:, None, :] - ref[None, :, :]) ** 2).sum(axis=2)
    best = d2.argmin(axis=1)
    ok = bright & (d2[np.arange(len(idx)), best] < cfg.chroma_tol**2)
    for j, k in enumerate(cfg.colors):
        masks[k][idx[ok & (best == j)]] = True
    return masks


def detect_markers(
    points: np.ndarray, masks: dict[str, np.ndarray], cfg: MarkerConfig
) -> dict[str, MarkerDetection]:
    """Robust centroids of the markers whose masks hold at least ``min_points`` points."""
    out: dict[str, MarkerDetection] = {}
    for name, m in masks.items():
        if m.sum() < cfg.min_points:
            continue
        p = points[m]
        med = np.median(p[:, :2], axis=0)
        close = np.sum((p[:, :2] - med) ** 2, axis=1) < cfg.cluster_radius**2
        if close.sum() < cfg.min_points:
            continue
        q = p[close]
        out[name] = MarkerDetection(name, q[:, :2].mean(axis=0), float(q[:, 2].mean()), int(close.sum()))
    return out


@dataclass(frozen=True)
class AngleEstimate:
    """The wheel angle at ``t``: unwrapped radians since the reference frame, or None when lost."""

    t: float
    angle: float | None
    markers: tuple[str, ...]
    flags: tuple[str, ...] = ()


class WheelAngleTracker:
    """Signed, unwrapped wheel angle from marker centroids; state: references, last angle, rate."""

    def __init__(
        self,
        expected_rate_hz: float = 3.0,
        rate_smoothing: float = 0.3,
        max_disagreement: float = np.radians(10.0),
        max_gap_s: float = 0.25,
    ) -> None:
        if not np.isfinite(expected_rate_hz):
            raise ValueError(f"expected_rate_hz must be finite, got {expected_rate_hz}")
        if not 0 < rate_smoothing <= 1:
            raise ValueError(f"rate_smoothing must be in (0, 1], got {rate_smoothing}")
        self.expected_rate = 2 * np.pi * float(expected_rate_hz)
        self.rate_smoothing = float(rate_smoothing)
        self.max_disagreement = float(max_disagreement)
        self.max_gap_s = float(max_gap_s)
        self.reset()

    def reset(self) -> None:
        self.references: dict[str, np.ndarray] = {}
        self.angle: float | None = None
        self.t: float | None = None
        self.rate = self.expected_rate

    def predict(self, t: float) -> float | None:
        """The angle expected at ``t`` from the last measurement and the rate (None before the first)."""
        if self.angle is None or self.t is None:
            return None
        return self.angle + self.rate * (t - self.t)

    def update(self, detections: dict[str, MarkerDetection], t: float) -> AngleEstimate:
        if not np.isfinite(t):
            raise ValueError(f"time must be finite, got {t}")
        if self.t is not None and t < self.t:
            raise ValueError(f"time went backwards: {t} < last {self.t}")
        dets = {k: d for k, d in detections.items() if np.all(np.isfinite(d.xy)) and np.hypot(*d.xy) > 1e-6}
        if not dets:
            return AngleEstimate(t, None, (), ("markers_lost",))
        if self.angle is None:  # the reference frame
            self.references = {k: d.xy / np.linalg.norm(d.xy) for k, d in dets.items()}
            self.angle, self.t = 0.0, t
            return AngleEstimate(t, 0.0, tuple(sorted(dets)), ("reference",))

        flags: list[str] = []
        pred = self.predict(t)
        assert pred is not None
        if t - self.t > self.max_gap_s:
            flags.append("unwrap_uncertain")
        known = {k: d for k, d in dets.items() if k in self.references}
        if not known:  # only markers without a reference yet: cannot measure
            return AngleEstimate(t, None, (), ("markers_lost",))
        meas = {k: float(signed_angle(self.references[k], d.xy)) for k, d in known.items()}
        if len(meas) == 2:
            a, b = meas.values()
            if abs(wrap_angle(a - b)) > self.max_disagreement:
                flags.append("markers_disagree")
                keep = min(meas, key=lambda k: abs(wrap_angle(meas[k] - pred)))
                meas = {keep: meas[keep]}
        w = np.array([known[k].n for k in meas], dtype=float)
        a = np.array(list(meas.values()))
        wrapped = float(np.arctan2((w * np.sin(a)).sum(), (w * np.cos(a)).sum()))
        angle = wrapped + 2 * np.pi * np.round((pred - wrapped) / (2 * np.pi))
        dt = t - self.t
        if dt > 1e-4:
            measured_rate = (angle - self.angle) / dt
            self.rate += self.rate_smoothing * (measured_rate - self.rate)
        self.angle, self.t = float(angle), t
        for k, d in dets.items():  # references for markers seen for the first time
            if k not in self.references:
                c, s = np.cos(-angle), np.sin(-angle)
                v = d.xy / np.linalg.norm(d.xy)
                self.references[k] = np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])
        return AngleEstimate(t, self.angle, tuple(sorted(meas)), tuple(flags))
