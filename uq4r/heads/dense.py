"""Dense (per-pixel) heads on a pyramid level, computed once per clip in ``encode`` (a small-scale aid).

The paper supervises depth only at query points. At CPU scale that is too sparse a signal
for a from-scratch backbone (1-2k queries of ~50k pixels per step); a dense head on the
finest pyramid level lets a depth loss see every pixel (``dense_depth_silog``), which
trains the backbone features that the per-query depth head samples. The query interface
is unchanged: ``query(..., heads=["depth"])`` still answers depth from q_s.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from uq4r.registry import HEADS

__all__ = ["DenseDepthHead"]


@HEADS.register("dense_depth", test_config={"dim": 16})
class DenseDepthHead(nn.Module):
    """Pyramid level (B, D, T, H_l, W_l) -> {"depth": (B, T, H_l, W_l) > 0}: conv3x3 -> GELU -> conv1x1 -> exp."""

    def __init__(self, dim: int, level: int = 0, hidden: int = 32) -> None:
        super().__init__()
        self.dim = dim
        self.level = int(level)
        self.net = nn.Sequential(nn.Conv2d(dim, hidden, 3, 1, 1), nn.GELU(), nn.Conv2d(hidden, 1, 1))

    def example_inputs(self, batch_size: int = 1) -> tuple[list[Tensor]]:
        """A 4-level pyramid of a 2-view clip, (batch_size, dim, 2, 6, 6) per level."""
        return ([torch.randn(batch_size, self.dim, 2, 6, 6) for _ in range(4)],)

    def forward(self, pyramid: list[Tensor]) -> dict[str, Tensor]:
        """pyramid levels (B, D, T, H_l, W_l) -> {"depth": (B, T, H_l, W_l)} from level ``self.level``."""
        x = pyramid[self.level]
        B, D, T, H, W = x.shape
        y = self.net(x.permute(0, 2, 1, 3, 4).reshape(B * T, D, H, W))
        return {"depth": torch.exp(y.reshape(B, T, H, W))}
