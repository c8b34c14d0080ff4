"""Query heads: two-layer ReLU MLPs (hidden 64) on q_c or q_s, as in the supplementary."""
from __future__ import annotations

import torch
from torch import Tensor, nn

from uq4r.heads.activations import get_activation
from uq4r.registry import HEADS

__all__ = ["mlp2", "MLPHead", "DepthHead"]


def mlp2(dim: int, hidden: int, out: int) -> nn.Sequential:
    """Linear(dim, hidden) -> ReLU -> Linear(hidden, out)."""
    return nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, out))


@HEADS.register("mlp", test_config={"dim": 16, "out_channels": 3, "key": "point", "activation": "inv_log"})
class MLPHead(nn.Module):
    """Generic query head: x (B, Q, dim) -> {key: act(raw), key + "_raw": raw}.

    ``out_channels == 1`` squeezes the channel axis so scalars come out as (B, Q).
    """

    def __init__(self, dim: int, out_channels: int, key: str = "out", activation: str = "identity", hidden: int = 64) -> None:
        super().__init__()
        self.key = key
        self.dim = dim
        self.out_channels = out_channels
        self.activation_name = activation
        self.act = get_activation(activation)
        self.mlp = mlp2(dim, hidden, out_channels)

    def example_inputs(self, batch_size: int = 2) -> tuple[Tensor]:
        """Random query features (batch_size, 5, dim)."""
        return (torch.randn(batch_size, 5, self.dim),)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        """x (B, Q, dim) -> {key: (B, Q, C) or (B, Q), key_raw: same}."""
        raw = self.mlp(x)
        if self.out_channels == 1:
            raw = raw.squeeze(-1)
        return {self.key: self.act(raw), f"{self.key}_raw": raw}


@HEADS.register("depth", test_config={"dim": 16})
class DepthHead(nn.Module):
    """Source depth from q_s: d = exp(raw0), confidence 1 + exp(raw1) -> {depth, depth_conf, depth_conf_logit}."""

    def __init__(self, dim: int, hidden: int = 64) -> None:
        super().__init__()
        self.dim = dim
        self.mlp = mlp2(dim, hidden, 2)

    def example_inputs(self, batch_size: int = 2) -> tuple[Tensor]:
        """Random query features (batch_size, 5, dim)."""
        return (torch.randn(batch_size, 5, self.dim),)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        """x (B, Q, dim) -> depth (B, Q) > 0, depth_conf (B, Q) >= 1, depth_raw, depth_conf_logit."""
        raw = self.mlp(x)
        return {
            "depth": torch.exp(raw[..., 0]),
            "depth_raw": raw[..., 0],
            "depth_conf": 1.0 + torch.exp(raw[..., 1]),
            "depth_conf_logit": raw[..., 1],
        }
