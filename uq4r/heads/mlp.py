"""Query heads: two-layer ReLU MLPs (hidden 64) on q_c or q_s, as in the supplementary."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from uq4r.contracts import QueryHead, Shape
from uq4r.heads.activations import get_activation
from uq4r.registry import HEADS

__all__ = ["mlp2", "residual_mlp2", "MLPHead", "DepthHead", "DEPTH_KEYS"]

# the outputs of every source-depth head (the depth and confidence losses read depth / depth_conf)
DEPTH_KEYS = ("depth", "depth_raw", "depth_conf", "depth_conf_raw")


def mlp2(dim: int, hidden: int, out: int) -> nn.Sequential:
    """Linear(dim, hidden) -> ReLU -> Linear(hidden, out)."""
    return nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, out))


def residual_mlp2(dim: int, hidden: int, out: int) -> nn.Sequential:
    """``mlp2`` whose last layer starts near zero: a residual on a base value (not zero, so every weight learns)."""
    net = mlp2(dim, hidden, out)
    last = net[-1]
    assert isinstance(last, nn.Linear)  # mlp2 ends in a Linear
    nn.init.normal_(last.weight, std=1e-3)
    nn.init.zeros_(last.bias)
    return net


@HEADS.register("mlp", test_config={"dim": 16, "out_channels": 3, "key": "point", "activation": "inv_log"})
class MLPHead(QueryHead):
    """Generic query head: x (B, Q, dim) -> {key: act(raw), key + "_raw": raw}.

    ``out_channels == 1`` squeezes the channel axis so scalars come out as (B, Q).
    """

    def __init__(
        self, dim: int, out_channels: int, key: str = "out", activation: str = "identity", hidden: int = 64
    ) -> None:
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

    def provides(self) -> dict[str, Shape]:
        """{key: (B, Q, C) or (B, Q) when C == 1, key_raw: the same shape}."""
        shape: Shape = ("B", "Q") if self.out_channels == 1 else ("B", "Q", self.out_channels)
        return {self.key: shape, f"{self.key}_raw": shape}

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        """x (B, Q, dim) -> {key: (B, Q, C) or (B, Q), key_raw: same}."""
        raw = self.mlp(x)
        if self.out_channels == 1:
            raw = raw.squeeze(-1)
        return {self.key: self.act(raw), f"{self.key}_raw": raw}


@HEADS.register("depth", test_config={"dim": 16})
class DepthHead(QueryHead):
    """Source depth from q_s: d = exp(raw0), confidence 1 + exp(raw1) -> {depth, depth_raw, depth_conf, depth_conf_raw}."""

    def __init__(self, dim: int, hidden: int = 64) -> None:
        super().__init__()
        self.dim = dim
        self.mlp = mlp2(dim, hidden, 2)

    def example_inputs(self, batch_size: int = 2) -> tuple[Tensor]:
        """Random query features (batch_size, 5, dim)."""
        return (torch.randn(batch_size, 5, self.dim),)

    def provides(self) -> dict[str, Shape]:
        """depth, depth_raw, depth_conf, depth_conf_raw: all (B, Q)."""
        return dict.fromkeys(DEPTH_KEYS, ("B", "Q"))

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        """x (B, Q, dim) -> depth (B, Q) > 0, depth_conf (B, Q) >= 1, depth_raw, depth_conf_raw."""
        raw = self.mlp(x)
        return {
            "depth": torch.exp(raw[..., 0]),
            "depth_raw": raw[..., 0],
            "depth_conf": 1.0 + torch.exp(raw[..., 1]),
            "depth_conf_raw": raw[..., 1],
        }
