"""``evaluate``: validate every clip, score each with ``evaluate_clip``, aggregate; ``write_report``."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from uq4r.eval.aggregation import aggregate
from uq4r.eval.scoring import PREDICTORS, evaluate_clip
from uq4r.eval.validation import validate_eval_clip

__all__ = ["evaluate", "write_report"]


def evaluate(
    model: torch.nn.Module | None,
    clips: Sequence[dict[str, Any]],
    predictor: str = "model",
    max_targets: int = 64,
    chunk_size: int | None = None,
    depth_stride: int = 1,
    per_sequence: list[dict[str, Any]] | None = None,
) -> dict[str, float]:
    """Evaluate ``predictor`` ("model", "zero_motion" or "constant_depth") on evaluation clips -> {metric: float} (see module docstring).

    Every clip is validated before any model call, so bad input fails fast. With
    ``per_sequence`` (a list) each clip's numbers are appended as {"dataset", "index", **metrics}.
    """
    if predictor not in PREDICTORS:
        raise ValueError(f"predictor must be one of {PREDICTORS}, got {predictor!r}")
    if len(clips) == 0:
        raise ValueError("no clips to evaluate")
    for i, c in enumerate(clips):
        validate_eval_clip(c, i)
    was_training = bool(model.training) if model is not None else False
    if model is not None:
        model.eval()
    rows: list[tuple[str, dict[str, float]]] = []
    try:
        for i, c in enumerate(clips):  # sequences are independent; each is vectorized inside
            m = evaluate_clip(model, c, predictor, max_targets, chunk_size, depth_stride, index=i)
            rows.append((c["dataset"], m))
            if per_sequence is not None:
                per_sequence.append(
                    {"dataset": c["dataset"], "index": i, **({"seed": c["seed"]} if "seed" in c else {}), **m}
                )
    finally:
        if model is not None and was_training:
            model.train()
    return aggregate(rows)


def write_report(results: dict[str, dict[str, float]], out_dir: str | Path) -> str:
    """Write eval.md / eval.csv / eval.json for {method: evaluate() output} into out_dir; returns the markdown."""
    from uq4r.eval.report import write_report as _write

    return _write(results, out_dir)
