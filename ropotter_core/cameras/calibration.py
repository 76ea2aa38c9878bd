"""Calibrate cameras to the wheel frame W from the rim markers' 3D positions over a few turns.

Each camera reports marker centroids in whatever frame its frames currently claim (identity for an
uncalibrated RealSense: the camera frame; a perturbed pose in tests). The markers ride a circle
about the wheel axis, so for each camera:

1. **Plane fit** (SVD of the centred positions): the wheel plane's normal is the rotation axis.
2. **Circle fit**: algebraic (Kasa) fit in the plane for a start, then a joint geometric refinement
   (``scipy.optimize.least_squares``, soft-L1 loss against stray detections) of the centre, the axis
   tilt and one radius per marker, with radial and out-of-plane residuals.
3. **Frame**: origin at the circle centre moved ``marker_height`` down the axis (markers sit on the
   wheel surface, so usually 0), z along the axis pointing to the camera's side (cameras look down at
   the wheel), x towards the green marker at the reference time ``t_ref``.
4. **Reference directions**: the wheel's angular speed comes from consecutive detections (the wrapped
   angle step, unambiguous below half a turn per frame), then a least-squares fit of the phase and
   the blue marker's offset. Fixing x at a common ``t_ref`` gives every camera the same W even though
   each sees the markers at different instants.

The true pose follows as ``T_W_C = inv(T_R_W) @ T_R_C`` with ``T_R_C`` the pose the frames claimed.
Results are saved as JSON naming the camera serials; loading for other serials is refused.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ropotter_core.types import check_T_W_C

CALIBRATION_VERSION = 1
MARKERS = ("green", "blue")


@dataclass(frozen=True)
class MarkerObservation:
    """One marker centroid seen by one camera: ``position`` (3,) in the frame the camera reported."""

    camera_id: str
    t: float
    marker: str
    position: np.ndarray

    def __post_init__(self) -> None:
        if self.marker not in MARKERS:
            raise ValueError(f"marker must be one of {MARKERS}, got {self.marker!r}")
        p = np.asarray(self.position, dtype=float).reshape(3)
        if not np.all(np.isfinite(p)) or not np.isfinite(self.t):
            raise ValueError(f"marker observation must be finite, got t={self.t}, position={p.tolist()}")
        object.__setattr__(self, "position", p)


@dataclass(frozen=True)
class WheelFit:
    """The wheel as one camera saw it, in that camera's reported frame R."""

    T_R_W: np.ndarray  # 4x4: wheel frame in R
    radii: dict[str, float]  # marker circle radius per marker, m
    marker_phase: dict[str, float]  # marker direction at the wheel's zero angle, rad (green = 0)
    omega: float  # wheel angular speed about +z, rad/s
    rms_m: float  # RMS distance of the marker positions to their fitted circles
    n_points: int

    @property
    def centre(self) -> np.ndarray:
        return self.T_R_W[:3, 3].copy()

    @property
    def axis(self) -> np.ndarray:
        return self.T_R_W[:3, 2].copy()


@dataclass(frozen=True)
class CameraCalibration:
    """One camera's pose in W and how well its fit went."""

    serial: str
    T_W_C: np.ndarray
    rms_m: float = 0.0
    n_points: int = 0
    radii: dict[str, float] = field(default_factory=dict)
    marker_phase: dict[str, float] = field(default_factory=dict)
    omega: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "T_W_C", check_T_W_C(self.T_W_C, self.serial))


