"""Fit -> reload -> evaluate: the one path from a config to held-out numbers (sweep runs and quickstart)."""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig

__all__ = ["FitEval", "fit_and_evaluate"]


@dataclass
class FitEval:
    """What one fit-and-evaluate produced; ``steps``/``model``/``metrics`` stay None when nothing was evaluated."""

    checkpoint: Path
    train_seconds: float
    steps: int | None = None
    model: torch.nn.Module | None = None
    metrics: dict[str, float] | None = None
    eval_seconds: float = 0.0


def fit_and_evaluate(
    cfg: DictConfig,
    out_dir: str | os.PathLike,
    clips: Sequence[dict[str, Any]] | None,
    *,
    resume: bool = False,
    budget_minutes: float | None = None,
    progress: bool = True,
    anneal_to_budget: bool = True,
    **eval_kwargs: Any,
) -> FitEval:
    """Train into ``out_dir``, reload the final checkpoint with ``checkpoint.load_model``, evaluate it on ``clips``.

    The model is reloaded from disk (not taken from the trainer) so the numbers are those of the
    checkpoint a user gets. ``clips=None`` only trains (DDP ranks other than 0); ``eval_kwargs`` go
    to ``uq4r.eval.evaluate`` (``max_targets``, ``chunk_size``, ``depth_stride``); ``anneal_to_budget``
    as in ``train.fit``.
    """
    from uq4r.eval.evaluation import evaluate
    from uq4r.factory import load_model
    from uq4r.io.checkpoint import read_checkpoint
    from uq4r.lit import train  # looked up at call time: tests stand in for train.fit

    t0 = time.perf_counter()
    ckpt = Path(
        train.fit(
            cfg,
            out_dir,
            resume=resume,
            budget_minutes=budget_minutes,
            progress=progress,
            anneal_to_budget=anneal_to_budget,
        )
    )
    out = FitEval(checkpoint=ckpt, train_seconds=time.perf_counter() - t0)
    if clips is None:
        return out
    out.steps = int(read_checkpoint(ckpt).get("global_step", -1))
    out.model = load_model(ckpt).eval()
    t1 = time.perf_counter()
    with torch.no_grad():
        out.metrics = evaluate(out.model, clips, **eval_kwargs)
    out.eval_seconds = time.perf_counter() - t1
    return out
