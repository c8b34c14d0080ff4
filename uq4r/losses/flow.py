"""Scene-flow supervision (paper "Direction-Magnitude Scene Flow and Supervision").

``flow_displacement`` (L_Delta, eq. flow_disp_loss): ``l_i = ||phi(dP_i) - phi(dP*_i)||_1`` with
the radial log transform ``phi(x) = x log(1 + ||x||_eps) / ||x||_eps`` (eps 1e-6); residuals
above 10 are rejected (supplementary); ``L = alpha mean_D l + (1 - alpha) mean_S l``, alpha 0.85.

``flow_direction`` (L_dir, eq. flow_dir_loss): ``mean_D (1 - v_i . v*_i) + lambda_stat mean_S m_i``
on the predicted eps-normalized direction ``v`` (raw ``flow_dir``) and magnitude ``m``
(raw ``flow_mag``); both flow parameterizations (dir_mag, cartesian) provide them.

D / S: valid queries with ``batch['dynamic']`` true / false (the dataset applies gamma = 0.02 m
on metric flow before normalization).

Choices where the paper is silent:
- "If one set is empty, only the available term is used": the other set's mean is used
  alone with weight 1 (the alpha split is renormalized), so a clip without moving points
  is not down-weighted to 0.15. A clip with neither set is unavailable.
- The rejection at 10 applies to the displacement residual only (the direction residual is
  bounded by 2 and the static magnitude is what the term is meant to shrink).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from uq4r.contracts import Requirement
from uq4r.losses.base import LossTerm, LossValue, masked_mean, require, require_output
from uq4r.registry import LOSSES

__all__ = ["radial_log", "FlowDisplacementLoss", "FlowDirectionLoss", "FlowMagnitudeLoss", "balance_sets", "FLOW_HEAD"]

# the head config that provides flow / flow_dir / flow_mag (any FlowParam does); named in composition errors
FLOW_HEAD = "{name: flow, param: {name: dir_mag}}"
_FLOW_BATCH = ("flow", "query_valid", "dynamic")


def radial_log(x: Tensor, eps: float = 1e-6) -> Tensor:
    """phi(x) = x log(1 + ||x||_eps) / ||x||_eps with ||x||_eps = sqrt(||x||^2 + eps^2); (..., 3) -> (..., 3)."""
    if x.shape[-1] != 3:
        raise ValueError(f"radial_log expects vectors (..., 3), got {tuple(x.shape)}")
    n = torch.sqrt((x * x).sum(-1, keepdim=True) + eps * eps)
    return x * (torch.log1p(n) / n)


def balance_sets(loss: Tensor, dynamic: Tensor, static: Tensor, alpha: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """loss, dynamic, static (B, Q) -> (alpha-balanced per-clip loss (B,), available (B,), mean_D (B,), mean_S (B,)).

    With one set empty the other set's mean is used alone.
    """
    has_d, has_s = dynamic.any(1), static.any(1)
    mean_d = masked_mean(loss, dynamic, dim=1)
    mean_s = masked_mean(loss, static, dim=1)
    w_d = torch.where(has_s, torch.full_like(mean_d, alpha), torch.ones_like(mean_d))
    w_s = torch.where(has_d, torch.full_like(mean_s, 1.0 - alpha), torch.ones_like(mean_s))
    w_d = torch.where(has_d, w_d, torch.zeros_like(w_d))
    w_s = torch.where(has_s, w_s, torch.zeros_like(w_s))
    return w_d * mean_d + w_s * mean_s, has_d | has_s, mean_d, mean_s


def _flow_sets(batch: Mapping[str, Any]) -> tuple[Tensor, Tensor, Tensor]:
    """(gt flow (B, Q, 3) zero-filled, dynamic set (B, Q), static set (B, Q)) from the batch."""
    flow = require(batch, "flow", (None, None, 3))
    B, Q = flow.shape[:2]
    valid = require(batch, "query_valid", (B, Q), torch.bool)
    dynamic = require(batch, "dynamic", (B, Q), torch.bool)
    flow = flow.float()
    valid = valid & torch.isfinite(flow).all(-1)
    flow = torch.where(valid[..., None], flow, torch.zeros_like(flow))
    return flow, valid & dynamic, valid & ~dynamic


@LOSSES.register("flow_displacement", test_config={})
class FlowDisplacementLoss(LossTerm):
    """L_Delta: alpha-balanced L1 between radial-log transformed predicted and true scene flow."""

    requires_batch = _FLOW_BATCH

    def __init__(
        self,
        weight: float | None = None,
        overrides: Mapping[str, float] | None = None,
        alpha: float = 0.85,
        eps: float = 1e-6,
        max_residual: float = 10.0,
    ) -> None:
        super().__init__(weight, overrides)
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"alpha must lie in [0, 1], got {alpha}")
        self.alpha = float(alpha)
        self.eps = float(eps)
        self.max_residual = float(max_residual)

    def requirements(self) -> list[Requirement]:
        """out.flow (B, Q, 3)."""
        return [Requirement("flow", ("B", "Q", 3), "flow", FLOW_HEAD)]

    def compute(self, out: Any, enc: Any, batch: Mapping[str, Any]) -> LossValue:
        """out.flow (B, Q, 3); batch flow (B, Q, 3), query_valid, dynamic (B, Q) -> LossValue."""
        gt, dyn, stat = _flow_sets(batch)
        B, Q = gt.shape[:2]
        pred = require_output(getattr(out, "flow", None), "flow", (B, Q, 3))
        res = (radial_log(pred, self.eps) - radial_log(gt, self.eps)).abs().sum(-1)
        ok = (res.detach() <= self.max_residual) & torch.isfinite(res.detach())
        dyn, stat = dyn & ok, stat & ok
        per_sample, available, mean_d, mean_s = balance_sets(res, dyn, stat, self.alpha)
        logs = {
            "dynamic": masked_mean(mean_d.detach(), dyn.any(1), dim=0),
            "static": masked_mean(mean_s.detach(), stat.any(1), dim=0),
            "dynamic_fraction": dyn.sum() / (dyn | stat).sum().clamp_min(1),
        }
        return LossValue(per_sample, available, logs)


@LOSSES.register("flow_direction", test_config={})
class FlowDirectionLoss(LossTerm):
    """L_dir: cosine direction loss on moving points + lambda_stat x magnitude on static points."""

    requires_batch = _FLOW_BATCH

    def __init__(
        self,
        weight: float | None = None,
        overrides: Mapping[str, float] | None = None,
        lambda_stat: float = 1.0,
    ) -> None:
        super().__init__(weight, overrides)
        self.lambda_stat = float(lambda_stat)

    def requirements(self) -> list[Requirement]:
        """raw flow_dir (B, Q, 3) and flow_mag (B, Q), which every flow parameterization returns."""
        return [
            Requirement("flow_dir", ("B", "Q", 3), "flow", FLOW_HEAD),
            Requirement("flow_mag", ("B", "Q"), "flow", FLOW_HEAD),
        ]

    def compute(self, out: Any, enc: Any, batch: Mapping[str, Any]) -> LossValue:
        """raw flow_dir (B, Q, 3), flow_mag (B, Q); batch flow, query_valid, dynamic -> LossValue."""
        gt, dyn, stat = _flow_sets(batch)
        B, Q = gt.shape[:2]
        raw = getattr(out, "raw", {}) or {}
        direction = require_output(raw.get("flow_dir"), "flow_dir", (B, Q, 3))
        mag = require_output(raw.get("flow_mag"), "flow_mag", (B, Q))
        norm = gt.norm(dim=-1, keepdim=True)
        # clamp keeps the (unused) static entries at 0 instead of 0/0
        gt_dir = gt / norm.clamp_min(1e-12)
        dyn = dyn & (norm[..., 0] > 0)
        cos_term = masked_mean(1.0 - (direction * gt_dir).sum(-1), dyn, dim=1)
        mag_term = masked_mean(mag, stat, dim=1)
        per_sample = cos_term + self.lambda_stat * mag_term
        logs = {
            "direction": masked_mean(cos_term.detach(), dyn.any(1), dim=0),
            "static_magnitude": masked_mean(mag_term.detach(), stat.any(1), dim=0),
        }
        return LossValue(per_sample, dyn.any(1) | stat.any(1), logs)


@LOSSES.register("flow_magnitude", test_config={})
class FlowMagnitudeLoss(LossTerm):
    """L1 of the log flow magnitude on moving points, ``mean_D |log(m + eps) - log(|dP*| + eps)|`` (not in the paper).

    A small-scale aid (docs/small_scale.md): ``flow_displacement``'s L1 on the vector pulls the
    magnitude down wherever the direction is uncertain, and the static-magnitude penalty of
    ``flow_direction`` pulls it down on every query that looks static; this term asks only for
    the size of the motion, in log space so that slow and fast objects count alike.
    """

    requires_batch = _FLOW_BATCH

    def __init__(
        self, weight: float | None = None, overrides: Mapping[str, float] | None = None, eps: float = 1e-3
    ) -> None:
        super().__init__(weight, overrides)
        if eps <= 0:
            raise ValueError(f"eps must be > 0, got {eps}")
        self.eps = float(eps)

    def requirements(self) -> list[Requirement]:
        """raw flow_mag (B, Q), which every flow parameterization returns."""
        return [Requirement("flow_mag", ("B", "Q"), "flow", FLOW_HEAD)]

    def compute(self, out: Any, enc: Any, batch: Mapping[str, Any]) -> LossValue:
        """raw flow_mag (B, Q); batch flow (B, Q, 3), query_valid, dynamic -> LossValue over moving queries."""
        gt, dyn, _ = _flow_sets(batch)
        B, Q = gt.shape[:2]
        mag = require_output((getattr(out, "raw", {}) or {}).get("flow_mag"), "flow_mag", (B, Q))
        log_ratio = torch.log(mag + self.eps) - torch.log(gt.norm(dim=-1) + self.eps)
        per_sample = masked_mean(log_ratio.abs(), dyn, dim=1)
        # signed mean: < 0 while the predicted motion is too small
        mean_ratio = masked_mean(log_ratio.detach(), dyn, dim=1)
        return LossValue(per_sample, dyn.any(1), {"log_ratio": masked_mean(mean_ratio, dyn.any(1), dim=0)})