@dataclass(frozen=True)
class Calibration:
    """All cameras' poses in W plus the markers' reference directions (unit vectors in W)."""

    cameras: tuple[CameraCalibration, ...]
    reference_directions: dict[str, np.ndarray]
    t_ref: float = 0.0
    source: str = ""

    def __post_init__(self) -> None:
        serials = [c.serial for c in self.cameras]
        if not serials:
            raise ValueError("calibration needs at least one camera")
        if len(set(serials)) != len(serials):
            raise ValueError(f"calibration names a camera twice: {serials}")

    @property
    def serials(self) -> list[str]:
        return [c.serial for c in self.cameras]

    def T_W_C(self, serial: str) -> np.ndarray:
        for c in self.cameras:
            if c.serial == serial:
                return c.T_W_C.copy()
        raise ValueError(f"camera {serial!r} is not in this calibration (it has {self.serials})")

    def require_serials(self, serials: Iterable[str]) -> None:
        """Refuse a calibration made for other cameras, showing both lists."""
        want = sorted(serials)
        have = sorted(self.serials)
        missing = [s for s in want if s not in have]
        if missing:
            raise ValueError(
                f"calibration is for cameras {have} but the cameras in use are {want} "
                f"(not calibrated: {missing}); run `ropotter calibrate` for these cameras"
            )

    def to_json(self) -> dict:
        return {
            "version": CALIBRATION_VERSION,
            "frame": "W: origin on the wheel axis at the wheel surface, z up the axis, x to green at t_ref",
            "source": self.source,
            "t_ref": self.t_ref,
            "serials": self.serials,
            "reference_directions": {k: np.asarray(v).tolist() for k, v in self.reference_directions.items()},
            "cameras": [
                {
                    "serial": c.serial,
                    "T_W_C": c.T_W_C.tolist(),
                    "rms_m": c.rms_m,
                    "n_points": c.n_points,
                    "radii_m": c.radii,
                    "marker_phase_rad": c.marker_phase,
                    "omega_rad_s": c.omega,
                }
                for c in self.cameras
            ],
        }

    @classmethod
    def from_json(cls, d: dict) -> Calibration:
        if not isinstance(d, dict) or d.get("version") != CALIBRATION_VERSION:
            raise ValueError(f"not a RoPotter calibration (version {CALIBRATION_VERSION} expected)")
        try:
            cams = tuple(
                CameraCalibration(
                    serial=str(c["serial"]),
                    T_W_C=np.array(c["T_W_C"], dtype=float),
                    rms_m=float(c.get("rms_m", 0.0)),
                    n_points=int(c.get("n_points", 0)),
                    radii={k: float(v) for k, v in c.get("radii_m", {}).items()},
                    marker_phase={k: float(v) for k, v in c.get("marker_phase_rad", {}).items()},
                    omega=float(c.get("omega_rad_s", 0.0)),
                )
                for c in d["cameras"]
            )
            refs = {k: np.array(v, dtype=float) for k, v in d["reference_directions"].items()}
        except (KeyError, TypeError) as e:
            raise ValueError(f"calibration file is missing or has a malformed field: {e}") from e
        return cls(cams, refs, t_ref=float(d.get("t_ref", 0.0)), source=str(d.get("source", "")))

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=2))
        tmp.replace(path)  # never leave a half-written calibration behind
        return path

    @classmethod
    def load(cls, path: str | Path, serials: Iterable[str] | None = None) -> Calibration:
        """Load a calibration; with ``serials``, refuse one made for other cameras."""
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"calibration file {path} does not exist")
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"calibration file {path} is not valid JSON: {e}") from e
        cal = cls.from_json(d)
        if serials is not None:
            cal.require_serials(serials)
        return cal


