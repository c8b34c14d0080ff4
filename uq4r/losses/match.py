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
        """raw['match_logits'] and raw['match_cells'] (B, Q, K) from the corr head that reads the matcher."""
        return [
            Requirement("match_logits", ("B", "Q", "K"), "corr", MATCH_HEAD),
            Requirement("match_cells", ("B", "Q", "K"), "corr", MATCH_HEAD),
            Requirement("match_size", (2,), "corr", MATCH_HEAD),
        ]

    def compute(self, out: Any, enc: Any, batch: Mapping[str, Any]) -> LossValue:
        """raw match_logits, match_cells (B, Q, K), match_size (h, w); batch target_uv (B, Q, 2), visibility -> LossValue."""
        gt = require(batch, "target_uv", (None, None, 2))
        B, Q = gt.shape[:2]
        visible = require(batch, "target_visible", (B, Q), torch.bool)
        valid = require(batch, "query_valid", (B, Q), torch.bool)
        raw = out.raw if hasattr(out, "raw") else {}
        if any(raw.get(k) is None for k in ("match_logits", "match_cells", "match_size")):
            raise KeyError(
                f"match_nll needs raw['match_logits'/'match_cells'/'match_size'] from head 'corr' = {MATCH_HEAD}"
            )
        logits, cells = raw["match_logits"], raw["match_cells"]
        if logits.ndim != 3 or tuple(logits.shape[:2]) != (B, Q) or cells.shape != logits.shape:
            raise ValueError(
                f"match_logits and match_cells must both be (B={B}, Q={Q}, K), got {tuple(logits.shape)}, {tuple(cells.shape)}"
            )
        h, w = (int(v) for v in raw["match_size"])
        inside = (gt.abs() < 1).all(-1)
        # align_corners=False: pixel centre x of a w-wide level sits at (x + 0.5) / w * 2 - 1
        col = ((gt[..., 0] + 1) * 0.5 * w).floor().clamp(0, w - 1).long()
        row = ((gt[..., 1] + 1) * 0.5 * h).floor().clamp(0, h - 1).long()
        hit = cells == (row * w + col)[..., None]  # (B, Q, K): the searched cell holding the target, if any
        logp = torch.log_softmax(logits.float(), dim=-1)
        nll = -(logp.masked_fill(~hit, 0.0)).sum(-1)  # (B, Q); +inf where the target cell was masked
        use = valid & visible & inside & hit.any(-1) & torch.isfinite(nll)
        nll = torch.where(use, nll, torch.zeros_like(nll))
        return LossValue(masked_mean(nll, use, dim=1), use.any(1), {"used_fraction": use.float().mean()})
