"""Type and range checks of a training config, run before anything is built or written.

``validate_train_config(cfg)`` raises one ``UserError`` listing every bad value with its key,
what it must be and what it is (``train.lr must be a number > 0, got 'abc'``). Lightning and
the optimizer would otherwise fail late (after quickstart's untrained evaluation) or, worse,
accept a negative learning rate and train into NaN.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, ListConfig

from uq4r.errors import UserError

__all__ = ["validate_train_config", "check_budget_minutes", "check_quickstart"]


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(float(v))


# key -> (test, what the value must be); None passes only where the rule says "or null"
_TRAIN_RULES: dict[str, tuple[Callable[[Any], bool], str]] = {
    "lr": (lambda v: _is_num(v) and v > 0, "a number > 0"),
    "min_lr": (lambda v: _is_num(v) and v >= 0, "a number >= 0"),
    "max_steps": (lambda v: _is_int(v) and v >= 1, "an integer >= 1"),
    "warmup_steps": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    "checkpoint_every": (lambda v: _is_int(v) and v >= 0, "an integer >= 0 (0: only at the end)"),
    "log_every": (lambda v: _is_int(v) and v >= 1, "an integer >= 1"),
    "grad_clip": (lambda v: v is None or (_is_num(v) and v >= 0), "a number >= 0 or null"),
    "weight_decay": (lambda v: _is_num(v) and v >= 0, "a number >= 0"),
    "eps": (lambda v: _is_num(v) and v > 0, "a number > 0"),
    "backbone_lr_mult": (lambda v: _is_num(v) and v >= 0, "a number >= 0"),
    "betas": (
        lambda v: (
            isinstance(v, (list, tuple, ListConfig)) and len(v) == 2 and all(_is_num(b) and 0 <= b < 1 for b in v)
        ),
        "two numbers in [0, 1)",
    ),
    "time_budget_minutes": (lambda v: v is None or (_is_num(v) and v > 0), "a number > 0 or null"),
    "stop_at_step": (lambda v: v is None or (_is_int(v) and v >= 1), "an integer >= 1 or null"),
    "val_every": (lambda v: v is None or (_is_int(v) and v >= 1), "an integer >= 1 or null"),
    "num_nodes": (lambda v: _is_int(v) and v >= 1, "an integer >= 1"),
    "limit_val_batches": (lambda v: _is_num(v) and v >= 0, "a number >= 0"),
    "deterministic": (lambda v: isinstance(v, bool), "true or false"),
    "freeze_backbone": (lambda v: isinstance(v, bool), "true or false"),
    "unfreeze_last_blocks": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
}
_DATA_RULES: dict[str, tuple[Callable[[Any], bool], str]] = {
    "batch_size": (lambda v: _is_int(v) and v >= 1, "an integer >= 1"),
    "num_workers": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
}


def _check(section: Any, prefix: str, rules: dict[str, tuple[Callable[[Any], bool], str]], problems: list[str]) -> None:
    for key, (ok, what) in rules.items():
        if key not in section:
            continue
        value = section[key]
        try:
            good = bool(ok(value))
        except (TypeError, ValueError):
            good = False
        if not good:
            problems.append(f"{prefix}.{key} must be {what}, got {value!r}")


def validate_train_config(cfg: DictConfig) -> None:
    """UserError naming every out-of-type or out-of-range value of ``train`` / ``data`` / ``seed``."""
    problems: list[str] = []
    for key in ("model", "data", "loss", "train"):
        if key not in cfg:
            problems.append(f"config has no '{key}' section")
    if "train" in cfg and isinstance(cfg.train, DictConfig):
        _check(cfg.train, "train", _TRAIN_RULES, problems)
    if "data" in cfg and isinstance(cfg.data, DictConfig):
        _check(cfg.data, "data", _DATA_RULES, problems)
    t = cfg.get("train") if isinstance(cfg.get("train"), DictConfig) else {}
    if t.get("unfreeze_last_blocks") and not t.get("freeze_backbone"):
        problems.append(
            "train.unfreeze_last_blocks needs train.freeze_backbone: true (it says which blocks stay trainable)"
        )
    if "seed" in cfg and not _is_int(cfg.seed):
        problems.append(f"seed must be an integer, got {cfg.seed!r}")
    if problems:
        raise UserError("invalid config: " + "; ".join(problems))


def check_budget_minutes(minutes: Any, flag: str = "--budget-minutes") -> None:
    """UserError unless ``minutes`` is None or a finite number > 0."""
    if minutes is not None and not (_is_num(minutes) and minutes > 0):
        raise UserError(f"{flag} must be a number of minutes > 0, got {minutes!r}")


def check_quickstart(cfg: DictConfig, out_dir: str | os.PathLike, budget_minutes: Any, overwrite: bool = False) -> None:
    """Everything ``uq4r quickstart`` can check before its probe, evaluation and training run."""
    check_budget_minutes(budget_minutes)
    validate_train_config(cfg)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file, not a folder")
    if overwrite and out.is_dir():
        from uq4r.io.safety import check_destination

        check_destination(out, overwrite=True)  # only a folder uq4r wrote (its marker) may be replaced
        return
    if out.is_dir() and any(out.iterdir()):
        # a quickstart writes a run, metrics and pictures: into a used folder it would mix two runs
        raise UserError(f"--out {out} is not empty (an earlier quickstart?); choose another --out or pass --overwrite")
