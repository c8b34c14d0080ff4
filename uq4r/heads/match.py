"""Correspondence heads that start from a position instead of regressing it (small-scale aids).

The paper's corr head maps q_c to the target position directly; a from-scratch model at CPU
scale does not learn that map within its budget (it scores worse than predicting no 2D
motion). These heads add a q_c residual to a position the model already has: the matcher's
soft-argmax (``corr_from_match``, ``input: qc_match``) or the query's own source position
(``corr_offset``, ``input: qc_uv``, i.e. the head predicts the 2D displacement). Their
residual layer starts near zero.
"""

from __future__ import annotations

import torch
from torch import Tensor

from uq4r.contracts import QueryHead, Shape
from uq4r.heads.mlp import residual_mlp2
from uq4r.registry import HEADS

__all__ = ["CorrFromPosition", "CorrFromMatch"]


class CorrFromPosition(QueryHead):
    """(q_c (B, Q, D), base uv (B, Q, 2)) -> {key: base + MLP(q_c) (B, Q, 2)} in normalized coordinates."""

    def __init__(self, dim: int, key: str = "corr", hidden: int = 64) -> None:
        super().__init__()
        self.dim = dim
        self.key = key
        self.mlp = residual_mlp2(dim, hidden, 2)

    def example_inputs(self, batch_size: int = 2) -> tuple[Tensor, Tensor]:
        """(q_c (batch_size, 5, dim), base uv (batch_size, 5, 2))."""
        return torch.randn(batch_size, 5, self.dim), torch.rand(batch_size, 5, 2) * 2 - 1

    def provides(self) -> dict[str, Shape]:
        """{key: (B, Q, 2)} normalized target coordinates."""
        return {self.key: ("B", "Q", 2)}

    def forward(self, x: Tensor, base: Tensor) -> dict[str, Tensor]:
        """x (B, Q, D), base (B, Q, 2) -> {key: (B, Q, 2)}."""
        if base.shape != (*x.shape[:-1], 2):
            raise ValueError(f"{type(self).__name__}: base uv must be {(*x.shape[:-1], 2)}, got {tuple(base.shape)}")
        return {self.key: base.to(x.dtype) + self.mlp(x)}


class CorrFromMatch(CorrFromPosition):
    """(q_c, matcher output {"uv", "logits"}) -> {key: match uv + MLP(q_c)}; in training also the matching logits.

    ``match_logits`` (B, Q, K) over the K searched cells, their level indices ``match_cells``
    (B, Q, K) and the level's ``match_size`` (h, w) feed the ``match_nll`` loss (cross-entropy at
    the true target cell), a direct signal for matching features; they are returned in training
    mode only, because at inference a dense query grid would hold K logits per query.
    """

    def example_inputs(self, batch_size: int = 2) -> tuple[Tensor, dict[str, Tensor]]:  # type: ignore[override]
        """(q_c (batch_size, 5, dim), {"uv": (batch_size, 5, 2), "logits", "cells": (batch_size, 5, 12), "size"})."""
        match = {
            "uv": torch.rand(batch_size, 5, 2) * 2 - 1,
            "logits": torch.randn(batch_size, 5, 12),
            "cells": torch.arange(12).expand(batch_size, 5, 12),
            "size": torch.tensor([3, 4]),
        }
        return torch.randn(batch_size, 5, self.dim), match

    def provides(self) -> dict[str, Shape]:
        """{key: (B, Q, 2)}; in training mode also match_logits, match_cells (B, Q, K) and match_size (2,)."""
        out: dict[str, Shape] = {self.key: ("B", "Q", 2)}
        if self.training:
            out.update(match_logits=("B", "Q", "K"), match_cells=("B", "Q", "K"), match_size=(2,))
        return out

    def forward(self, x: Tensor, match: dict[str, Tensor]) -> dict[str, Tensor]:  # type: ignore[override]
        """x (B, Q, D), match {"uv": (B, Q, 2), "logits", "cells": (B, Q, K), "size"} -> {key: (B, Q, 2)[, match_*]}."""
        if not isinstance(match, dict) or "uv" not in match:
            raise ValueError(f"{type(self).__name__} reads the matcher's output {{'uv', 'logits'}} (input: qc_match)")
        out = super().forward(x, match["uv"])
        if self.training and "logits" in match:
            out.update(match_logits=match["logits"], match_cells=match["cells"], match_size=match["size"])
        return out


HEADS.register("corr_from_match", test_config={"dim": 16})(CorrFromMatch)
HEADS.register("corr_offset", test_config={"dim": 16})(CorrFromPosition)
