"""``uq4r train CONFIG [key=value ...]``: Lightning training with atomic checkpoints, exact resume and safe stops.

One concern per module: ``run_folder`` (layout, ``--resume`` / ``--overwrite`` policy, resume
checks), ``callbacks`` (rolling checkpoint, non-finite guard, signal stops, progress), ``trainer``
(the ``Trainer`` from ``cfg.train``); this module checks, builds and fits (``prepare``, ``fit``)
and holds the CLI.

Safety (docs/reliability.md): the config is type- and range-checked and every component is
built before the folder is touched; an existing run is continued only with ``--resume`` (after
checking that the checkpoint fits the config) and replaced only with ``--overwrite``; a lock
stops a second run on the same folder. SIGTERM / SIGINT finish the current step, save
``last.ckpt`` and exit with 128 + signal, printing the command that resumes. A NaN or inf loss
stops at once (exit 1), naming the step and the loss terms; the last finite checkpoint stays.
SLURM: a requeued job (``SLURM_RESTART_COUNT`` > 0) resumes from the newest checkpoint without ``--resume``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shlex
import sys
from pathlib import Path

import lightning.pytorch as pl
import torch
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig, OmegaConf

from uq4r.config import load_config
from uq4r.errors import run_cli
from uq4r.io import safety
from uq4r.io.provenance import summary_line, write_run_json
from uq4r.lit.callbacks import GracefulStop, PeriodicCheckpoint
from uq4r.lit.datamodule import UQ4RDataModule
from uq4r.lit.dryrun import dry_run
from uq4r.lit.freezing import apply_freezing
from uq4r.lit.freezing import is_primary_process as _is_primary_process
from uq4r.lit.module import UQ4RModule
from uq4r.lit.run_folder import check_folder, check_resume, resume_checkpoint, start_folder
from uq4r.lit.trainer import build_trainer
from uq4r.lit.validate import check_budget_minutes, validate_train_config

__all__ = ["prepare", "fit", "main"]


def prepare(cfg: DictConfig) -> tuple[UQ4RModule, UQ4RDataModule]:
    """Check the config's values, then build module and datamodule so a bad config fails before any training."""
    validate_train_config(cfg)
    pl.seed_everything(int(cfg.seed), workers=True, verbose=False)
    module = UQ4RModule(cfg)  # `model.<part>.weights` files load here, strictly
    apply_freezing(cfg, module)
    dm = UQ4RDataModule(cfg, seed=int(cfg.seed))
    dm.setup("fit")  # builds every dataset: typos in names or kwargs fail here
    return module, dm


def fit(
    cfg: DictConfig,
    out_dir: str | os.PathLike,
    resume: bool = False,
    budget_minutes: float | None = None,
    progress: bool = True,
    overwrite: bool = False,
    resume_command: str | None = None,
    anneal_to_budget: bool = True,
) -> Path:
    """Train (or resume) into ``out_dir`` -> path of the final checkpoint; nothing is written before validation.

    ``resume`` continues from the newest checkpoint (starts fresh when there is none);
    ``overwrite`` restarts a run folder uq4r wrote; ``resume_command`` is printed on a stop signal.
    ``budget_minutes`` stops training on the wall clock; with ``anneal_to_budget`` the learning-rate
    schedule also anneals against it, otherwise it is only a cap and the schedule follows the steps
    (sweeps at equal steps: a slow run must not anneal earlier than a fast one).
    """
    out_dir = Path(out_dir)
    check_budget_minutes(budget_minutes)
    if budget_minutes is not None and anneal_to_budget:
        cfg.train.time_budget_minutes = float(budget_minutes)
    if int(os.environ.get("SLURM_RESTART_COUNT", "0") or 0) > 0:
        resume = True  # a requeued SLURM job reruns its command: continue, never restart
    primary = _is_primary_process()
    if primary:
        check_folder(out_dir, resume, overwrite)  # cheap, before building anything
    module, dm = prepare(cfg)
    with contextlib.ExitStack() as stack:
        if primary:
            stack.enter_context(safety.output_lock(out_dir))
            check_folder(out_dir, resume, overwrite)  # again, now that no other run can change it
        ckpt = resume_checkpoint(out_dir) if resume else None
        if ckpt is not None:
            check_resume(ckpt, cfg, module)
        elif resume and primary:
            print(f"uq4r train: no checkpoint in {out_dir / 'checkpoints'}; starting from scratch", file=sys.stderr)
        if primary:
            start_folder(out_dir, overwrite, fresh=ckpt is None)
            (out_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
            # stdout: stderr carries only warnings and the one-line errors
            print(summary_line(write_run_json(out_dir, cfg)), flush=True)
        trainer = build_trainer(cfg, out_dir, budget_minutes, progress, resume_command)
        # Trainer.callbacks is assigned by Lightning's callback connector; the class does not declare it
        stop = next(c for c in trainer.callbacks if isinstance(c, GracefulStop))  # type: ignore[attr-defined]
        periodic = next(c for c in trainer.callbacks if isinstance(c, PeriodicCheckpoint))  # type: ignore[attr-defined]
        with stop.installed():
            try:
                trainer.fit(module, datamodule=dm, ckpt_path=str(ckpt) if ckpt is not None else None)
            except SIGTERMException:
                path = periodic.last_path if periodic.last_path.is_file() else None
                raise stop.stop_error(trainer.global_step, path) from None
        last = periodic.last_path
        if primary and not last.is_file():
            raise RuntimeError(f"training ended without writing {last}")
    return last


def _resume_hint(a: argparse.Namespace, out: Path) -> str:
    cmd = ["uq4r", "train", a.config, *a.overrides, "--out", str(out), "--resume"]
    if a.budget_minutes is not None:
        cmd += ["--budget-minutes", f"{a.budget_minutes:g}"]
    if a.no_progress:
        cmd.append("--no-progress")
    return shlex.join(cmd)


def main(argv: list[str] | None = None) -> int:
    """CLI entry: ``uq4r train CONFIG [key=value ...] [--out DIR] [--resume | --overwrite] [--budget-minutes M] [--dry-run]``."""
    p = argparse.ArgumentParser(prog="uq4r train", description="Train UniQuery4R from a config.")
    p.add_argument("config", help="shipped config name or YAML path")
    p.add_argument("overrides", nargs="*", help="key=value overrides (e.g. train.max_steps=100)")
    p.add_argument("--out", default=None, help="run folder (default runs/<name>)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true", help="continue from <out>/checkpoints/last.ckpt (fresh if none)")
    mode.add_argument("--overwrite", action="store_true", help="start again in a run folder uq4r wrote")
    p.add_argument("--budget-minutes", type=float, default=None, help="stop training after this many minutes")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="build everything (model on the meta device), draw one sample per dataset, print counts; no training",
    )
    a = p.parse_intermixed_args(argv)

    def run() -> int:
        cfg = load_config(a.config, a.overrides)
        if a.dry_run:
            print(dry_run(cfg))
            return 0
        out = safety.resolve(a.out or os.path.join("runs", str(cfg.get("name", "uq4r"))))
        torch.set_float32_matmul_precision("high")
        ckpt = fit(
            cfg,
            out,
            resume=a.resume,
            budget_minutes=a.budget_minutes,
            progress=not a.no_progress,
            overwrite=a.overwrite,
            resume_command=_resume_hint(a, out),
        )
        print(f"uq4r train: checkpoint {ckpt}")
        return 0

    return run_cli("uq4r train", run)
