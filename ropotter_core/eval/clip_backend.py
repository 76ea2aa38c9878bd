"""CLIP image embeddings with open_clip, loaded from local weights only (nothing is ever downloaded).

Weights: ``--clip-weights PATH`` or the environment variable ``ROPOTTER_CLIP_WEIGHTS``. PATH is either an
open_clip model folder (``open_clip_config.json`` + ``open_clip_model.safetensors`` / ``*.bin``, the layout
of the open_clip releases on the Hugging Face hub) or one checkpoint file for a built-in architecture
(``--clip-model``, default ViT-B-32). Without weights the CLIP score is skipped and the report says so.

torchvision on a CPU-only torch from PyPI. open_clip imports torchvision (transforms, FrozenBatchNorm2d)
and PyPI's torchvision wheels for Linux are CUDA builds: beside the CPU torch wheel their native
library cannot load (it links ``libc10_cuda.so``), and then ``import torchvision`` itself fails in its
meta registrations with "operator torchvision::nms does not exist". CLIP needs none of those native
ops (NMS, RoI pooling, image decoding), only torchvision's Python transforms, so ``import_open_clip``
declares the two op schemas the registrations refer to (no kernels: calling them raises) and imports
again. Where a matching torchvision loads (the CPU wheel index, a CUDA torch) nothing is changed.

Why torchvision may live outside site-packages here: installed into the main environment, a
torchvision that cannot import breaks every ``import diffusers.training_utils`` (diffusers imports it
whenever it is installed), i.e. ``ropotter train``. So on a machine with only PyPI's CUDA torchvision
it can be installed into a separate folder (``pip install --no-deps --target .clip-site
torchvision==0.28.0``) that only this module puts on ``sys.path``: ``ROPOTTER_TORCHVISION_SITE`` or
``<repo>/.clip-site``.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ropotter_core.eval.digest import update_from_file

ENV_WEIGHTS = "ROPOTTER_CLIP_WEIGHTS"
ENV_TORCHVISION_SITE = "ROPOTTER_TORCHVISION_SITE"
DEFAULT_MODEL = "ViT-B-32"
_REPO = Path(__file__).resolve().parents[2]

# schemas of the ops torchvision's _meta_registrations registers fake kernels for, as its _C declares them
_TV_SCHEMAS = (
    "nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor",
    "qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor",
)
_tv_lib = None  # keeps the schema library alive for the process


class ClipUnavailable(RuntimeError):
    """The CLIP score cannot be computed (no weights, bad weights, packages missing): the reason."""


def _torchvision_site() -> Path | None:
    p = os.environ.get(ENV_TORCHVISION_SITE)
    cand = Path(p) if p else _REPO / ".clip-site"
    return cand if (cand / "torchvision").is_dir() else None


def _prepare_torchvision() -> str:
    """Make ``import torchvision`` work for open_clip; returns how ("native", "schemas only")."""
    if "torchvision" in sys.modules:
        return "native" if _tv_lib is None else "schemas only"
    if importlib.util.find_spec("torchvision") is None:
        site = _torchvision_site()
        if site is None:
            raise ClipUnavailable(
                "torchvision is not installed (open_clip needs its transforms): pip install torchvision, or "
                f"pip install --no-deps --target {_REPO / '.clip-site'} torchvision==0.28.0"
            )
        sys.path.append(str(site))
        try:
            mode = _load_torchvision_ops()
            import torchvision  # noqa: F401, PLC0415
        finally:
            # only this import may see .clip-site: spawned workers inherit sys.path, and a torchvision
            # found there without the op schemas breaks their `import diffusers`
            sys.path.remove(str(site))
        return mode
    return _load_torchvision_ops()


def _load_torchvision_ops() -> str:
    global _tv_lib
    import torch

    spec = importlib.util.find_spec("torchvision")
    so = sorted(Path(spec.origin).parent.glob("_C*.so")) if spec and spec.origin else []
    try:
        if not so:
            raise OSError("no native library")
        torch.ops.load_library(str(so[0]))
        return "native"
    except (OSError, RuntimeError):
        lib = torch.library.Library("torchvision", "FRAGMENT")
        for s in _TV_SCHEMAS:
            try:
                lib.define(s)
            except RuntimeError:
                pass  # already declared
        _tv_lib = lib
        return "schemas only"


def import_open_clip():
    """``open_clip``, importable on a CPU torch beside a CUDA torchvision (see the module docstring)."""
    try:
        mode = _prepare_torchvision()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import open_clip  # noqa: PLC0415
    except ClipUnavailable:
        raise
    except ImportError as e:
        raise ClipUnavailable(f"open_clip cannot be imported ({e}); pip install 'ropotter[clip]'") from e
    open_clip._ropotter_torchvision = mode
    return open_clip


def resolve_weights(flag: str | None) -> str | None:
    """The weights path from ``--clip-weights`` or ``ROPOTTER_CLIP_WEIGHTS`` (None: not given)."""
    return flag or os.environ.get(ENV_WEIGHTS) or None


def _digest(path: Path) -> str:
    files = [path] if path.is_file() else sorted(p for p in path.iterdir() if p.is_file())
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode())
        update_from_file(h, f)
    return h.hexdigest()[:16]


@dataclass(frozen=True)
class ClipInfo:
    """Which weights made the scores, for the report."""

    weights: str
    model: str
    sha256_16: str
    embed_dim: int
    image_size: int
    torchvision: str

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class ClipEmbedder:
    """open_clip image tower: RGB uint8 images -> L2-normalised features."""

    def __init__(self, weights: str | os.PathLike, model: str | None = None, threads: int = 2) -> None:
        path = Path(weights)
        if not path.exists():
            raise ClipUnavailable(f"CLIP weights {path} do not exist")
        open_clip = import_open_clip()
        import torch

        torch.set_num_threads(max(1, int(threads)))
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                if path.is_dir():
                    if not (path / "open_clip_config.json").is_file():
                        raise ClipUnavailable(f"CLIP weights folder {path} has no open_clip_config.json")
                    name = f"local-dir:{path}"
                    model_, _, preprocess = open_clip.create_model_and_transforms(name, require_pretrained=True)
                else:
                    name = model or DEFAULT_MODEL
                    model_, _, preprocess = open_clip.create_model_and_transforms(
                        name, pretrained=str(path), require_pretrained=True
                    )
        except ClipUnavailable:
            raise
        except Exception as e:  # open_clip raises many kinds on a bad file or a mismatched architecture
            raise ClipUnavailable(f"CLIP weights {path} could not be loaded as {model or 'its config'}: {e}") from e
        self.model = model_.eval()
        self.preprocess = preprocess
        size = getattr(self.model.visual, "image_size", 224)
        size = int(size[0] if isinstance(size, tuple | list) else size)
        with torch.no_grad():
            dim = int(self.model.encode_image(torch.zeros(1, 3, size, size)).shape[-1])
        self.info = ClipInfo(str(path), name, _digest(path), dim, size, open_clip._ropotter_torchvision)

    def embed(self, images: list[np.ndarray], batch: int = 16) -> np.ndarray:
        """(N, D) unit feature vectors of (H, W, 3) uint8 images."""
        import torch
        from PIL import Image

        if len(images) == 0:
            return np.zeros((0, self.info.embed_dim), np.float32)
        out = []
        for i in range(0, len(images), batch):
            xs = []
            for im in images[i : i + batch]:
                a = np.asarray(im)
                if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
                    raise ValueError(f"images must be (H, W, 3) uint8, got {a.shape} {a.dtype}")
                xs.append(self.preprocess(Image.fromarray(a)))
            with torch.no_grad():
                f = self.model.encode_image(torch.stack(xs)).float()
            out.append(torch.nn.functional.normalize(f, dim=-1).numpy())
        return np.concatenate(out).astype(np.float32)


def make_random_model(folder: str | os.PathLike, seed: int = 0, image_size: int = 64, embed_dim: int = 32) -> Path:
    """Write a small randomly initialised open_clip model folder (tests, smoke runs: no real weights)."""
    import json

    import torch

    open_clip = import_open_clip()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cfg = {
        "model_cfg": {
            "embed_dim": embed_dim,
            "vision_cfg": {"image_size": image_size, "layers": 2, "width": 64, "patch_size": 16, "head_width": 32},
            "text_cfg": {"context_length": 16, "vocab_size": 1000, "width": 32, "heads": 2, "layers": 1},
        },
        "preprocess_cfg": {},
    }
    (folder / "open_clip_config.json").write_text(json.dumps(cfg, indent=1))
    torch.manual_seed(seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = open_clip.create_model(f"local-dir:{folder}", load_weights=False)
    torch.save(m.state_dict(), folder / "open_clip_pytorch_model.bin")
    return folder
