"""Bilinear sampling of each query's own source view from a (B, D, T, H, W) feature volume."""
from __future__ import annotations

import torch
from torch import Tensor
from torch.nn import functional as F

__all__ = ["sample_views"]


def sample_views(volume: Tensor, uv: Tensor, view: Tensor) -> Tensor:
    """volume (B, D, T, H, W), uv (B, Q, 2) in [-1, 1], view (B, Q) long -> (B, Q, D).

    Views sit on the depth axis of a 3D ``grid_sample``; the depth coordinate is the exact
    centre of the requested slice, so the result is bilinear in (u, v) within that view
    (align_corners=False, border padding for queries outside the image).
    """
    B, D, T, H, W = volume.shape
    z = (view.to(uv.dtype) + 0.5) / T * 2 - 1
    grid = torch.cat([uv, z[..., None]], dim=-1).reshape(B, 1, 1, -1, 3)
    out = F.grid_sample(volume, grid.to(volume.dtype), mode="bilinear", padding_mode="border", align_corners=False)
    return out.reshape(B, D, -1).transpose(1, 2)
