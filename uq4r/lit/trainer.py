"""The Lightning ``Trainer`` of ``uq4r train``, built from ``cfg.train``, and its atomic, weights-only checkpoint IO."""

from __future__ import annotations

import os
import shlex
import sys
from datetime import timedelta
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Callback, LearningRateMonitor, TQDMProgressBar
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from lightning.pytorch.plugins.io import TorchCheckpointIO
from omegaconf import DictConfig

from uq4r.io.torch_files import atomic_torch_save, load_torch_file
from uq4r.lit.callbacks import GracefulStop, NonFiniteLossGuard, PeriodicCheckpoint, PlainProgress, StopAtStep
from uq4r.lit.freezing import FrozenBackboneEval

__all__ = ["AtomicCheckpointIO", "build_trainer"]


class AtomicCheckpointIO(TorchCheckpointIO):
    """Checkpoint IO that writes a temp file and renames it, and reads weights-only (no code from a file)."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: str | os.PathLike, storage_options: Any = None) -> None:
        atomic_torch_save(checkpoint, path)

    def load_checkpoint(
        self, path: str | os.PathLike, map_location: Any = None, weights_only: bool | None = None
    ) -> dict[str, Any]:
        # weights_only is forced: Lightning's loop state is plain containers (see uq4r.io.torch_files.SAFE_GLOBALS)
        return load_torch_file(path, "checkpoint")


def build_trainer(
    cfg: DictConfig,
    out_dir: str | os.PathLike,
    budget_minutes: float | None = None,
    progress: bool = True,
    resume_command: str | None = None,
) -> pl.Trainer:
    """A Trainer configured from ``cfg.train`` (precision, devices, strategy, clipping, logging, safe stops)."""
    t = cfg.train
    out_dir = Path(out_dir)
    periodic = PeriodicCheckpoint(out_dir / "checkpoints", int(t.checkpoint_every))
    hint = resume_command or shlex.join(
        ["uq4r", "train", str(out_dir / "config.yaml"), "--out", str(out_dir), "--resume"]
    )
    callbacks: list[Callback] = [
        periodic,
        NonFiniteLossGuard(periodic),
        GracefulStop(periodic, hint),
        LearningRateMonitor("step"),
    ]
    if t.get("stop_at_step"):
        callbacks.append(StopAtStep(int(t.stop_at_step)))
    if t.get("freeze_backbone", False) and not int(t.get("unfreeze_last_blocks", 0) or 0):
        callbacks.append(FrozenBackboneEval())
    bar = progress and sys.stderr.isatty()
    if bar:
        callbacks.append(TQDMProgressBar(refresh_rate=max(1, int(t.log_every) // 5)))
    elif progress:
        callbacks.append(PlainProgress(int(t.log_every)))
    budget = budget_minutes if budget_minutes is not None else t.get("time_budget_minutes")
    return pl.Trainer(
        default_root_dir=str(out_dir),
        max_steps=int(t.max_steps),
        max_epochs=-1,
        max_time=timedelta(minutes=float(budget)) if budget else None,
        precision=str(t.precision),  # type: ignore[arg-type]  # a config string; Lightning checks it against its Literal set
        accelerator=str(t.accelerator),
        devices=t.devices,
        num_nodes=int(t.num_nodes),
        strategy=str(t.strategy),
        gradient_clip_val=float(t.grad_clip) if t.grad_clip else None,
        gradient_clip_algorithm="norm",
        log_every_n_steps=int(t.log_every),
        limit_val_batches=t.get("limit_val_batches", 1.0),
        val_check_interval=int(t.val_every) if t.get("val_every") else None,
        check_val_every_n_epoch=None if t.get("val_every") else 1,
        num_sanity_val_steps=0,
        # auto-incremented versions: a resumed run appends a new log folder instead of wiping the old
        logger=[CSVLogger(str(out_dir), name="csv"), TensorBoardLogger(str(out_dir), name="tb")],
        enable_checkpointing=False,  # PeriodicCheckpoint writes the (atomic) checkpoints
        callbacks=callbacks,
        plugins=[AtomicCheckpointIO()],
        enable_progress_bar=bar,
        enable_model_summary=False,
        use_distributed_sampler=False,
        deterministic=bool(t.get("deterministic", False)),
    )
