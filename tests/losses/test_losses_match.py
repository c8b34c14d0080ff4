"""match_nll: cross-entropy of the matching logits at the target's cell; out-of-window and invisible targets excluded."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from uq4r.losses.match import MatchNLLLoss


def _batch(target_uv: torch.Tensor, visible: torch.Tensor) -> dict[str, torch.Tensor]:
    B, Q = target_uv.shape[:2]
    return {"target_uv": target_uv, "target_visible": visible, "query_valid": torch.ones(B, Q, dtype=torch.bool)}


def _raw(logits: torch.Tensor, cells: torch.Tensor | None = None) -> SimpleNamespace:
    """A 4 x 4 level: by default every cell searched (the global matcher's layout)."""
    cells = torch.arange(16).expand(logits.shape) if cells is None else cells
    return SimpleNamespace(raw={"match_logits": logits, "match_cells": cells, "match_size": torch.tensor([4, 4])})


def test_nll_is_the_log_probability_of_the_target_cell() -> None:
    logits = torch.zeros(1, 2, 4, 4)
    logits[0, 0, 1, 2] = 3.0  # query 0 is confident about row 1, col 2
    logits[0, 1, 3, 3] = float("-inf")  # query 1's target lies outside its window
    logits = logits.reshape(1, 2, 16)
    # target of query 0: the centre of row 1, col 2; of query 1: row 3, col 3
    uv = torch.tensor(
        [[[(2 + 0.5) / 4 * 2 - 1, (1 + 0.5) / 4 * 2 - 1], [(3 + 0.5) / 4 * 2 - 1, (3 + 0.5) / 4 * 2 - 1]]]
    )
    val = MatchNLLLoss().compute(_raw(logits), None, _batch(uv, torch.ones(1, 2, dtype=torch.bool)))
    want = -(3.0 - math.log(math.exp(3.0) + 15))
    assert float(val.per_sample[0]) == pytest.approx(want, rel=1e-5)  # query 1 (infinite) left out
    assert float(val.logs["used_fraction"]) == pytest.approx(0.5)


def test_invisible_targets_are_left_out_and_missing_logits_named() -> None:
    logits = torch.randn(1, 3, 16)
    uv = torch.zeros(1, 3, 2)
    val = MatchNLLLoss().compute(_raw(logits), None, _batch(uv, torch.zeros(1, 3, dtype=torch.bool)))
    assert not bool(val.available[0]) and float(val.per_sample[0]) == 0.0
    with pytest.raises(KeyError, match="match_logits"):
        MatchNLLLoss().compute(SimpleNamespace(raw={}), None, _batch(uv, torch.ones(1, 3, dtype=torch.bool)))


def test_window_layout_finds_the_target_among_the_searched_cells() -> None:
    """Window logits (B, Q, K) with their cell indices: the target's cell is found wherever it sits in K."""
    logits = torch.tensor([[[0.0, 2.0, 1.0], [0.0, 2.0, 1.0]]])
    cells = torch.tensor([[[5, 6, 9], [5, 6, -1]]])  # query 1's window holds no cell 9 (off the level)
    uv = torch.tensor([[[(1 + 0.5) / 4 * 2 - 1, (2 + 0.5) / 4 * 2 - 1]] * 2])  # row 2, col 1 = cell 9
    val = MatchNLLLoss().compute(_raw(logits, cells), None, _batch(uv, torch.ones(1, 2, dtype=torch.bool)))
    want = -torch.log_softmax(logits[0, 0], -1)[2]
    assert float(val.per_sample[0]) == pytest.approx(float(want), rel=1e-5)
    assert float(val.logs["used_fraction"]) == pytest.approx(0.5)
