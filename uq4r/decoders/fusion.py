"""Source fusion decoders: sampled pyramid features 4 x (B, Q, D_l) -> q_s (B, Q, dim)."""

from __future__ import annotations

from typing import cast

import torch
from torch import Tensor, nn

from uq4r.decoders.ffn import FFN
from uq4r.layers.fused import linear_bias, linear_of_concat
from uq4r.registry import FUSIONS

__all__ = ["GatedFusion", "SingleScaleFusion", "ConcatMLPFusion"]

_TEST = {"in_dims": (16, 16, 16, 16), "dim": 16}


def _example(in_dims, batch_size: int) -> tuple[list[Tensor]]:
    return ([torch.randn(batch_size, 5, c) for c in in_dims],)


@FUSIONS.register("gated", test_config=_TEST)
class GatedFusion(nn.Module):
    """The paper's gated fusion, finest -> deepest.

    ``h1 = f1``; for k = 2..4: ``h~ = W_h h``, ``g = sigmoid(W_g [h~; f_k])``,
    ``z = g * h~ + (1 - g) * f_k``, ``h = FFN(LN(z))``. ``q_s = h4`` (projected to ``dim``
    if the deepest level has another width).
    """

    def __init__(self, in_dims: tuple[int, ...] | list[int], dim: int = 256, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        in_dims = tuple(in_dims)
        self.in_dims = in_dims
        self.w_h = nn.ModuleList(nn.Linear(in_dims[k - 1], in_dims[k]) for k in range(1, len(in_dims)))
        self.w_g = nn.ModuleList(nn.Linear(2 * in_dims[k], in_dims[k]) for k in range(1, len(in_dims)))
        self.norms = nn.ModuleList(nn.LayerNorm(in_dims[k]) for k in range(1, len(in_dims)))
        self.ffns = nn.ModuleList(
            FFN(in_dims[k], int(in_dims[k] * mlp_ratio), in_dims[k]) for k in range(1, len(in_dims))
        )
        self.out = nn.Identity() if in_dims[-1] == dim else nn.Linear(in_dims[-1], dim)

    def example_inputs(self, batch_size: int = 2) -> tuple[list[Tensor]]:
        """Random sampled features 4 x (batch_size, 5, D_l)."""
        return _example(self.in_dims, batch_size)

    def forward(self, feats: list[Tensor]) -> Tensor:
        """feats 4 x (B, Q, D_l), finest first -> q_s (B, Q, dim)."""
        if len(feats) != len(self.in_dims):
            raise ValueError(f"gated fusion expects {len(self.in_dims)} levels, got {len(feats)}")
        h = feats[0]
        for k in range(1, len(feats)):
            h_t = linear_bias(h, cast(nn.Linear, self.w_h[k - 1]))
            w_g = cast(nn.Linear, self.w_g[k - 1])  # w_g holds only Linears
            g = torch.sigmoid(linear_of_concat(w_g, h_t, feats[k]))
            z = torch.lerp(feats[k], h_t, g)  # g * h_t + (1 - g) * f_k in one pass
            h = self.ffns[k - 1](self.norms[k - 1](z))
        return self.out(h)


@FUSIONS.register("single_scale", test_config=_TEST)
class SingleScaleFusion(nn.Module):
    """The "w/o multi-scale" ablation: q_s from one pyramid level (default the deepest), LN + FFN."""

    def __init__(
        self, in_dims: tuple[int, ...] | list[int], dim: int = 256, level: int = -1, mlp_ratio: float = 4.0
    ) -> None:
        super().__init__()
        self.in_dims = tuple(in_dims)
        self.level = level
        c = self.in_dims[level]
        self.norm = nn.LayerNorm(c)
        self.ffn = FFN(c, int(c * mlp_ratio), dim)

    def example_inputs(self, batch_size: int = 2) -> tuple[list[Tensor]]:
        """Random sampled features 4 x (batch_size, 5, D_l)."""
        return _example(self.in_dims, batch_size)

    def forward(self, feats: list[Tensor]) -> Tensor:
        """feats 4 x (B, Q, D_l) -> q_s (B, Q, dim) from level ``self.level`` only."""
        return self.ffn(self.norm(feats[self.level]))


@FUSIONS.register("concat_mlp", test_config=_TEST)
class ConcatMLPFusion(nn.Module):
    """Alternative fusion: concatenate every level, LN, two-layer MLP to ``dim``."""

    def __init__(self, in_dims: tuple[int, ...] | list[int], dim: int = 256, mlp_ratio: float = 2.0) -> None:
        super().__init__()
        self.in_dims = tuple(in_dims)
        c = sum(self.in_dims)
        self.norm = nn.LayerNorm(c)
        self.mlp = FFN(c, int(dim * mlp_ratio), dim)

    def example_inputs(self, batch_size: int = 2) -> tuple[list[Tensor]]:
        """Random sampled features 4 x (batch_size, 5, D_l)."""
        return _example(self.in_dims, batch_size)

    def forward(self, feats: list[Tensor]) -> Tensor:
        """feats 4 x (B, Q, D_l) -> q_s (B, Q, dim)."""
        return self.mlp(self.norm(torch.cat(feats, dim=-1)))
