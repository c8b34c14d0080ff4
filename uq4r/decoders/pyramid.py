"""Per-stage Linear + PixelShuffle feature pyramid (paper eq. pixel_shuffle, factors (4, 2, 1, 1))."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from uq4r.registry import PYRAMIDS

__all__ = ["PixelShufflePyramid"]


@PYRAMIDS.register(
    "pixel_shuffle_pyramid",
    test_config={"in_dims": (16, 16, 16, 16), "dim": 16, "factors": (2, 1, 1, 1)},
)
class PixelShufflePyramid(nn.Module):
    """Backbone tokens 4 x (B, T, h, w, C_l) -> pyramid 4 x (B, dim, T, h*s_l, w*s_l).

    Levels are laid out channels-last in memory (``torch.channels_last_3d``: the (B, T, H, W,
    D) rows are contiguous), so ``sample_views`` gathers each query's taps from a
    (B*T*H*W, D) view without a copy. The pixel shuffle is written as a reshape/permute of
    the projection's channel axis, identical to ``F.pixel_shuffle`` (channel c*f*f + a*f + b
    goes to sub-pixel (a, b) of channel c).
    """

    def __init__(
        self, in_dims: tuple[int, ...] | list[int], dim: int = 256, factors: tuple[int, ...] | list[int] = (4, 2, 1, 1)
    ) -> None:
        super().__init__()
        if len(in_dims) != len(factors):
            # in_dims has one entry per feature level the backbone returns (its out_layers)
            raise ValueError(
                f"pixel_shuffle_pyramid has {len(factors)} factors {tuple(factors)} but the backbone returns "
                f"{len(in_dims)} feature levels (widths {tuple(in_dims)}); give one factor per level "
                f"(model.pyramid.factors) or change the backbone's out_layers"
            )
        self.factors = tuple(int(f) for f in factors)
        self.dim = dim
        self.out_dims = (dim,) * len(self.factors)
        self.proj = nn.ModuleList(nn.Linear(c, dim * f * f) for c, f in zip(in_dims, self.factors))
        self._in_dims = tuple(in_dims)

    def example_inputs(self, batch_size: int = 1) -> tuple[list[Tensor]]:
        """Random tokens for a 2-view clip on a 2 x 3 grid."""
        return ([torch.randn(batch_size, 2, 2, 3, c) for c in self._in_dims],)

    def forward(self, layers: list[Tensor]) -> list[Tensor]:
        """layers 4 x (B, T, h, w, C_l) -> 4 x (B, dim, T, h*s, w*s)."""
        if len(layers) != len(self.proj):
            raise ValueError(f"expected {len(self.proj)} backbone layers, got {len(layers)}")
        out = []
        for x, proj, f in zip(layers, self.proj, self.factors):
            B, T, h, w, _ = x.shape
            y = proj(x)  # (B, T, h, w, dim*f*f)
            if f > 1:
                y = (
                    y.reshape(B, T, h, w, self.dim, f, f)
                    .permute(0, 1, 2, 5, 3, 6, 4)
                    .reshape(B, T, h * f, w * f, self.dim)
                )
            out.append(y.permute(0, 4, 1, 2, 3))  # (B, dim, T, H, W) view of channels-last rows
        return out
