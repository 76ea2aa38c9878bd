"""Conditional 1D temporal UNet with FiLM, as in Diffusion Policy / DP3.

diffusers' ``UNet1DModel`` has no global-condition FiLM path, so this small network is our own: residual
blocks of Conv1d + GroupNorm + Mish whose features are scaled and shifted by a linear map of
[diffusion-step embedding, observation feature]; down/up-sampling by strided conv and transposed conv.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class SinusoidalStepEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        if dim % 2:
            raise ValueError(f"step embedding dim must be even, got {dim}")
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / max(half - 1, 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        a = t.float()[:, None] * self.freqs[None, :]
        return torch.cat([a.sin(), a.cos()], dim=-1)


class GemmConv1d(nn.Conv1d):
    """Conv1d that runs small inputs as one im2col matrix product.

    Measured here (torch 2.13 CPU, 2 threads): at batch 1 and horizon 8 PyTorch's Conv1d takes its slow
    conv2d path, about 3x slower than unfold + F.linear on the same weights (216 vs 71 us for 256
    channels). Large training batches keep the standard kernel, which is faster there. Same parameters
    and same result either way, so checkpoints do not depend on the path.
    """

    GEMM_MAX_ROWS = 256

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, C, T = x.shape
        if B * T > self.GEMM_MAX_ROWS or self.stride[0] != 1 or self.dilation[0] != 1 or self.groups != 1:
            return super().forward(x)
        k, p = self.kernel_size[0], self.padding[0]
        cols = F.pad(x, (p, p)).unfold(2, k, 1).transpose(1, 2).reshape(B * T, C * k)
        y = F.linear(cols, self.weight.reshape(self.out_channels, -1), self.bias)
        return y.reshape(B, T, self.out_channels).transpose(1, 2)


class Conv1dBlock(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int):
        super().__init__(
            GemmConv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), nn.Mish()
        )


class FiLMResBlock(nn.Module):
    """Two conv blocks; the condition predicts a per-channel scale and bias applied after the first."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int):
        super().__init__()
        self.block1 = Conv1dBlock(c_in, c_out, kernel, groups)
        self.block2 = Conv1dBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()
        self.c_out = c_out

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        h = self.block1(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = self.block2(scale * h + bias)
        return h + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """Denoiser over an action sequence (B, T, D) given step k (B,) and a global condition (B, C).

    T must be divisible by 2 ** (len(down_dims) - 1).
    """

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        down_dims: tuple[int, ...] = (64, 128),
        kernel_size: int = 5,
        n_groups: int = 8,
        step_embed_dim: int = 128,
    ):
        super().__init__()
        if not down_dims:
            raise ValueError("down_dims must not be empty")
        for d in down_dims:
            if d % n_groups:
                raise ValueError(f"each of down_dims must be divisible by n_groups={n_groups}, got {d}")
        self.step_encoder = nn.Sequential(
            SinusoidalStepEmbedding(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            nn.Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        cond_dim = step_embed_dim + global_cond_dim
        dims = [input_dim, *down_dims]
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            last = i == len(down_dims) - 1
            self.down.append(
                nn.ModuleList(
                    [
                        FiLMResBlock(a, b, cond_dim, kernel_size, n_groups),
                        FiLMResBlock(b, b, cond_dim, kernel_size, n_groups),
                        nn.Conv1d(b, b, 3, stride=2, padding=1) if not last else nn.Identity(),
                    ]
                )
            )
        mid = down_dims[-1]
        self.mid = nn.ModuleList(
            [
                FiLMResBlock(mid, mid, cond_dim, kernel_size, n_groups),
                FiLMResBlock(mid, mid, cond_dim, kernel_size, n_groups),
            ]
        )
        self.up = nn.ModuleList()
        rev = list(down_dims[::-1])
        for a, b in zip(rev[:-1], rev[1:], strict=True):
            self.up.append(
                nn.ModuleList(
                    [
                        FiLMResBlock(2 * a, b, cond_dim, kernel_size, n_groups),
                        FiLMResBlock(b, b, cond_dim, kernel_size, n_groups),
                        nn.ConvTranspose1d(b, b, 4, stride=2, padding=1),
                    ]
                )
            )
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
            nn.Conv1d(down_dims[0], input_dim, 1),
        )
        self.downsample_factor = 2 ** (len(down_dims) - 1)

    def forward(
        self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor
    ) -> torch.Tensor:
        if sample.shape[1] % self.downsample_factor:
            raise ValueError(f"horizon {sample.shape[1]} must be divisible by {self.downsample_factor}")
        if timestep.ndim == 0:
            timestep = timestep.expand(sample.shape[0])
        cond = torch.cat([self.step_encoder(timestep), global_cond], dim=-1)
        x = sample.transpose(1, 2)
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, cond), cond)
            skips.append(x)
            x = downsample(x)
        for block in self.mid:
            x = block(x, cond)
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(res2(res1(x, cond), cond))
        return self.final(x).transpose(1, 2)
