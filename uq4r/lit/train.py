"""``uq4r train CONFIG [key=value ...]``: Lightning training with atomic checkpoints and exact resume.

Run folder layout (``--out``, default ``runs/<name>``)::

    config.yaml            resolved config (also inside every checkpoint)
    checkpoints/last.ckpt  written atomically every ``train.checkpoint_every`` steps and at the end
    csv/, tb/              CSV and TensorBoard logs
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback, LearningRateMonitor, TQDMProgressBar
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from lightning.pytorch.plugins.io import TorchCheckpointIO
from omegaconf import DictConfig, OmegaConf

from uq4r.checkpoint import atomic_torch_save
from uq4r.config import load_config

__all__ = ["AtomicCheckpointIO", "PeriodicCheckpoint", "StopAtStep", "build_trainer", "prepare", "fit", "main"]


class AtomicCheckpointIO(TorchCheckpointIO):
    """Checkpoint IO that writes a temp file and renames it, so a crash never leaves half a file."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: str | os.PathLike, storage_options: Any = None) -> None:
        atomic_torch_save(checkpoint, path)


class PeriodicCheckpoint(Callback):
    """Save ``last.ckpt`` every ``every_n_steps`` optimizer steps and when training ends."""

    def __init__(self, dirpath: str | os.PathLike, every_n_steps: int) -> None:
        self.dirpath = Path(dirpath)
        self.every = int(every_n_steps)
        self._last_saved = -1

    @property
    def last_path(self) -> Path:
        """Path of the rolling checkpoint."""
        return self.dirpath / "last.ckpt"

    def _save(self, trainer: pl.Trainer) -> None:
        if trainer.global_step == self._last_saved:
            return
        trainer.save_checkpoint(self.last_path, weights_only=False)  # full state for --resume (and no per-save log line)
        self._last_saved = trainer.global_step

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module, outputs, batch, batch_idx) -> None:
        if self.every > 0 and trainer.global_step > 0 and trainer.global_step % self.every == 0:
            self._save(trainer)

    def on_train_end(self, trainer: pl.Trainer, pl_module) -> None:
        self._save(trainer)


class StopAtStep(Callback):
    """Stop cleanly after ``step`` optimizer steps, as an interrupted run would (tests, sweeps)."""

    def __init__(self, step: int) -> None:
        self.step = int(step)

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_step >= self.step:
            trainer.should_stop = True


def build_trainer(cfg: DictConfig, out_dir: str | os.PathLike, budget_minutes: float | None = None, progress: bool = True) -> pl.Trainer:
    """A Trainer configured from ``cfg.train`` (precision, devices, strategy, clipping, logging)."""
    t = cfg.train
    out_dir = Path(out_dir)
    callbacks: list[Callback] = [PeriodicCheckpoint(out_dir / "checkpoints", int(t.checkpoint_every)), LearningRateMonitor("step")]
    if t.get("stop_at_step"):
        callbacks.append(StopAtStep(int(t.stop_at_step)))
    if progress:
        callbacks.append(TQDMProgressBar(refresh_rate=max(1, int(t.log_every) // 5)))
    budget = budget_minutes if budget_minutes is not None else t.get("time_budget_minutes")
    return pl.Trainer(
        default_root_dir=str(out_dir),
        max_steps=int(t.max_steps),
        max_epochs=-1,
        max_time={"minutes": float(budget)} if budget else None,
        precision=str(t.precision),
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
        enable_progress_bar=progress,
        enable_model_summary=False,
        use_distributed_sampler=False,
        deterministic=bool(t.get("deterministic", False)),
    )


def prepare(cfg: DictConfig):
    """Build module and datamodule up front so a bad config fails before any training."""
    from uq4r.lit.datamodule import UQ4RDataModule
    from uq4r.lit.module import UQ4RModule

    for key in ("model", "data", "loss", "train"):
        if key not in cfg:
            raise KeyError(f"config has no '{key}' section (sections: {list(cfg.keys())})")
    pl.seed_everything(int(cfg.seed), workers=True, verbose=False)
    module = UQ4RModule(cfg)
    dm = UQ4RDataModule(cfg, seed=int(cfg.seed))
    dm.setup("fit")  # builds every dataset: typos in names or kwargs fail here
    return module, dm


def fit(cfg: DictConfig, out_dir: str | os.PathLike, resume: bool = False, budget_minutes: float | None = None, progress: bool = True) -> Path:
    """Train (or resume) into ``out_dir``; returns the path of the final checkpoint."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if budget_minutes is not None:
        cfg.train.time_budget_minutes = float(budget_minutes)  # the LR schedule anneals within it
    module, dm = prepare(cfg)
    (out_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    trainer = build_trainer(cfg, out_dir, budget_minutes, progress)
    ckpt = out_dir / "checkpoints" / "last.ckpt"
    ckpt_path = str(ckpt) if resume and ckpt.is_file() else None
    if resume and ckpt_path is None:
        print(f"uq4r train: no checkpoint at {ckpt}; starting from scratch", file=sys.stderr)
    trainer.fit(module, datamodule=dm, ckpt_path=ckpt_path)
    return ckpt


def main(argv: list[str] | None = None) -> int:
    """CLI entry: ``uq4r train CONFIG [key=value ...] [--out DIR] [--resume] [--budget-minutes M]``."""
    p = argparse.ArgumentParser(prog="uq4r train", description="Train UniQuery4R from a config.")
    p.add_argument("config", help="shipped config name or YAML path")
    p.add_argument("overrides", nargs="*", help="key=value overrides (e.g. train.max_steps=100)")
    p.add_argument("--out", default=None, help="run folder (default runs/<name>)")
    p.add_argument("--resume", action="store_true", help="continue from <out>/checkpoints/last.ckpt")
    p.add_argument("--budget-minutes", type=float, default=None, help="stop training after this many minutes")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    cfg = load_config(a.config, a.overrides)
    out = a.out or os.path.join("runs", str(cfg.get("name", "uq4r")))
    torch.set_float32_matmul_precision("high")
    ckpt = fit(cfg, out, resume=a.resume, budget_minutes=a.budget_minutes, progress=not a.no_progress)
    print(f"uq4r train: checkpoint {ckpt}")
    return 0
