"""Policy checkpoints: one ``torch.save`` dict with everything needed to rebuild, check and resume.

Loading checks that the file is ours, that its schema version matches this build and that its encoder
is the one the caller expects, before any weights are touched; failures are ValueErrors that say which.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from ropotter_core.data import schema
from ropotter_core.policy.diffusion import DiffusionPolicyCore, Normalizers
from ropotter_core.policy.model import DiffusionPolicyNet, PolicyConfig

FORMAT = "ropotter-policy"
FORMAT_VERSION = 1
REQUIRED = (
    "format",
    "format_version",
    "schema_version",
    "encoder",
    "config",
    "normalizers",
    "weights",
    "dataset_hash",
)


def save_checkpoint(path: str | Path, payload: dict) -> Path:
    """Write atomically (temp file + rename) so a run cut off mid-save never leaves a broken checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "schema_version": schema.SCHEMA_VERSION,
        **payload,
    }
    missing = [k for k in REQUIRED if k not in data]
    if missing:
        raise ValueError(f"checkpoint payload is missing {missing}")
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(data, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path, encoder: str | None = None, map_location: str = "cpu") -> dict:
    """Read and validate a checkpoint dict (weights not yet applied). ``path`` may be a `ropotter train`
    output folder: its policy.pt is read."""
    path = Path(path)
    if path.is_dir() and (path / "policy.pt").is_file():
        path = path / "policy.pt"
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:
        raise ValueError(
            f"checkpoint {path} could not be read as a RoPotter policy checkpoint: {e}"
        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ValueError(f"{path} is not a RoPotter policy checkpoint")
    missing = [k for k in REQUIRED if k not in ckpt]
    if missing:
        raise ValueError(f"checkpoint {path} is missing {missing}")
    if ckpt["format_version"] != FORMAT_VERSION:
        raise ValueError(
            f"checkpoint {path} has format version {ckpt['format_version']}, this build reads {FORMAT_VERSION}"
        )
    if ckpt["schema_version"] != schema.SCHEMA_VERSION:
        raise ValueError(
            f"checkpoint {path} was trained on dataset schema version {ckpt['schema_version']}, "
            f"this build uses {schema.SCHEMA_VERSION}"
        )
    if ckpt["config"].get("encoder") != ckpt["encoder"]:
        raise ValueError(
            f"checkpoint {path} is inconsistent: config encoder {ckpt['config'].get('encoder')!r} vs {ckpt['encoder']!r}"
        )
    if encoder is not None and ckpt["encoder"] != encoder:
        raise ValueError(f"checkpoint {path} is for the {ckpt['encoder']!r} encoder, expected {encoder!r}")
    return ckpt


def core_from_checkpoint(ckpt: dict, use_ema: bool = True) -> DiffusionPolicyCore:
    """Rebuild the network (EMA weights when present and asked for) and its normalisers."""
    cfg = PolicyConfig.from_dict(dict(ckpt["config"]))
    net = DiffusionPolicyNet(cfg)
    weights = ckpt.get("ema_weights") if use_ema and ckpt.get("ema_weights") is not None else ckpt["weights"]
    weights = {k: v.float() if v.is_floating_point() else v for k, v in weights.items()}  # fp16 export
    try:
        net.load_state_dict(weights, strict=True)
    except RuntimeError as e:
        raise ValueError(f"checkpoint weights do not match its config: {e}") from None
    net.eval()
    return DiffusionPolicyCore(cfg, Normalizers.from_state_dict(ckpt["normalizers"]), net)
