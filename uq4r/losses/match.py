"""Cross-entropy on the matcher's logits at the true target cell (a small-scale aid, not in the paper).

The correspondence loss reaches the matching features only through the soft-argmax, whose
gradient is weak while the match distribution is flat: at CPU scale the matcher then stays
at "no 2D motion". Supervising the distribution itself (the target's cell of the matched
level as the class, as coarse matchers train their correlation) tells every feature which
pixel of view t it should resemble. Queries whose target is invisible, outside the image or
outside the matcher's search window are left out.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from uq4r.contracts import Requirement
from uq4r.losses.base import LossTerm, LossValue, masked_mean, require
from uq4r.registry import LOSSES

__all__ = ["MatchNLLLoss"]

MATCH_HEAD = "{name: corr_from_match, input: qc_match} with model.matcher={name: global_match}"


@LOSSES.register("match_nll", test_config={})
class MatchNLLLoss(LossTerm):
    """-log softmax(match_logits)[cell of target_uv] over visible, in-window queries, per clip."""

    requires_batch = ("target_uv", "target_visible", "query_valid")

    def requirements(self) -> list[Requirement]:
        """raw['match_logits'] (B, Q, h, w) from the corr head that reads the matcher."""
        return [Requirement("match_logits", ("B", "Q", "h", "w"), "corr", MATCH_HEAD)]

    def compute(self, out: Any, enc: Any, batch: Mapping[str, Any]) -> LossValue:
        """raw match_logits (B, Q, h, w); batch target_uv (B, Q, 2), target_visible, query_valid (B, Q) -> LossValue."""
        gt = require(batch, "target_uv", (None, None, 2))
        B, Q = gt.shape[:2]
        visible = require(batch, "target_visible", (B, Q), torch.bool)
        valid = require(batch, "query_valid", (B, Q), torch.bool)
        logits = out.raw.get("match_logits") if hasattr(out, "raw") else None
        if logits is None:
            raise KeyError(f"match_nll needs raw['match_logits'] from head 'corr' = {MATCH_HEAD}")
        if logits.ndim != 4 or tuple(logits.shape[:2]) != (B, Q):
            raise ValueError(f"match_logits must be (B={B}, Q={Q}, h, w), got {tuple(logits.shape)}")
        h, w = logits.shape[-2:]
        inside = (gt.abs() < 1).all(-1)
        # align_corners=False: pixel centre x of a w-wide level sits at (x + 0.5) / w * 2 - 1
        col = ((gt[..., 0] + 1) * 0.5 * w).floor().clamp(0, w - 1).long()
        row = ((gt[..., 1] + 1) * 0.5 * h).floor().clamp(0, h - 1).long()
        logp = torch.log_softmax(logits.float().reshape(B, Q, h * w), dim=-1)
        nll = -logp.gather(-1, (row * w + col)[..., None]).squeeze(-1)  # (B, Q); +inf outside the window
        use = valid & visible & inside & torch.isfinite(nll)
        nll = torch.where(use, nll, torch.zeros_like(nll))
        return LossValue(masked_mean(nll, use, dim=1), use.any(1), {"used_fraction": use.float().mean()})
