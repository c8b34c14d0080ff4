"""Scale-invariant log-depth loss on source depth (a small-scale training aid, not in the paper).

``g_i = log d_i - log d*_i`` over a clip's valid queries; ``L = mean g^2 - lam (mean g)^2``
(Eigen et al.'s scale-invariant error without the square root, whose gradient blows up
near 0). ``lam = 1`` ignores the global scale entirely; the default 0.5 keeps half of it,
so the prediction stays in the clip's normalized units that the point head shares. Unlike
the relative L1 (weights 1/d*), it does not pull predictions low, and it rewards depth
*ordering* across the image, which a position prior cannot fake. Meant for the dense
``uniform`` query set (``queries: uniform``), where many pixels per view are available.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from uq4r.contracts import Requirement
from uq4r.losses.base import LossTerm, LossValue, masked_mean, require, require_output
from uq4r.losses.confidence_l1 import DEPTH_HEAD, gather_source_depth
from uq4r.registry import LOSSES

__all__ = ["DepthSILogLoss", "DenseDepthSILogLoss", "silog"]


def silog(g: torch.Tensor, valid: torch.Tensor, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Log-depth residuals g (B, N), valid (B, N) -> (per-clip mean g^2 - lam (mean g)^2 (B,), log RMSE ())."""
    g = torch.where(valid, g, torch.zeros_like(g))
    mean_g = masked_mean(g, valid, dim=1)
    return masked_mean(g * g, valid, dim=1) - lam * mean_g * mean_g, masked_mean(g.detach() ** 2, valid).sqrt()


@LOSSES.register("depth_silog", test_config={})
class DepthSILogLoss(LossTerm):
    """Scale-invariant log loss between predicted source depth (B, Q) and the depth map of view s."""

    requires_batch = ("query_uv", "query_s", "depth", "depth_valid")

    def __init__(
        self,
        weight: float | None = None,
        overrides: Mapping[str, float] | None = None,
        lam: float = 0.5,
        queries: str = "sampled",
        min_depth: float = 1e-6,
    ) -> None:
        super().__init__(weight, overrides, queries)
        if not 0.0 <= lam <= 1.0:
            raise ValueError(f"lam must lie in [0, 1], got {lam}")
        self.lam = float(lam)
        self.min_depth = float(min_depth)

    def requirements(self) -> list[Requirement]:
        """out.depth (B, Q)."""
        return [Requirement("depth", ("B", "Q"), "depth", DEPTH_HEAD)]

    def compute(self, out: Any, enc: Any, batch: Mapping[str, Any]) -> LossValue:
        """out.depth (B, Q); batch query_uv/query_s, depth/depth_valid (B, T, H, W) -> LossValue."""
        uv = require(batch, "query_uv", (None, None, 2))
        B, Q = uv.shape[:2]
        s = require(batch, "query_s", (B, Q), torch.long)
        depth = require(batch, "depth", (B, None, None, None))
        depth_valid = require(batch, "depth_valid", tuple(depth.shape), torch.bool)
        pred = require_output(getattr(out, "depth", None), "depth", (B, Q))
        gt, valid = gather_source_depth(depth, depth_valid, uv, s)
        valid = valid & torch.isfinite(pred) & (pred > 0)
        g = torch.log(pred.clamp_min(self.min_depth)) - torch.log(gt.clamp_min(self.min_depth))
        per_sample, log_rmse = silog(g, valid, self.lam)
        return LossValue(per_sample, valid.any(1), {"log_rmse": log_rmse, "valid_fraction": valid.float().mean()})


@LOSSES.register("dense_depth_silog", test_config={})
class DenseDepthSILogLoss(LossTerm):
    """Scale-invariant log loss on every valid pixel between ``enc.dense["depth"]`` (upsampled) and the depth maps."""

    requires_batch = ("depth", "depth_valid")

    def __init__(
        self,
        weight: float | None = None,
        overrides: Mapping[str, float] | None = None,
        lam: float = 0.5,
        key: str = "depth",
        min_depth: float = 1e-6,
        queries: str = "sampled",
    ) -> None:
        # queries: "sampled" reads the clip's own encoding; "images" the extra single-view depth
        # images of data.train.depth_images (their own encoding, B * N samples)
        super().__init__(weight, overrides, queries)
        if not 0.0 <= lam <= 1.0:
            raise ValueError(f"lam must lie in [0, 1], got {lam}")
        self.lam, self.key, self.min_depth = float(lam), str(key), float(min_depth)

    def requirements(self) -> list[Requirement]:
        """enc.dense[key] (B, T, h, w) from the dense head of that name."""
        return [Requirement(self.key, ("B", "T", "h", "w"), self.key, "{name: dense_depth}", source="dense")]

    def compute(self, out: Any, enc: Any, batch: Mapping[str, Any]) -> LossValue:
        """enc.dense[key] (B, T, h, w); batch depth/depth_valid (B, T, H, W) -> LossValue."""
        depth = require(batch, "depth", (None, None, None, None))
        B, T, H, W = depth.shape
        valid = require(batch, "depth_valid", (B, T, H, W), torch.bool)
        dense = getattr(enc, "dense", {}) or {}
        if self.key not in dense:
            raise KeyError(
                f"dense_depth_silog needs enc.dense['{self.key}']: add model.dense_heads.{self.key}: "
                f"{{name: dense_depth}} (dense outputs: {sorted(dense)})"
            )
        pred = dense[self.key].float()
        if pred.shape[:2] != (B, T) or pred.ndim != 4:
            raise ValueError(f"enc.dense['{self.key}'] must be (B={B}, T={T}, h, w), got {tuple(pred.shape)}")
        # log-depth upsampled to the ground truth's pixels (bilinear, align_corners=False like the sampling)
        logp = torch.nn.functional.interpolate(
            torch.log(pred.clamp_min(self.min_depth)), size=(H, W), mode="bilinear", align_corners=False
        )
        gt = depth.float()
        valid = valid & torch.isfinite(gt) & (gt > 0)
        g = (logp - torch.log(gt.clamp_min(self.min_depth))).reshape(B, -1)
        v = valid.reshape(B, -1)
        per_sample, log_rmse = silog(g, v, self.lam)
        return LossValue(per_sample, v.any(1), {"log_rmse": log_rmse})
