"""Min/max normaliser to [-1, 1], fitted on the dataset and saved with the checkpoint.

Diffusion with ``clip_sample`` assumes data in [-1, 1]; constant dimensions (a finger orientation that
never changes in the demos) get unit scale and map to 0 rather than dividing by zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class MinMaxNormalizer:
    """Per-dimension affine map x -> (x - offset) * scale into [-1, 1]; ``lo``/``hi`` are the fitted limits."""

    lo: np.ndarray
    hi: np.ndarray

    def __post_init__(self) -> None:
        lo = np.asarray(self.lo, dtype=np.float64).reshape(-1)
        hi = np.asarray(self.hi, dtype=np.float64).reshape(-1)
        if lo.shape != hi.shape or lo.size == 0:
            raise ValueError(
                f"normaliser limits must be non-empty and equal in shape, got {lo.shape} and {hi.shape}"
            )
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(hi < lo):
            raise ValueError("normaliser limits must be finite with hi >= lo")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @classmethod
    def fit(cls, x: np.ndarray, eps: float = 1e-7) -> MinMaxNormalizer:
        """Fit on (N, D) samples (any leading shape, last axis = dimensions)."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim == 0 or x.size == 0:
            raise ValueError("cannot fit a normaliser on an empty array")
        x = x.reshape(-1, x.shape[-1])
        if not np.all(np.isfinite(x)):
            raise ValueError("cannot fit a normaliser on non-finite data")
        return cls(x.min(axis=0), x.max(axis=0))

    @property
    def dim(self) -> int:
        return int(self.lo.size)

    def _scale_offset(self, eps: float = 1e-7) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rng = self.hi - self.lo
        degenerate = rng < eps
        scale = np.where(degenerate, 1.0, 2.0 / np.where(degenerate, 1.0, rng))
        centre = (self.hi + self.lo) / 2.0
        return scale, centre, degenerate

    def normalize(self, x):
        """numpy or torch (..., D) -> same type in [-1, 1] (for data inside the fitted range)."""
        scale, centre, _ = self._scale_offset()
        if isinstance(x, torch.Tensor):
            s = torch.as_tensor(scale, dtype=x.dtype, device=x.device)
            c = torch.as_tensor(centre, dtype=x.dtype, device=x.device)
            return (x - c) * s
        return (np.asarray(x, dtype=np.float64) - centre) * scale

    def unnormalize(self, y):
        """Inverse map; a dimension that never varied in the data comes back as its constant, so a
        network can not invent motion the demonstrations never showed (e.g. a fixed orientation)."""
        scale, centre, degenerate = self._scale_offset()
        if isinstance(y, torch.Tensor):
            s = torch.as_tensor(scale, dtype=y.dtype, device=y.device)
            c = torch.as_tensor(centre, dtype=y.dtype, device=y.device)
            keep = torch.as_tensor(degenerate, device=y.device)
            return torch.where(keep, c.expand_as(y), y / s + c)
        y = np.asarray(y, dtype=np.float64)
        return np.where(degenerate, centre, y / scale + centre)

    def state_dict(self) -> dict:
        return {"lo": self.lo.tolist(), "hi": self.hi.tolist()}

    @classmethod
    def from_state_dict(cls, d: dict) -> MinMaxNormalizer:
        try:
            return cls(np.asarray(d["lo"]), np.asarray(d["hi"]))
        except KeyError as e:
            raise ValueError(f"normaliser state is missing {e}") from None
