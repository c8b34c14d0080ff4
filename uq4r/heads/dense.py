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

from uq4r.contracts import DenseHead, QueryHead, Shape
from uq4r.heads.mlp import DEPTH_KEYS, residual_mlp2
from uq4r.registry import HEADS

__all__ = ["DenseDepthHead", "DepthFromDense"]


@HEADS.register("dense_depth", test_config={"dim": 16})
class DenseDepthHead(DenseHead):
    """Pyramid level (B, D, T, H_l, W_l) -> {"depth": (B, T, H_l, W_l) > 0}: conv3x3 -> GELU -> conv1x1 -> exp."""

    def __init__(self, dim: int, level: int = 0, hidden: int = 32) -> None:
        super().__init__()
        self.dim = dim
        self.level = int(level)
        self.net = nn.Sequential(nn.Conv2d(dim, hidden, 3, 1, 1), nn.GELU(), nn.Conv2d(hidden, 1, 1))

    def example_inputs(self, batch_size: int = 1) -> tuple[list[Tensor]]:
        """A 4-level pyramid of a 2-view clip, (batch_size, dim, 2, 6, 6) per level."""
        return ([torch.randn(batch_size, self.dim, 2, 6, 6) for _ in range(4)],)

    def provides(self) -> dict[str, Shape]:
        """{"depth": (B, T, h, w)} at the resolution of pyramid level ``self.level``."""
        return {"depth": ("B", "T", "h", "w")}

    def forward(self, pyramid: list[Tensor]) -> dict[str, Tensor]:
        """pyramid levels (B, D, T, H_l, W_l) -> {"depth": (B, T, H_l, W_l)} from level ``self.level``."""
        x = pyramid[self.level]
        B, D, T, H, W = x.shape
        # NHWC: oneDNN's convolutions are faster on it (see backbones/hybrid.py)
        y = self.net(x.permute(0, 2, 1, 3, 4).reshape(B * T, D, H, W).contiguous(memory_format=torch.channels_last))
        return {"depth": torch.exp(y.reshape(B, T, H, W))}


@HEADS.register("depth_from_dense", test_config={"dim": 16})
class DepthFromDense(QueryHead):
    """Source depth read from the dense depth map: d = exp(log D(uv, s) + r), r and the confidence from q_s.

    Used with ``input: qs_dense`` (the model samples the dense maps' logs at each query), so
    the per-query depth answers with what the dense, every-pixel supervision taught the
    backbone, while q_s adds a residual and the confidence. The residual starts near zero.
    """

    def __init__(self, dim: int, key: str = "depth", hidden: int = 64) -> None:
        super().__init__()
        self.dim = dim
        self.key = key
        self.mlp = residual_mlp2(dim, hidden, 2)

    def example_inputs(self, batch_size: int = 2) -> tuple[Tensor, dict[str, Tensor]]:
        """(q_s (batch_size, 5, dim), {key: sampled log-depth (batch_size, 5)})."""
        return torch.randn(batch_size, 5, self.dim), {self.key: torch.randn(batch_size, 5)}

    def provides(self) -> dict[str, Shape]:
        """depth, depth_raw (the log-depth), depth_conf, depth_conf_raw: all (B, Q)."""
        return dict.fromkeys(DEPTH_KEYS, ("B", "Q"))

    def forward(self, x: Tensor, dense: dict[str, Tensor]) -> dict[str, Tensor]:
        """x (B, Q, dim), dense {key: (B, Q) log-depth} -> depth (B, Q), depth_conf (B, Q), depth_raw, depth_conf_raw."""
        if self.key not in dense:
            raise KeyError(f"depth_from_dense reads the dense map '{self.key}', the model has {sorted(dense)}")
        raw = self.mlp(x)
        log_d = dense[self.key].to(raw.dtype) + raw[..., 0]
        return {
            "depth": torch.exp(log_d),
            "depth_raw": log_d,
            "depth_conf": 1.0 + torch.exp(raw[..., 1]),
            "depth_conf_raw": raw[..., 1],
        }
