"""Bilinear sampling of each query's own source view from a (B, D, T, H, W) feature volume."""

from __future__ import annotations

import torch
from torch import Tensor
from torch.nn import functional as F

__all__ = ["bilinear_taps", "sample_views"]


def bilinear_taps(uv: Tensor, height: int, width: int) -> tuple[Tensor, Tensor]:
    """uv (..., 2) in [-1, 1] -> (row-major pixel index (..., 4) long, weights (..., 4) fp32).

    ``grid_sample`` semantics with align_corners=False and border padding: pixel centre x
    sits at (x + 0.5) / W * 2 - 1, and coordinates outside the image are clamped to the
    border before interpolation. Weights are computed in at least fp32 whatever uv's dtype,
    because a bf16 coordinate is off by up to a pixel on a 256-wide map.
    """
    uv = uv.to(torch.promote_types(uv.dtype, torch.float32))
    x = (((uv[..., 0] + 1) * width - 1) * 0.5).clamp(0, width - 1)
    y = (((uv[..., 1] + 1) * height - 1) * 0.5).clamp(0, height - 1)
    x0, y0 = x.floor(), y.floor()
    wx, wy = x - x0, y - y0
    x0, y0 = x0.long(), y0.long()
    x1 = (x0 + 1).clamp_max(width - 1)
    y1 = (y0 + 1).clamp_max(height - 1)
    r0, r1 = y0 * width, y1 * width
    idx = torch.stack([r0 + x0, r0 + x1, r1 + x0, r1 + x1], dim=-1)
    w = torch.stack([(1 - wx) * (1 - wy), wx * (1 - wy), (1 - wx) * wy, wx * wy], dim=-1)
    return idx, w


def sample_views(volume: Tensor, uv: Tensor, view: Tensor) -> Tensor:
    """volume (B, D, T, H, W), uv (B, Q, 2) in [-1, 1], view (B, Q) long -> (B, Q, D).

    Equal to a bilinear ``grid_sample`` of view ``view`` at ``uv`` (align_corners=False,
    border padding), computed as one weighted gather: the four taps of every query index
    rows of the volume seen as a (B*T*H*W, D) table and ``embedding_bag`` sums them with
    the bilinear weights in one fused kernel (4-8x faster than a 3D ``grid_sample`` on CPU,
    no (Q, 4, D) intermediate). Channels-last volumes (``torch.channels_last_3d``, what the
    pyramid produces) are read in place; others are copied once per call. Gradients reach
    the volume and, through the weights, ``uv`` (bf16 weight gradients on CUDA need a torch
    newer than mid-2026; training never asks for them, as query coordinates are data).
    """
    if volume.ndim != 5 or uv.ndim != 3 or uv.shape[-1] != 2 or view.shape != uv.shape[:2]:
        raise ValueError(
            f"expected volume (B, D, T, H, W), uv (B, Q, 2), view (B, Q); got "
            f"{tuple(volume.shape)}, {tuple(uv.shape)}, {tuple(view.shape)}"
        )
    B, D, T, H, W = volume.shape
    table = volume.permute(0, 2, 3, 4, 1).reshape(B * T * H * W, D)
    idx, w = bilinear_taps(uv, H, W)
    frame = torch.arange(B, device=view.device)[:, None] * T + view  # (B, Q) row block of (b, view)
    idx = idx + (frame * (H * W))[..., None]
    out = F.embedding_bag(idx.reshape(-1, 4), table, per_sample_weights=w.reshape(-1, 4).to(table.dtype), mode="sum")
    return out.reshape(B, -1, D)
