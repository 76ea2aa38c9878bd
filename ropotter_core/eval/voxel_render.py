"""Bowls re-rendered under one fixed light and camera (mitsuba 3, CPU): the images the CLIP score sees.

The paper re-renders voxelised point clouds with a physically based renderer so that the lighting of
the day a bowl was made does not enter its semantic score. Here: the cloud's occupied voxels become
cubes (only faces between an occupied and an empty voxel are kept, so the mesh is the voxel solid's
surface), lit by a sun and a sky, seen from a fixed camera at 35 degrees elevation, on a neutral floor.
Everything is in the wheel frame W (origin on the axis at the wheel surface, z up), so bowls of the
same size render to the same pixels whatever episode they came from.

Variant: ``scalar_rgb`` (no JIT, deterministic for a fixed seed) by default; ``llvm_ad_rgb`` also runs
on a CPU. A mitsuba variant is process-wide: all renders of one process use the first one chosen.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ropotter_core.geometry.voxel import voxel_keys

VARIANTS = ("scalar_rgb", "llvm_ad_rgb")

# the six faces of a unit cube: neighbour offset and its four corners (counter-clockwise seen from outside)
_CORNERS = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
_FACES = (
    ((-1, 0, 0), (0, 4, 7, 3)),
    ((1, 0, 0), (1, 2, 6, 5)),
    ((0, -1, 0), (0, 1, 5, 4)),
    ((0, 1, 0), (3, 7, 6, 2)),
    ((0, 0, -1), (0, 3, 2, 1)),
    ((0, 0, 1), (4, 5, 6, 7)),
)


@dataclass(frozen=True)
class RenderConfig:
    voxel: float = 0.004  # m; the merged cloud's 1,024 points are ~5 mm apart on a bowl
    width: int = 224
    height: int = 224
    spp: int = 16
    fov_deg: float = 30.0
    eye: tuple[float, float, float] = (0.24, -0.11, 0.19)  # camera position in W, m
    target: tuple[float, float, float] = (0.0, 0.0, 0.035)
    clay_rgb: tuple[float, float, float] = (0.62, 0.45, 0.34)
    variant: str = "scalar_rgb"
    seed: int = 0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.voxel) and 0.0005 <= self.voxel <= 0.05):
            raise ValueError(f"voxel must be within 0.5..50 mm, got {self.voxel} m")
        if not (16 <= self.width <= 2048 and 16 <= self.height <= 2048):
            raise ValueError(f"image size must be within 16..2048 px, got {self.width}x{self.height}")
        if self.spp < 1:
            raise ValueError(f"spp must be >= 1, got {self.spp}")
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")


def voxelize(points: np.ndarray, voxel: float) -> np.ndarray:
    """(K, 3) int indices of the voxels occupied by an (N, 3) cloud (unique, sorted)."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"points must be a non-empty (N, 3) array, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("points contain NaN or infinite coordinates")
    voxel_keys(p[:1], voxel)  # validates the voxel size and the grid range
    return np.unique(np.floor(p / voxel).astype(np.int64), axis=0)


def voxel_surface(ijk: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh (vertices (V, 3) m, faces (F, 3)) of the boundary faces of a voxel set."""
    ijk = np.asarray(ijk, dtype=np.int64).reshape(-1, 3)
    if len(ijk) == 0:
        raise ValueError("no voxels to mesh")
    lo = ijk.min(0) - 1
    dims = ijk.max(0) - lo + 2
    occ = np.zeros(dims, bool)
    rel = ijk - lo
    occ[rel[:, 0], rel[:, 1], rel[:, 2]] = True
    verts, faces = [], []
    n = 0
    for off, quad in _FACES:
        nb = rel + np.array(off)
        exposed = rel[~occ[nb[:, 0], nb[:, 1], nb[:, 2]]]
        if len(exposed) == 0:
            continue
        v = (exposed[:, None, :] + lo + _CORNERS[list(quad)][None]) * voxel  # (E, 4, 3)
        idx = n + 4 * np.arange(len(exposed))[:, None]
        faces.append(np.concatenate([idx + [0, 1, 2], idx + [0, 2, 3]]))
        verts.append(v.reshape(-1, 3))
        n += 4 * len(exposed)
    return np.concatenate(verts).astype(np.float32), np.concatenate(faces).astype(np.uint32)


_VARIANT: str | None = None


def _mitsuba(variant: str):
    global _VARIANT
    try:
        import mitsuba as mi
    except ImportError as e:
        raise RuntimeError(f"mitsuba is not installed ({e}): pip install 'ropotter[clip]'") from e
    if _VARIANT is None:
        mi.set_variant(variant)
        _VARIANT = variant
    return mi


def render_cloud(points: np.ndarray, cfg: RenderConfig | None = None) -> np.ndarray:
    """(H, W, 3) uint8 sRGB image of a clay cloud (metres, wheel frame), voxelised and path traced."""
    cfg = cfg or RenderConfig()
    v, f = voxel_surface(voxelize(points, cfg.voxel), cfg.voxel)
    mi = _mitsuba(cfg.variant)
    props = mi.Properties()
    props["bsdf"] = mi.load_dict({"type": "diffuse", "reflectance": {"type": "rgb", "value": list(cfg.clay_rgb)}})
    mesh = mi.Mesh("clay", len(v), len(f), props=props)
    params = mi.traverse(mesh)
    params["vertex_positions"] = v.ravel()
    params["faces"] = f.ravel()
    params.update()
    T = mi.ScalarTransform4f
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "direct"},
        "sensor": {
            "type": "perspective",
            "fov": cfg.fov_deg,
            "to_world": T().look_at(origin=list(cfg.eye), target=list(cfg.target), up=[0, 0, 1]),
            "film": {"type": "hdrfilm", "width": cfg.width, "height": cfg.height, "rfilter": {"type": "gaussian"}},
            "sampler": {"type": "independent", "sample_count": cfg.spp},
        },
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 0.35}},
        "sun": {"type": "directional", "direction": [-0.5, 0.6, -1.0], "irradiance": {"type": "rgb", "value": 2.6}},
        "floor": {
            "type": "rectangle",
            "to_world": T().translate([0, 0, -0.0005]).scale([0.4, 0.4, 1.0]),
            "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.55, 0.57, 0.6]}},
        },
        "clay": mesh,
    })
    img = np.asarray(mi.render(scene, seed=cfg.seed), dtype=np.float32)[..., :3]
    srgb = np.where(img <= 0.0031308, 12.92 * img, 1.055 * np.power(np.clip(img, 0, None), 1 / 2.4) - 0.055)
    return (np.clip(srgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)

