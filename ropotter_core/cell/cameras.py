"""Simulated RGB-D cameras (RealSense D415 class) that ray cast the cell.

Speed comes from the cell's symmetry, measured in ``ropotter bench cell``:
- the wheel head, its rim band and the splash pan are static in W (the wheel is a disc), so their
  depth and colour are cast once per camera; only the markers' paint turns with the wheel and is
  looked up per frame from the precomputed wheel-surface hit points near the marker circle;
- the clay is axisymmetric, so its mesh does not depend on the wheel angle: its Open3D
  ``RaycastingScene`` is rebuilt only when the clay changed, and only the rays inside the projection
  of the clay's bounding cylinder are cast (both cameras in one call);
- the background + clay layer (depth, colour, noise sigma, edges) is cached per clay scene, so a
  frame only copies it, paints the markers and adds the finger;
- the finger is a rigid capsule mesh built once in its own frame: the rays near its projection are
  moved into that frame (no scene rebuild when it moves), both cameras in one cast
  (``ray_capsule`` is the analytic check the tests compare against).
Nearest hit wins, which gives occlusion by the finger and by the clay's own walls.

Depth noise (``DepthNoise``) follows an active stereo camera: sigma_z = z^2 * subpixel /
(focal_px * baseline), about 0.23 mm at 0.4 m for a D415 (55 mm baseline, ~1000 px focal length at
its native resolution, 0.08 px subpixel error), dropout at depth edges and a little at random, then
quantisation to ``depth_scale``. Gaussian and uniform draws come from a bank drawn once from the
seed (a random window per frame) because drawing 150k normals per tick costs more than the cast.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ropotter_core.cell.clay import ClayState, revolve
from ropotter_core.cell.wheel import (
    BACKGROUND_COLOR,
    BACKGROUND_DEPTH_Z,
    BACKGROUND_RADIUS,
    CLAY_COLOR,
    FINGER_COLOR,
    MARKER_COLORS,
    WHEEL_COLOR,
    WHEEL_THICKNESS,
    Wheel,
    WheelConfig,
)
from ropotter_core.types import CameraFrame, CameraIntrinsics, FingerGeometry, Pose

LIGHT_DIR = np.array([0.35, 0.45, 0.82]) / np.linalg.norm([0.35, 0.45, 0.82])


@dataclass(frozen=True)
class DepthNoise:
    """D415-like depth errors. ``enabled=False`` gives exact (only quantised) depth."""

    enabled: bool = True
    baseline_m: float = 0.055
    focal_px: float = 1000.0  # the stereo matcher's focal length at the sensor's native resolution
    subpixel: float = 0.08  # disparity error, px (RMS)
    edge_dropout: float = 0.5  # chance that a pixel on a depth edge has no return
    edge_jump_m: float = 0.004  # depth step that counts as an edge
    random_dropout: float = 0.002

    def sigma(self, z: np.ndarray) -> np.ndarray:
        """Depth standard deviation (m) at depth z (m)."""
        return np.asarray(z) ** 2 * (self.subpixel / (self.focal_px * self.baseline_m))


@dataclass(frozen=True, eq=False)
class CameraConfig:
    """One camera: resolution, field of view, pose ``T_W_C`` (OpenCV axes), rate and depth format."""

    camera_id: str
    T_W_C: np.ndarray
    width: int = 320
    height: int = 240
    hfov_deg: float = 65.0  # D415 depth FOV is about 65 x 40 deg; square pixels at 4:3 give 65 x 51
    rate_hz: float = 25.0
    depth_scale: float = 0.0001  # 100 um per unit, a D415 setting
    noise: DepthNoise = field(default_factory=DepthNoise)
    max_range: float = 1.5
    min_range: float = 0.16  # D415 minimum depth

    def __post_init__(self) -> None:
        T = np.asarray(self.T_W_C, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"camera {self.camera_id!r} T_W_C must be a finite 4x4 matrix")
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError(f"camera {self.camera_id!r} T_W_C rotation is not a rotation matrix")
        object.__setattr__(self, "T_W_C", T)
        if self.width < 8 or self.height < 8:
            raise ValueError(f"camera {self.camera_id!r} resolution {self.width}x{self.height} is too small")
        if not 10.0 <= self.hfov_deg <= 150.0:
            raise ValueError(f"camera {self.camera_id!r} hfov_deg must be in [10, 150], got {self.hfov_deg}")
        for name in ("rate_hz", "depth_scale", "max_range"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"camera {self.camera_id!r} {name} must be positive, got {v}")
        if self.max_range / self.depth_scale > 65535:
            raise ValueError(
                f"camera {self.camera_id!r} max_range does not fit uint16 at depth_scale {self.depth_scale}"
            )

    def intrinsics(self) -> CameraIntrinsics:
        f = (self.width / 2) / np.tan(np.radians(self.hfov_deg) / 2)
        return CameraIntrinsics(self.width, self.height, f, f, (self.width - 1) / 2, (self.height - 1) / 2)

    @classmethod
    def look_at(cls, camera_id: str, eye, target, up=(0.0, 0.0, 1.0), **kw) -> CameraConfig:
        """A camera at ``eye`` looking at ``target`` with image-up roughly along ``up`` (OpenCV axes)."""
        eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
        z = target - eye
        if np.linalg.norm(z) < 1e-9:
            raise ValueError(f"camera {camera_id!r}: eye and target coincide")
        z /= np.linalg.norm(z)
        x = np.cross(z, up)
        if np.linalg.norm(x) < 1e-6:
            raise ValueError(f"camera {camera_id!r}: up is parallel to the viewing direction")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, :3] = np.column_stack([x, y, z])
        T[:3, 3] = eye
        return cls(camera_id=camera_id, T_W_C=T, **kw)


def default_cameras(
    noise: DepthNoise | None = None, width: int = 320, height: int = 240
) -> list[CameraConfig]:
    """Top (above, tilted to see the rim markers) and side (level with the clay), both on the +x/+y side.

    The arm reaches in from -x, so neither camera looks through it.
    """
    noise = noise or DepthNoise()
    kw = dict(noise=noise, width=width, height=height)
    top = CameraConfig.look_at("top", eye=(0.13, 0.05, 0.33), target=(0.0, 0.0, 0.02), **kw)
    side = CameraConfig.look_at("side", eye=(0.08, 0.36, 0.11), target=(0.0, 0.0, 0.035), **kw)
    return [top, side]


class _CameraRays:
    """Per-camera precomputation: pixel rays in W (z_C = 1, so a ray parameter is a depth) and the
    static background (wheel head, rim band, splash pan) already cast."""

    def __init__(self, cam: CameraConfig, wheel: WheelConfig) -> None:
        self.cam = cam
        self.K = cam.intrinsics()
        H, W = cam.height, cam.width
        v, u = np.mgrid[0:H, 0:W]
        dc = np.stack(
            [(u - self.K.cx) / self.K.fx, (v - self.K.cy) / self.K.fy, np.ones_like(u, dtype=float)], -1
        )
        R = cam.T_W_C[:3, :3]
        self.origin = cam.T_W_C[:3, 3].copy()
        self.dirs = (dc.reshape(-1, 3) @ R.T).astype(np.float64)  # (HW, 3)
        self.rays32 = np.concatenate(
            [np.broadcast_to(self.origin, self.dirs.shape), self.dirs], axis=1
        ).astype(np.float32)
        self._cast_background(wheel)

    def _cast_background(self, wheel: WheelConfig) -> None:
        o, d = self.origin, self.dirs
        n = len(d)
        depth = np.full(n, np.inf)
        normal = np.zeros((n, 3))
        kind = np.zeros(n, dtype=np.int8)  # 0 none, 1 wheel top, 2 rim band, 3 splash pan
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -o[2] / d[:, 2]
            p = o + t[:, None] * d
            top = (t > 0) & (p[:, 0] ** 2 + p[:, 1] ** 2 <= wheel.radius**2)
            depth[top], normal[top], kind[top] = t[top], (0, 0, 1), 1
            # rim band: cylinder r = R, z in [-thickness, 0], hit from outside
            a = d[:, 0] ** 2 + d[:, 1] ** 2
            b = 2 * (o[0] * d[:, 0] + o[1] * d[:, 1])
            c = o[0] ** 2 + o[1] ** 2 - wheel.radius**2
            disc = b * b - 4 * a * c
            tb = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
            zb = o[2] + tb * d[:, 2]
            band = (disc > 0) & (tb > 0) & (zb <= 0) & (zb >= -WHEEL_THICKNESS) & (tb < depth)
            pb = o + tb[:, None] * d
            depth[band], kind[band] = tb[band], 2
            normal[band] = np.column_stack([pb[band, 0], pb[band, 1], np.zeros(band.sum())]) / wheel.radius
            tp = (BACKGROUND_DEPTH_Z - o[2]) / d[:, 2]
            pp = o + tp[:, None] * d
            pan = (
                (tp > 0)
                & (tp < depth)
                & ~top
                & ~band
                & (pp[:, 0] ** 2 + pp[:, 1] ** 2 <= BACKGROUND_RADIUS**2)
            )
            depth[pan], normal[pan], kind[pan] = tp[pan], (0, 0, 1), 3
        color = np.zeros((n, 3))
        color[kind == 1] = WHEEL_COLOR
        color[kind == 2] = WHEEL_COLOR
        color[kind == 3] = BACKGROUND_COLOR
        self.bg_depth = depth.astype(np.float32)
        cam = self.cam
        self.bg_valid = np.isfinite(depth) & (depth >= cam.min_range) & (depth <= cam.max_range)
        zv = np.where(self.bg_valid, depth, 0.0)
        self.bg_sigma = cam.noise.sigma(zv).astype(np.float32)
        self.bg_edge = _edges(zv.reshape(cam.height, cam.width), cam.noise.edge_jump_m).ravel()
        self.bg_shade = _shade(normal, d)
        self.bg_color = np.clip(color * self.bg_shade[:, None], 0, 255).astype(np.uint8)
        # wheel-top pixels that can show a marker: near the marker circle
        r = np.hypot(p[:, 0], p[:, 1])
        near = top & (np.abs(r - wheel.marker_radius) <= wheel.marker_size * 0.75)
        px = np.flatnonzero(near)
        theta = np.arctan2(p[near, 1], p[near, 0])
        order = np.argsort(theta)
        self.marker_px = px[order]
        self.marker_xy = p[near, :2][order]
        self.marker_theta = theta[order]
        self.marker_shade = self.bg_shade[near][order]
        self.marker_halfangle = np.arctan2(wheel.marker_size * 0.75, wheel.marker_radius - wheel.marker_size)

    def marker_candidates(self, centre_angle: float) -> np.ndarray:
        """Indices into marker_px within the marker's angular window around ``centre_angle``."""
        th, h = self.marker_theta, self.marker_halfangle
        c = (centre_angle + np.pi) % (2 * np.pi) - np.pi
        out = []
        for shift in (-2 * np.pi, 0.0, 2 * np.pi):
            i0, i1 = np.searchsorted(th, [c - h + shift, c + h + shift])
            if i1 > i0:
                out.append(np.arange(i0, i1))
        return np.concatenate(out) if out else np.zeros(0, dtype=np.int64)

    def box(self, points_w: np.ndarray, margin: int = 2) -> tuple[int, int, int, int]:
        """Image rectangle (v0, v1, u0, u1) that holds the projection of ``points_w`` (N,3)."""
        T = self.cam.T_W_C
        pc = (points_w - T[:3, 3]) @ T[:3, :3]
        if np.any(pc[:, 2] <= 1e-3):  # something at or behind the camera: the whole image
            return 0, self.cam.height, 0, self.cam.width
        u = self.K.fx * pc[:, 0] / pc[:, 2] + self.K.cx
        v = self.K.fy * pc[:, 1] / pc[:, 2] + self.K.cy
        u0 = int(max(np.floor(u.min()) - margin, 0))
        u1 = int(min(np.ceil(u.max()) + margin + 1, self.cam.width))
        v0 = int(max(np.floor(v.min()) - margin, 0))
        v1 = int(min(np.ceil(v.max()) + margin + 1, self.cam.height))
        return v0, max(v1, v0), u0, max(u1, u0)

    def rect(self, per_pixel: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
        """Rows of a per-pixel (HW, C) array inside an image rectangle, in box_pixels order."""
        v0, v1, u0, u1 = box
        H, W = self.cam.height, self.cam.width
        return per_pixel.reshape(H, W, -1)[v0:v1, u0:u1].reshape(-1, per_pixel.shape[1])

    def near_segment(
        self, box: tuple[int, int, int, int], a: np.ndarray, b: np.ndarray, rho: float
    ) -> np.ndarray:
        """Pixels of ``box`` within the image-space reach of a capsule (segment ab, radius rho)."""
        T = self.cam.T_W_C
        pc = (np.stack([a, b]) - T[:3, 3]) @ T[:3, :3]
        z_near = pc[:, 2].min() - rho
        if z_near <= 1e-3:
            return self.box_pixels(box)
        uv = np.column_stack(
            [self.K.fx * pc[:, 0] / pc[:, 2] + self.K.cx, self.K.fy * pc[:, 1] / pc[:, 2] + self.K.cy]
        )
        reach = self.K.fx * rho / z_near + 1.5
        v0, v1, u0, u1 = box
        vv, uu = np.mgrid[v0:v1, u0:u1]
        pu, pv = uu.ravel() - uv[0, 0], vv.ravel() - uv[0, 1]
        su, sv = uv[1] - uv[0]
        L2 = su * su + sv * sv
        t = np.clip((pu * su + pv * sv) / L2, 0.0, 1.0) if L2 > 1e-12 else np.zeros(len(pu))
        du, dv = pu - t * su, pv - t * sv
        keep = du * du + dv * dv <= reach * reach
        return (vv.ravel()[keep] * self.cam.width + uu.ravel()[keep]).astype(np.int64)

    def box_pixels(self, box: tuple[int, int, int, int]) -> np.ndarray:
        """Flat pixel indices of an image rectangle."""
        v0, v1, u0, u1 = box
        return (np.arange(v0, v1)[:, None] * self.cam.width + np.arange(u0, u1)[None, :]).ravel()


def _edges(img: np.ndarray, jump: float) -> np.ndarray:
    """Pixels next to a depth step larger than ``jump`` (4-neighbourhood)."""
    edge = np.zeros(img.shape, dtype=bool)
    jv = np.abs(np.diff(img, axis=0)) > jump
    jh = np.abs(np.diff(img, axis=1)) > jump
    edge[1:] |= jv
    edge[:-1] |= jv
    edge[:, 1:] |= jh
    edge[:, :-1] |= jh
    return edge


def _lut(rgb) -> np.ndarray:
    """(256, 3) uint8: the colour at brightness k / 255."""
    return np.clip(np.outer(np.arange(256) / 255.0, np.asarray(rgb, float)), 0, 255).astype(np.uint8)


_LUTS = {
    name: _lut(rgb) for name, rgb in {"clay": CLAY_COLOR, "finger": FINGER_COLOR, **MARKER_COLORS}.items()
}


def _paint(color: np.ndarray, px: np.ndarray, lut: np.ndarray, shade: np.ndarray) -> None:
    color[px] = lut[(shade * 255.0).astype(np.uint8)]


def _shade(normal: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Two-sided Lambert with ambient: how bright a surface looks along ray directions d."""
    lam = np.abs(normal @ LIGHT_DIR)
    return 0.35 + 0.65 * lam


def ray_capsule(
    o: np.ndarray, d: np.ndarray, a: np.ndarray, b: np.ndarray, rho: float
) -> tuple[np.ndarray, np.ndarray]:
    """First hit parameter t (inf for a miss) and unit normals of rays o + t d (one origin) against a capsule."""
    o = np.asarray(o, dtype=float).reshape(3)
    L = float(np.linalg.norm(b - a))
    w = (b - a) / L
    rr = rho * rho
    n = len(d)
    t_best = np.full(n, np.inf)
    # body: |(o - a + t d) perpendicular to w| = rho; the origin terms are the same for every ray
    ao = o - a
    aow = ao @ w
    aop = ao - aow * w
    dw = d @ w
    dp = d - dw[:, None] * w
    qa = np.einsum("ij,ij->i", dp, dp)
    qb = 2.0 * (dp @ aop)
    qc = aop @ aop - rr
    disc = qb * qb - 4.0 * qa * qc
    near = disc > 0  # the ray passes within rho of the axis line
    if near.any():
        idx = np.flatnonzero(near)
        tc = (-qb[idx] - np.sqrt(disc[idx])) / (2.0 * qa[idx])
        sc = aow + tc * dw[idx]
        ok = (tc > 0) & (sc >= 0) & (sc <= L)
        t_best[idx[ok]] = tc[ok]
        dd = np.einsum("ij,ij->i", d[idx], d[idx])
        for c in (a, b):  # end caps, only for rays near the axis line (the spheres lie within it)
            oc = o - c
            sb = 2.0 * (d[idx] @ oc)
            sd = sb * sb - 4.0 * dd * (oc @ oc - rr)
            ts = (-sb - np.sqrt(np.maximum(sd, 0.0))) / (2.0 * dd)
            hit = (sd > 0) & (ts > 0) & (ts < t_best[idx])
            t_best[idx[hit]] = ts[hit]
    nrm = np.zeros((n, 3))
    hit = np.flatnonzero(np.isfinite(t_best))
    if len(hit):
        p = o + t_best[hit, None] * d[hit]
        s_ax = np.clip((p - a) @ w, 0.0, L)
        v = p - (a + s_ax[:, None] * w)
        nrm[hit] = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
    return t_best, nrm


class SimCameras:
    """Renders ``CameraFrame``s of the simulated cell for a list of cameras."""

    def __init__(
        self,
        cameras: list[CameraConfig] | tuple[CameraConfig, ...],
        wheel: WheelConfig | None = None,
        finger: FingerGeometry | None = None,
        seed: int = 0,
        clay_segments: int = 32,
        clay_tolerance: float = 1.5e-4,
        rebuild_tolerance: float = 1e-4,
    ) -> None:
        if not cameras:
            raise ValueError("SimCameras needs at least one camera")
        ids = [c.camera_id for c in cameras]
        if len(set(ids)) != len(ids):
            raise ValueError(f"camera ids must be unique, got {ids}")
        self.cameras = list(cameras)
        self.wheel = Wheel(wheel or WheelConfig())
        self.finger = finger or FingerGeometry()
        self.clay_segments = clay_segments
        self.clay_tolerance = clay_tolerance
        # the clay's scene is rebuilt when a profile radius moved more than this (m) since the last
        # build: below the depth noise and the 0.1 mm depth unit, so frames do not change visibly
        self.rebuild_tolerance = rebuild_tolerance
        self._rays = [_CameraRays(c, self.wheel.config) for c in self.cameras]
        self._scene = None
        self._scene_key: np.ndarray | None = None
        self._clay_box: np.ndarray | None = None
        self.scene_builds = 0
        self._layers = None
        self._layers_for = None
        self._finger_scene = None
        self.nthreads = 1  # small casts: thread start-up costs more than it saves on 2 cores
        rng = np.random.default_rng(seed)
        npix = max(c.width * c.height for c in self.cameras)
        self._bank_n = rng.standard_normal(npix * 16).astype(np.float32)
        self._bank_u = rng.random(npix * 16).astype(np.float32)
        self._rng = rng
        self._npix = npix

    # ---- clay scene ---------------------------------------------------------------------------
    def _clay_scene(self, clay: ClayState):
        import open3d as o3d

        prof = clay.profile
        old = self._scene_key
        if (
            old is not None
            and old.shape == prof.shape
            and float(np.abs(old - prof).max(initial=0.0)) <= self.rebuild_tolerance
        ):
            return self._scene
        self._scene_key = prof.copy()
        if len(clay.profile) == 0:
            self._scene, self._clay_box = None, None
            return None
        V, F = clay.mesh(n_around=self.clay_segments, tolerance=self.clay_tolerance)
        scene = o3d.t.geometry.RaycastingScene(nthreads=2)
        scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
        self._scene = scene
        self.scene_builds += 1
        R = float(clay.profile[:, 1].max()) * 1.01 + 1e-4
        H = clay.height + 1e-4
        phi = np.linspace(0, 2 * np.pi, 24, endpoint=False)
        ring = np.column_stack([R * np.cos(phi), R * np.sin(phi)])
        self._clay_box = np.vstack(
            [np.column_stack([ring, np.zeros(24)]), np.column_stack([ring, np.full(24, H)])]
        )
        return scene

    # ---- rendering ----------------------------------------------------------------------------
    def _refresh_layers(self) -> None:
        """Background + clay per camera (depth, colour, validity, noise sigma, edges), cast once per
        clay change for all cameras in one call; frames then only add markers and the finger."""
        import open3d as o3d

        n = len(self._rays)
        layers = []
        boxes = [self._rays[i].box(self._clay_box) if self._scene is not None else None for i in range(n)]
        hits = [None] * n
        if self._scene is not None:
            rays = np.concatenate([self._rays[i].rect(self._rays[i].rays32, boxes[i]) for i in range(n)])
            if len(rays):
                ans = self._scene.cast_rays(o3d.core.Tensor(rays), nthreads=self.nthreads)
                th, nr = ans["t_hit"].numpy(), ans["primitive_normals"].numpy()
                off = 0
                for i in range(n):
                    k = (boxes[i][1] - boxes[i][0]) * (boxes[i][3] - boxes[i][2])
                    hits[i] = (th[off : off + k], nr[off : off + k])
                    off += k
        for i in range(n):
            cr = self._rays[i]
            depth = cr.bg_depth.copy()
            color = cr.bg_color.copy()
            if hits[i] is not None:
                tt, nn = hits[i]
                p = cr.box_pixels(boxes[i])
                closer = np.isfinite(tt) & (tt < depth[p])
                q = p[closer]
                depth[q] = tt[closer]
                _paint(color, q, _LUTS["clay"], _shade(nn[closer], None))
                valid, sigma, edge = self._fields(cr, depth, [boxes[i]], cr.bg_valid, cr.bg_sigma, cr.bg_edge)
            else:
                valid, sigma, edge = cr.bg_valid, cr.bg_sigma, cr.bg_edge
            marker_ok = depth[cr.marker_px] >= cr.bg_depth[cr.marker_px]  # paint not hidden by clay
            nz = cr.cam.noise
            dropp = (edge * np.float32(nz.edge_dropout) + np.float32(nz.random_dropout)).astype(np.float32)
            layers.append((depth, color, valid, sigma, edge, marker_ok, dropp))
        self._layers = layers

    def render(
        self,
        clay: ClayState,
        wheel_angle: float,
        finger_pose: Pose | None,
        t: float,
        camera_ids: list[str] | None = None,
        index: int | dict[str, int] = 0,
    ) -> list[CameraFrame]:
        """One frame per requested camera of the cell in this state."""
        sel = [i for i, c in enumerate(self.cameras) if camera_ids is None or c.camera_id in camera_ids]
        if camera_ids is not None:
            unknown = set(camera_ids) - {self.cameras[i].camera_id for i in sel}
            if unknown:
                raise ValueError(f"unknown camera ids {sorted(unknown)}")
        builds = self.scene_builds
        self._clay_scene(clay)
        if self._layers is None or self.scene_builds != builds or self._layers_for is not self._scene:
            self._refresh_layers()
            self._layers_for = self._scene
        depth = {i: self._layers[i][0].copy() for i in sel}
        color = {i: self._layers[i][1].copy() for i in sel}
        for i in sel:  # markers turn with the wheel
            cr = self._rays[i]
            ok = self._layers[i][5]
            for m, (name, a0) in enumerate(self.wheel.config.marker_angles.items()):
                cand = cr.marker_candidates(wheel_angle + a0)
                cand = cand[ok[cand]]
                if len(cand) == 0:
                    continue
                ids = self.wheel.marker_at_angle(cr.marker_xy[cand], wheel_angle)
                hit = cand[ids == m]
                if len(hit):
                    _paint(color[i], cr.marker_px[hit], _LUTS[name], cr.marker_shade[hit])
        boxes: dict[int, list[tuple[int, int, int, int]]] = {i: [] for i in sel}
        if finger_pose is not None:
            self._draw_finger(finger_pose, sel, depth, color, boxes)
        frames = []
        for i in sel:
            cam = self.cameras[i]
            idx = index.get(cam.camera_id, 0) if isinstance(index, dict) else int(index)
            d16 = self._finish_depth(i, depth[i], boxes[i])
            frames.append(
                CameraFrame(
                    camera_id=cam.camera_id,
                    depth=d16,
                    depth_scale=cam.depth_scale,
                    color=color[i].reshape(cam.height, cam.width, 3),
                    intrinsics=self._rays[i].K,
                    T_W_C=cam.T_W_C.copy(),
                    t=float(t),
                    index=idx,
                )
            )
        return frames

    def _finger_mesh_scene(self):
        """The finger as a static mesh in its own frame F: rays are moved into F instead of the
        mesh into W, so the scene is built once (a capsule of revolution, area-corrected)."""
        import open3d as o3d

        if self._finger_scene is None:
            rho, L = self.finger.radius, self.finger.length
            ang = np.linspace(0.0, np.pi / 2, 7)
            tip = np.column_stack([rho * np.sin(ang), -rho * np.cos(ang)])  # from the pole up to the equator
            top = np.column_stack([rho * np.cos(ang), L + rho * np.sin(ang)])  # from the top edge to the pole
            chain = np.vstack([tip, top])
            V, F = revolve(chain, 32, area_correct=True)
            scene = o3d.t.geometry.RaycastingScene(nthreads=1)
            scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
            self._finger_scene = scene
        return self._finger_scene

    def _draw_finger(self, pose: Pose, sel, depth, color, boxes) -> None:
        """Cast the finger for the pixels near its projection (both cameras in one call); nearest wins."""
        import open3d as o3d

        w, x, y, z = pose.quat_wxyz
        R = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        a = pose.position
        b = a + self.finger.length * R[:, 2]
        rho = self.finger.radius
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * rho
        box = np.vstack([a + corners, b + corners])
        pix, rays = {}, []
        for i in sel:
            cr = self._rays[i]
            boxes[i].append(cr.box(box))
            p = cr.near_segment(boxes[i][-1], a, b, rho)
            if len(p) == 0:
                continue
            pix[i] = p
            r = np.empty((len(p), 6), dtype=np.float32)
            r[:, :3] = (cr.origin - a) @ R  # R^T (o - a)
            r[:, 3:] = cr.dirs[p] @ R
            rays.append(r)
        if not rays:
            return
        ans = self._finger_mesh_scene().cast_rays(o3d.core.Tensor(np.concatenate(rays)), nthreads=1)
        th, nr = ans["t_hit"].numpy(), ans["primitive_normals"].numpy()
        off = 0
        for i, p in pix.items():
            k = len(p)
            tt, nn = th[off : off + k], nr[off : off + k]
            off += k
            closer = np.isfinite(tt) & (tt < depth[i][p])
            q = p[closer]
            depth[i][q] = tt[closer]
            _paint(color[i], q, _LUTS["finger"], _shade(nn[closer] @ R.T, None))

    @staticmethod
    def _fields(cr, z, boxes, valid0, sigma0, edge0, region=None):
        """Validity, noise sigma and depth edges: the given base, recomputed inside ``boxes``.

        With ``region`` (v0, v1, u0, u1) only that window is worked on and returned, as 2D arrays.
        """
        cam = cr.cam
        H, W = cam.height, cam.width
        nz = cam.noise
        if region is not None:
            r0, r1, c0, c1 = region
            valid = valid0.reshape(H, W)[r0:r1, c0:c1].copy()
            sigma = sigma0.reshape(H, W)[r0:r1, c0:c1].copy()
            edge = edge0.reshape(H, W)[r0:r1, c0:c1].copy()
            img = z.reshape(H, W)[r0:r1, c0:c1]
            h, w = r1 - r0, c1 - c0
            boxes = [(v0 - r0, v1 - r0, u0 - c0, u1 - c0) for v0, v1, u0, u1 in boxes]
            H, W = h, w
            valid, sigma, edge = valid.ravel(), sigma.ravel(), edge.ravel()
        else:
            valid = valid0.copy()
            sigma = sigma0.copy()
            edge = edge0.copy()
            img = z.reshape(H, W)
        vimg = valid.reshape(H, W)
        for v0, v1, u0, u1 in boxes:
            if v1 <= v0 or u1 <= u0:
                continue
            sub = img[v0:v1, u0:u1]
            ok = np.isfinite(sub) & (sub >= cam.min_range) & (sub <= cam.max_range)
            vimg[v0:v1, u0:u1] = ok
            zs = np.where(ok, sub, 0.0)
            sigma.reshape(H, W)[v0:v1, u0:u1] = nz.sigma(zs)
            a0, a1, b0, b1 = max(v0 - 1, 0), min(v1 + 1, H), max(u0 - 1, 0), min(u1 + 1, W)
            grown = np.where(vimg[a0:a1, b0:b1], img[a0:a1, b0:b1], 0.0)
            edge.reshape(H, W)[a0:a1, b0:b1] = _edges(grown, nz.edge_jump_m)
        if region is not None:
            return valid.reshape(H, W), sigma.reshape(H, W), edge.reshape(H, W)
        return valid, sigma, edge

    def _finish_depth(self, i: int, z: np.ndarray, boxes: list[tuple[int, int, int, int]]) -> np.ndarray:
        """Noise, dropout, range limits and quantisation to uint16 units of ``depth_scale``.

        The whole image takes validity, sigma and dropout odds from the cached background + clay
        layer; only the finger's rectangles are recomputed and patched in.
        """
        cr = self._rays[i]
        cam = cr.cam
        H, W = cam.height, cam.width
        n = H * W
        nz = cam.noise
        _, _, valid0, sigma0, edge0, _, dropp0 = self._layers[i]
        q = np.empty(n, dtype=np.float32)
        if nz.enabled:
            off_n = int(self._rng.integers(0, len(self._bank_n) - n))
            off_u = int(self._rng.integers(0, len(self._bank_u) - n))
            noise = self._bank_n[off_n : off_n + n]
            u = self._bank_u[off_u : off_u + n]
            np.multiply(sigma0, noise, out=q)
            q += z
            keep = u >= dropp0
            keep &= valid0
        else:
            q[:] = z
            keep = valid0.copy()
        for box in boxes:
            v0, v1, u0, u1 = box
            if v1 <= v0 or u1 <= u0:
                continue
            # the finger's rectangle, grown by a pixel for the edges around it
            a0, a1, b0, b1 = max(v0 - 1, 0), min(v1 + 1, H), max(u0 - 1, 0), min(u1 + 1, W)
            g = (a0, a1, b0, b1)
            valid, sigma, edge = self._fields(cr, z, [box], valid0, sigma0, edge0, region=g)
            zi = z.reshape(H, W)[a0:a1, b0:b1]
            if nz.enabled:
                ni = noise.reshape(H, W)[a0:a1, b0:b1]
                ui = u.reshape(H, W)[a0:a1, b0:b1]
                qi = zi + sigma * ni
                drop = (edge & (ui < nz.edge_dropout)) | (ui > 1.0 - nz.random_dropout)
                ki = valid & ~drop
            else:
                qi, ki = zi, valid
            q.reshape(H, W)[a0:a1, b0:b1] = qi
            keep.reshape(H, W)[a0:a1, b0:b1] = ki
        q *= 1.0 / cam.depth_scale
        q += 0.5
        np.clip(q, 1, 65535, out=q)
        out = q.astype(np.uint16)
        out[~keep] = 0
        return out.reshape(cam.height, cam.width)
