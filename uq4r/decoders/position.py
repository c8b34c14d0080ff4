"""Absolute position of queries and target tokens (the paper is silent; see docs/architecture.md).

Attention over ``M_t`` can only regress an absolute target coordinate if keys/values know
where each token is. One shared module embeds normalized (u, v) with Fourier features and a
learned linear map; the same embedding is added to the target tokens and to ``q_s`` so a
query and the token at its location start out similar.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from uq4r.registry import POSITIONS

__all__ = ["FourierPosition", "token_centres"]


def token_centres(h: int, w: int, device=None, dtype=torch.float32) -> Tensor:
    """Normalized uv (align_corners=False) of the centres of an h x w token grid -> (h*w, 2)."""
    ys = (torch.arange(h, device=device, dtype=dtype) + 0.5) / h * 2 - 1
    xs = (torch.arange(w, device=device, dtype=dtype) + 0.5) / w * 2 - 1
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy], dim=-1).reshape(-1, 2)


@POSITIONS.register("fourier", test_config={"dim": 16, "num_freqs": 4}, aliases=["fourier_position"])
class FourierPosition(nn.Module):
    """uv (..., 2) in [-1, 1] -> learned projection of sin/cos Fourier features (..., dim)."""

    freqs: Tensor  # buffer (F,)

    def __init__(self, dim: int, num_freqs: int = 8) -> None:
        super().__init__()
        self.register_buffer("freqs", (2.0 ** torch.arange(num_freqs)) * math.pi, persistent=False)
        self.proj = nn.Linear(4 * num_freqs, dim)

    def example_inputs(self, batch_size: int = 2) -> tuple[Tensor]:
        """Random uv (batch_size, 5, 2)."""
        return (torch.rand(batch_size, 5, 2) * 2 - 1,)

    def forward(self, uv: Tensor) -> Tensor:
        """uv (..., 2) -> (..., dim)."""
        if uv.shape[-1] != 2:
            raise ValueError(f"uv must be (..., 2), got {tuple(uv.shape)}")
        # angles in at least float32: a bf16 uv is off by up to 1/256, ~1.6 rad at the 2^7 pi frequency
        work = torch.promote_types(uv.dtype, torch.float32)
        ang = uv.to(work)[..., None] * self.freqs.to(work)  # (..., 2, F)
        feats = torch.cat([ang.sin(), ang.cos()], dim=-1).flatten(-2)
        return self.proj(feats.to(self.proj.weight.dtype))
