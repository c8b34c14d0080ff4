"""Confidence-aware 2D correspondence loss L_f (supplementary "2D correspondence").

Matching error ``e = ||f - f*||_2`` in normalized [-1, 1]^2 coordinates through the robust
kernel ``rho(e) = c_s^a ((e / c_s)^2 + 1)^(a / 2)`` (a = 0.5, c_s = 1e-4), plus binary
cross-entropy on the visibility logit and on the within-one-pixel logit (weight 0.01 each);
source-valid but target-occluded queries keep weight 0.2 in the matching term.

``corr_conf`` channels (model contract): [visibility, within-one-pixel, precision_x, precision_y].

Choices where the paper is silent:
- Precision (``precision="whiten"``, default): with ``p_i = 1 + exp(z_i)`` per axis the
  kernel sees the whitened error ``e_w^2 = p_x dx^2 + p_y dy^2`` and the term adds
  ``-conf_reg mean_i log p_i`` (conf_reg 0.1, as for depth/point confidence). With p = 1
  this is the paper's rho(e) plus a constant; ``precision="none"`` uses rho(e) alone.
- Matching runs on every ``query_valid`` query (f* is the unclipped projection, defined
  when occluded or outside the image) with weight 1 if ``target_visible`` else 0.2, summed
  and divided by the number of valid queries (a clip of only occluded tracks keeps its 0.2).
- Visibility BCE on every valid query; one-pixel BCE (target: ``|f - f*|`` under one pixel
  of the image, measured in pixels, prediction detached) on valid visible queries only.
- ``(e / c_s)^2`` is formed from the squared error directly, so the gradient is finite at e = 0.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor
from torch.nn import functional as F

from uq4r.contracts import Requirement
from uq4r.losses.base import LossTerm, LossValue, image_size, masked_mean, require, require_output
from uq4r.registry import LOSSES

__all__ = ["robust_kernel", "CorrespondenceLoss"]


def robust_kernel(sq_error: Tensor, alpha: float = 0.5, scale: float = 1e-4) -> Tensor:
    """rho from the squared error e^2 (...): c_s^a ((e / c_s)^2 + 1)^(a / 2) -> (...)."""
    return scale**alpha * torch.pow(sq_error / (scale * scale) + 1.0, alpha / 2.0)


@LOSSES.register("correspondence", test_config={})
class CorrespondenceLoss(LossTerm):
    """L_f: robust matching error (occluded x0.2) + 0.01 x (visibility BCE + one-pixel BCE)."""

    requires_batch = ("target_uv", "target_visible", "query_valid")

    def __init__(
        self,
        weight: float | None = None,
        overrides: Mapping[str, float] | None = None,
        alpha: float = 0.5,
        scale: float = 1e-4,
        bce_weight: float = 0.01,
        occluded_weight: float = 0.2,
        precision: str = "whiten",
        conf_reg: float = 0.1,
        pixel_threshold: float = 1.0,
    ) -> None:
        super().__init__(weight, overrides)
        if precision not in ("whiten", "none"):
            raise ValueError(f"precision must be 'whiten' or 'none', got '{precision}'")
        if scale <= 0:
            raise ValueError(f"robust kernel scale must be > 0, got {scale}")
        self.alpha = float(alpha)
        self.scale = float(scale)
        self.bce_weight = float(bce_weight)
        self.occluded_weight = float(occluded_weight)
        self.precision = precision
        self.conf_reg = float(conf_reg)
        self.pixel_threshold = float(pixel_threshold)

    def requirements(self) -> list[Requirement]:
        """out.corr (B, Q, 2) and out.corr_conf (B, Q, 4) logits."""
        return [
            Requirement("corr", ("B", "Q", 2), "corr", "{name: mlp, out_channels: 2, activation: identity}"),
            Requirement("corr_conf", ("B", "Q", 4), "corr_conf", "{name: mlp, out_channels: 4, activation: identity}"),
        ]

    def compute(self, out: Any, enc: Any, batch: Mapping[str, Any]) -> LossValue:
        """out.corr (B, Q, 2), corr_conf (B, Q, 4) logits; batch target_uv, target_visible, query_valid -> LossValue."""
        gt = require(batch, "target_uv", (None, None, 2))
        B, Q = gt.shape[:2]
        visible = require(batch, "target_visible", (B, Q), torch.bool)
        valid = require(batch, "query_valid", (B, Q), torch.bool)
        pred = require_output(getattr(out, "corr", None), "corr", (B, Q, 2))
        logits = require_output(getattr(out, "corr_conf", None), "corr_conf", (B, Q, 4))
        H, W = image_size(enc, batch)

        gt = gt.float()
        valid = valid & torch.isfinite(gt).all(-1)
        gt = torch.where(valid[..., None], gt, torch.zeros_like(gt))
        visible = visible & valid
        diff = pred - gt
        if self.precision == "whiten":
            prec_logit = logits[..., 2:4]
            sq = ((1.0 + torch.exp(prec_logit)) * diff * diff).sum(-1)
            match = robust_kernel(sq, self.alpha, self.scale) - self.conf_reg * F.softplus(prec_logit).mean(-1)
        else:
            match = robust_kernel((diff * diff).sum(-1), self.alpha, self.scale)
        w = torch.where(visible, torch.ones_like(match), torch.full_like(match, self.occluded_weight))
        match_term = masked_mean(w * match, valid, dim=1)

        vis_bce = F.binary_cross_entropy_with_logits(logits[..., 0], visible.float(), reduction="none")
        with torch.no_grad():
            half = diff.new_tensor([W / 2.0, H / 2.0])  # normalized -> pixel units
            within = ((diff * half).norm(dim=-1) < self.pixel_threshold).float()
        pix_bce = F.binary_cross_entropy_with_logits(logits[..., 1], within, reduction="none")
        vis_term = masked_mean(vis_bce, valid, dim=1)
        pix_term = masked_mean(pix_bce, visible, dim=1)
        per_sample = match_term + self.bce_weight * (vis_term + pix_term)

        available = valid.any(1)
        with torch.no_grad():
            epe_px = (diff * half).norm(dim=-1)
        logs = {
            "match": masked_mean(match_term.detach(), available, dim=0),
            "visibility_bce": masked_mean(vis_term.detach(), available, dim=0),
            "pixel_bce": masked_mean(pix_term.detach(), visible.any(1), dim=0),
            "epe_px": masked_mean(epe_px, visible),
            "within_1px": masked_mean(within, visible),
        }
        return LossValue(per_sample, available, logs)
