"""Learned absolute position embeddings on a square grid, resampled to another patch grid (DINOv2 style)."""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["resample_abs_pos_embed"]


def resample_abs_pos_embed(pos_embed: Tensor, h: int, w: int, offset: float = 0.0, antialias: bool = False) -> Tensor:
    """pos_embed (1, 1 + M*M, C) with the cls entry first -> (1, 1 + h*w, C), bicubic on the M x M grid.

    ``offset`` > 0 is DINOv2's kludge (DA3 uses 0.1): the kernel is given the scale
    ``(h + offset) / M`` instead of the output size, which shifts the sample points
    slightly; VGGT configures DINOv2 with no offset and antialias. The square grid of the
    same size is returned as is (same tensor), as both references do.
    """
    if pos_embed.ndim != 3 or pos_embed.shape[0] != 1:
        raise ValueError(f"pos_embed must be (1, 1 + M*M, C), got {tuple(pos_embed.shape)}")
    n = pos_embed.shape[1] - 1
    M = math.isqrt(n)
    if M * M != n:
        raise ValueError(f"pos_embed holds {n} grid entries after the cls entry, not a square grid")
    if h * w == n and h == w:
        return pos_embed
    pe = pos_embed.float()  # bicubic in float32 whatever the model dtype
    grid = pe[:, 1:].reshape(1, M, M, -1).permute(0, 3, 1, 2)
    kw: dict[str, Any] = {"scale_factor": ((h + offset) / M, (w + offset) / M)} if offset else {"size": (h, w)}
    grid = F.interpolate(grid, mode="bicubic", antialias=antialias, **kw)
    if tuple(grid.shape[-2:]) != (h, w):
        raise ValueError(f"position embedding resampled to {tuple(grid.shape[-2:])}, expected {(h, w)}")
    grid = grid.permute(0, 2, 3, 1).reshape(1, h * w, -1)
    return torch.cat((pe[:, :1], grid), dim=1).to(pos_embed.dtype)