# --- fitting ---------------------------------------------------------------------------------------


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares plane through (N,3) points: (centroid, unit normal, RMS distance)."""
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
        raise ValueError(f"plane fit needs at least 3 points of shape (N,3), got {p.shape}")
    c = p.mean(axis=0)
    _, s, vt = np.linalg.svd(p - c, full_matrices=False)
    if s[1] < 1e-6 * max(s[0], 1e-12):
        raise ValueError("plane fit: the points are collinear (did the wheel turn?)")
    return c, vt[2], float(s[2] / np.sqrt(len(p)))


def fit_circle_2d(xy: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic (Kasa) circle fit to (N,2) points: (centre (2,), radius)."""
    xy = np.asarray(xy, dtype=float)
    if len(xy) < 3:
        raise ValueError(f"circle fit needs at least 3 points, got {len(xy)}")
    A = np.column_stack([2 * xy, np.ones(len(xy))])
    b = (xy**2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    centre = sol[:2]
    r2 = sol[2] + centre @ centre
    if not np.isfinite(r2) or r2 <= 0:
        raise ValueError("circle fit failed: points do not lie on a circle")
    return centre, float(np.sqrt(r2))


def _plane_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(n, e1)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def fit_wheel(
    observations: Sequence[MarkerObservation],
    up_hint: np.ndarray,
    t_ref: float = 0.0,
    marker_height: float = 0.0,
) -> WheelFit:
    """Fit the wheel (axis, centre, marker circles and phase) to one camera's marker positions.

    ``up_hint`` is any vector pointing to the upper side of the wheel (the camera's position minus a
    point on the wheel will do); it only picks the sign of the axis.
    """
    obs = list(observations)
    if len(obs) < 6:
        raise ValueError(f"wheel fit needs at least 6 marker observations over a turn, got {len(obs)}")
    P = np.array([o.position for o in obs])
    t = np.array([o.t for o in obs])
    m = np.array([MARKERS.index(o.marker) for o in obs])
    present = sorted(set(m.tolist()))

    # 1-2: plane, then circle in the plane (shared centre; each marker gets its own radius)
    c0, n, _ = fit_plane(P)
    up = np.asarray(up_hint, dtype=float)
    if n @ up < 0:
        n = -n
    e1, e2 = _plane_basis(n)
    xy = np.column_stack([(P - c0) @ e1, (P - c0) @ e2])
    cxy, r0 = fit_circle_2d(xy)
    centre0 = c0 + cxy[0] * e1 + cxy[1] * e2
    rot0 = Rotation.from_matrix(np.column_stack([e1, e2, n]))

    def residuals(x: np.ndarray) -> np.ndarray:
        centre, tilt, radii = x[:3], x[3:5], x[5:]
        R = (rot0 * Rotation.from_rotvec([tilt[0], tilt[1], 0.0])).as_matrix()
        local = (P - centre) @ R  # coordinates in the candidate wheel frame
        rad = np.hypot(local[:, 0], local[:, 1]) - radii[np.searchsorted(present, m)]
        return np.concatenate([rad, local[:, 2]])

    x0 = np.concatenate([centre0, [0.0, 0.0], np.full(len(present), r0)])
    sol = least_squares(residuals, x0, loss="soft_l1", f_scale=0.003, x_scale="jac")
    centre = sol.x[:3]
    R = (rot0 * Rotation.from_rotvec([sol.x[3], sol.x[4], 0.0])).as_matrix()
    radii = {MARKERS[k]: float(sol.x[5 + i]) for i, k in enumerate(present)}
    res = residuals(sol.x)
    rms = float(np.sqrt(np.mean(res[: len(P)] ** 2 + res[len(P) :] ** 2)))
    if radii and min(radii.values()) <= 0:
        raise ValueError("wheel fit failed: non-positive marker radius")

    # 4: angular speed and phase, in the fitted plane
    local = (P - centre) @ R
    ang = np.arctan2(local[:, 1], local[:, 0])
    omega = _estimate_omega(t, m, ang)
    phase, offsets, omega = _fit_phase(t - t_ref, m, ang, omega, present)

    z = R[:, 2]
    x = np.cos(phase) * R[:, 0] + np.sin(phase) * R[:, 1]
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = centre - marker_height * z
    return WheelFit(T, radii, offsets, omega, rms, len(P))


def _estimate_omega(t: np.ndarray, m: np.ndarray, ang: np.ndarray) -> float:
    """Median wrapped angle step over consecutive detections of the same marker."""
    rates = []
    for k in set(m.tolist()):
        idx = np.nonzero(m == k)[0]
        idx = idx[np.argsort(t[idx])]
        dt = np.diff(t[idx])
        da = _wrap(np.diff(ang[idx]))
        ok = dt > 0
        if ok.any():
            step = np.median(dt[ok])
            ok &= dt < 1.5 * step
            rates.extend((da[ok] / dt[ok]).tolist())
    if not rates:
        raise ValueError("wheel fit: no consecutive marker detections to measure the wheel's speed")
    return float(np.median(rates))


def _fit_phase(
    t: np.ndarray, m: np.ndarray, ang: np.ndarray, omega: float, present: list[int]
) -> tuple[float, dict[str, float], float]:
    """Least squares on the unit circle: ang = phase + offset[marker] + omega * t (green offset = 0)."""
    if 0 not in present:
        raise ValueError("wheel fit: the green marker was never seen; it defines the x axis of W")
    ref = 0
    others = [k for k in present if k != ref]

    def model(x: np.ndarray) -> np.ndarray:
        off = np.zeros(len(MARKERS))
        off[others] = x[2:]
        return x[0] + off[m] + x[1] * t

    def residuals(x: np.ndarray) -> np.ndarray:
        d = ang - model(x)
        return np.concatenate([np.cos(d) - 1.0, np.sin(d)])

    base = ang - omega * t
    ph0 = float(np.angle(np.mean(np.exp(1j * base[m == ref]))))
    off0 = [float(np.angle(np.mean(np.exp(1j * (base[m == k] - ph0))))) for k in others]
    sol = least_squares(residuals, np.array([ph0, omega, *off0]), loss="soft_l1", f_scale=0.05)
    offsets = {MARKERS[ref]: 0.0}
    offsets.update({MARKERS[k]: float(_wrap(sol.x[2 + i])) for i, k in enumerate(others)})
    return float(_wrap(sol.x[0])), offsets, float(sol.x[1])


def calibrate_camera(
    serial: str,
    observations: Sequence[MarkerObservation],
    T_R_C: np.ndarray,
    t_ref: float = 0.0,
    marker_height: float = 0.0,
) -> tuple[CameraCalibration, WheelFit]:
    """One camera's true pose in W from its marker observations and the pose its frames claimed."""
    T_R_C = np.asarray(T_R_C, dtype=float)
    cam_pos = T_R_C[:3, 3]
    P = np.array([o.position for o in observations]) if observations else np.zeros((0, 3))
    up = cam_pos - (P.mean(axis=0) if len(P) else 0.0)
    fit = fit_wheel(observations, up_hint=up, t_ref=t_ref, marker_height=marker_height)
    T_W_C = np.linalg.inv(fit.T_R_W) @ T_R_C
    U, _, Vt = np.linalg.svd(T_W_C[:3, :3])  # re-orthonormalise rounding away
    T_W_C[:3, :3] = U @ Vt
    cal = CameraCalibration(serial, T_W_C, fit.rms_m, fit.n_points, fit.radii, fit.marker_phase, fit.omega)
    return cal, fit


def combine(cameras: Sequence[CameraCalibration], t_ref: float, source: str = "") -> Calibration:
    """A calibration from per-camera results; reference directions average the cameras' phases."""
    refs: dict[str, np.ndarray] = {}
    for name in MARKERS:
        phases = [c.marker_phase[name] for c in cameras if name in c.marker_phase]
        if phases:
            a = float(np.angle(np.mean(np.exp(1j * np.array(phases)))))
            refs[name] = np.array([np.cos(a), np.sin(a), 0.0])
    return Calibration(tuple(cameras), refs, t_ref=t_ref, source=source)
