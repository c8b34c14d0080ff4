"""Confidence-weighted relative L1 on source depth (L_d) and target-time 3D point (L_P).

Supplementary "Depth and 3D point": ``r_d = |d - d*| / (|d*| + 1e-6)``,
``r_P = ||P - P*||_1 / (|P*_z| + 1e-6)``; residuals above 3 are discarded, then the top 1%
when more than 1000 valid points remain (per clip); with logit z and ``c = 1 + exp(z)`` each
kept query contributes ``r c - 0.1 log c``; the clip's loss is the mean over kept queries.

Choices where the paper is silent:
- Source-depth ground truth is the depth map of view s at the query's nearest pixel centre;
  it is valid where that pixel is inside the image, ``depth_valid`` and > 0. It does not
  depend on ``query_valid`` (that flag speaks about the target-side fields).
- The point term supervises every ``query_valid`` query, visible in view t or not: P* is the
  target-time position of the source point, defined under occlusion too.
- Outlier rejection is decided on the raw residual without gradient.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from uq4r.contracts import Requirement
from uq4r.geometry import normalized_to_pixel
from uq4r.losses.base import (
    LossTerm,
    LossValue,
    confidence_weighted,
    discard_outliers,
    masked_mean,
    require,
    require_output,
)
from uq4r.registry import LOSSES

__all__ = ["DepthLoss", "PointLoss", "gather_source_depth", "confidence_l1", "DEPTH_HEAD", "POINT_HEADS"]

# the head configs (base.yaml's) that provide what these terms read; named in composition errors
DEPTH_HEAD = "{name: depth, input: qs}"
POINT_HEADS = {
    "point": "{name: mlp, out_channels: 3, activation: inv_log}",
    "point_conf": "{name: mlp, out_channels: 1, activation: expp1}",
}


def gather_source_depth(depth: Tensor, depth_valid: Tensor, uv: Tensor, s: Tensor) -> tuple[Tensor, Tensor]:
    """depth/depth_valid (B, T, H, W), uv (B, Q, 2) normalized, s (B, Q) -> (d* (B, Q), valid (B, Q)).

    Nearest pixel centre of view s; out-of-image queries are invalid (their d* is 0).
    """
    if depth.ndim != 4 or depth_valid.shape != depth.shape:
        raise ValueError(
            f"depth and depth_valid must be (B, T, H, W), got {tuple(depth.shape)}, {tuple(depth_valid.shape)}"
        )
    B, T, H, W = depth.shape
    if uv.ndim != 3 or uv.shape[0] != B or uv.shape[2] != 2 or s.shape != uv.shape[:2]:
        raise ValueError(f"uv must be (B={B}, Q, 2) and s (B, Q), got {tuple(uv.shape)}, {tuple(s.shape)}")
    xy = torch.round(normalized_to_pixel(uv.float(), H, W))
    inside = (xy[..., 0] >= 0) & (xy[..., 0] <= W - 1) & (xy[..., 1] >= 0) & (xy[..., 1] <= H - 1)
    inside = inside & (s >= 0) & (s < T)
    x = xy[..., 0].clamp(0, W - 1).long()
    y = xy[..., 1].clamp(0, H - 1).long()
    flat = (s.long().clamp(0, T - 1) * H + y) * W + x  # (B, Q) index into T*H*W
    d = depth.reshape(B, T * H * W).float().gather(1, flat)
    ok = depth_valid.reshape(B, T * H * W).gather(1, flat)
    valid = inside & ok & torch.isfinite(d) & (d > 0)
    return torch.where(valid, d, torch.zeros_like(d)), valid


def confidence_l1(
    residual: Tensor,
    logit: Tensor,
    valid: Tensor,
    conf_reg: float = 0.1,
    max_residual: float = 3.0,
    top_fraction: float = 0.01,
    min_count: int = 1000,
) -> tuple[Tensor, Tensor, Tensor]:
    """residual, logit, valid (B, Q) -> (per-clip loss (B,), available (B,), kept mask (B, Q))."""
    if residual.shape != logit.shape or residual.shape != valid.shape or residual.ndim != 2:
        raise ValueError(
            f"residual, logit and valid must all be (B, Q), got {tuple(residual.shape)}, {tuple(logit.shape)}, {tuple(valid.shape)}"
        )
    keep = discard_outliers(residual.detach(), valid, max_residual, top_fraction, min_count)
    per_query = confidence_weighted(residual, logit, conf_reg)
    return masked_mean(per_query, keep, dim=1), keep.any(1), keep


def _logit(out: Any, conf_field: str, logit_key: str, shape: tuple[int, int]) -> Tensor:
    """The confidence logit (B, Q): the raw head output when present, else log(c - 1)."""
    raw = getattr(out, "raw", {}) or {}
    if logit_key in raw:
        return require_output(raw[logit_key], logit_key, shape)
    conf = require_output(getattr(out, conf_field, None), conf_field, shape)
    return torch.log((conf - 1.0).clamp_min(1e-12))


class _ConfidenceL1(LossTerm):
    """Shared hyper-parameters of the two confidence-weighted L1 terms."""

    def __init__(
        self,
        weight: float | None = None,
        overrides: Mapping[str, float] | None = None,
        conf_reg: float = 0.1,
        max_residual: float = 3.0,
        top_fraction: float = 0.01,
        min_count: int = 1000,
        eps: float = 1e-6,
        queries: str = "sampled",
    ) -> None:
        super().__init__(weight, overrides, queries)
        if not 0.0 <= top_fraction < 1.0:
            raise ValueError(f"top_fraction must lie in [0, 1), got {top_fraction}")
        self.conf_reg = float(conf_reg)
        self.max_residual = float(max_residual)
        self.top_fraction = float(top_fraction)
        self.min_count = int(min_count)
        self.eps = float(eps)

    def _reduce(self, residual: Tensor, logit: Tensor, valid: Tensor) -> LossValue:
        per_sample, available, keep = confidence_l1(
            residual, logit, valid, self.conf_reg, self.max_residual, self.top_fraction, self.min_count
        )
        logs = {
            "residual": masked_mean(residual.detach(), keep),
            "kept_fraction": keep.sum() / valid.sum().clamp_min(1),
        }
        return LossValue(per_sample, available, logs)


@LOSSES.register("depth", test_config={})
class DepthLoss(_ConfidenceL1):
    """Source depth L_d: confidence-weighted relative L1 against the depth map of view s."""

    requires_batch = ("query_uv", "query_s", "depth", "depth_valid")

    def requirements(self) -> list[Requirement]:
        """out.depth (B, Q) and out.depth_conf (B, Q) (its raw logit depth_conf_raw when present)."""
        return [
            Requirement("depth", ("B", "Q"), "depth", DEPTH_HEAD),
            Requirement("depth_conf", ("B", "Q"), "depth", DEPTH_HEAD),
        ]

    def compute(self, out: Any, enc: Any, batch: Mapping[str, Any]) -> LossValue:
        """out.depth (B, Q), raw depth_conf_raw (B, Q); batch depth (B, T, H, W) -> LossValue."""
        uv = require(batch, "query_uv", (None, None, 2))
        B, Q = uv.shape[:2]
        s = require(batch, "query_s", (B, Q), torch.long)
        depth = require(batch, "depth", (B, None, None, None))
        depth_valid = require(batch, "depth_valid", tuple(depth.shape), torch.bool)
        pred = require_output(getattr(out, "depth", None), "depth", (B, Q))
        logit = _logit(out, "depth_conf", "depth_conf_raw", (B, Q))
        gt, valid = gather_source_depth(depth, depth_valid, uv, s)
        residual = (pred - gt).abs() / (gt.abs() + self.eps)
        return self._reduce(residual, logit, valid)


@LOSSES.register("point", test_config={})
class PointLoss(_ConfidenceL1):
    """Target-time 3D point L_P: confidence-weighted L1 relative to |P*_z|."""

    requires_batch = ("query_uv", "target_point", "query_valid")

    def requirements(self) -> list[Requirement]:
        """out.point (B, Q, 3) and out.point_conf (B, Q) (its raw logit point_conf_raw when present)."""
        return [
            Requirement("point", ("B", "Q", 3), "point", POINT_HEADS["point"]),
            Requirement("point_conf", ("B", "Q"), "point_conf", POINT_HEADS["point_conf"]),
        ]

    def compute(self, out: Any, enc: Any, batch: Mapping[str, Any]) -> LossValue:
        """out.point (B, Q, 3), raw point_conf_raw (B, Q); batch target_point (B, Q, 3) -> LossValue."""
        uv = require(batch, "query_uv", (None, None, 2))
        B, Q = uv.shape[:2]
        gt = require(batch, "target_point", (B, Q, 3)).float()
        valid = require(batch, "query_valid", (B, Q), torch.bool)
        pred = require_output(getattr(out, "point", None), "point", (B, Q, 3))
        logit = _logit(out, "point_conf", "point_conf_raw", (B, Q))
        valid = valid & torch.isfinite(gt).all(-1)
        gt = torch.where(valid[..., None], gt, torch.zeros_like(gt))
        residual = (pred - gt).abs().sum(-1) / (gt[..., 2].abs() + self.eps)
        return self._reduce(residual, logit, valid)
