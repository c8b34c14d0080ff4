"""``uq4r train CONFIG [key=value ...]``: Lightning training with atomic checkpoints, exact resume and safe stops.

Run folder layout (``--out``, default ``runs/<name>``)::

    .uq4r-output           marker: uq4r wrote this folder (``--overwrite`` needs it)
    config.yaml            resolved config (also inside every checkpoint)
    checkpoints/last.ckpt  written atomically every ``train.checkpoint_every`` steps, at the end and on a stop signal
    csv/, tb/              CSV and TensorBoard logs

Safety (docs/reliability.md): the config is type- and range-checked and every component is
built before the folder is touched; an existing run is continued only with ``--resume`` (after
checking that the checkpoint fits the config) and replaced only with ``--overwrite``; a lock
stops a second run on the same folder. SIGTERM / SIGINT finish the current step, save
``last.ckpt`` and exit with 128 + signal, printing the command that resumes. A NaN or inf loss
stops at once (exit 1), naming the step and the loss terms; the last finite checkpoint stays.
SLURM: on the requeue signal (SIGUSR1) Lightning's ``SLURMEnvironment`` (auto-requeue) saves
``hpc_ckpt_N.ckpt`` and requeues the job, run at the next step boundary (``GracefulStop``); a
requeued job (``SLURM_RESTART_COUNT`` > 0) resumes from the newest checkpoint without ``--resume``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shlex
import shutil
import signal
import sys
import time
from collections.abc import Iterator
from datetime import timedelta
from pathlib import Path
from typing import TYPE_CHECKING, Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback, LearningRateMonitor, TQDMProgressBar
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from lightning.pytorch.plugins.io import TorchCheckpointIO
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig, OmegaConf

from uq4r.config import load_config
from uq4r.errors import NonFiniteLossError, RunStopped, UserError, run_cli
from uq4r.io import safety
from uq4r.io.torch_files import atomic_torch_save, load_torch_file
from uq4r.lit.freezing import FrozenBackboneEval, apply_freezing
from uq4r.lit.freezing import is_primary_process as _is_primary_process
from uq4r.lit.validate import check_budget_minutes, validate_train_config

if TYPE_CHECKING:
    from uq4r.lit.module import UQ4RModule

__all__ = [
    "AtomicCheckpointIO",
    "PeriodicCheckpoint",
    "StopAtStep",
    "NonFiniteLossGuard",
    "GracefulStop",
    "PlainProgress",
    "FrozenBackboneEval",
    "apply_freezing",
    "RUN_ARTEFACTS",
    "build_trainer",
    "prepare",
    "check_resume",
    "fit",
    "main",
]

# what uq4r train writes into a run folder (and all that --overwrite removes)
RUN_ARTEFACTS = ("config.yaml", "checkpoints", "csv", "tb")


class AtomicCheckpointIO(TorchCheckpointIO):
    """Checkpoint IO that writes a temp file and renames it, and reads weights-only (no code from a file)."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: str | os.PathLike, storage_options: Any = None) -> None:
        atomic_torch_save(checkpoint, path)

    def load_checkpoint(
        self, path: str | os.PathLike, map_location: Any = None, weights_only: bool | None = None
    ) -> dict[str, Any]:
        # weights_only is forced: Lightning's loop state is plain containers (see uq4r.io.torch_files.SAFE_GLOBALS)
        return load_torch_file(path, "checkpoint")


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

    def save(self, trainer: pl.Trainer) -> Path:
        """Save the full training state at the current step (once per step) -> path; never non-finite weights."""
        if trainer.global_step != self._last_saved:
            bad = _first_non_finite(trainer.lightning_module)
            if bad is not None:  # a finite loss with non-finite gradients: keep the last good checkpoint
                kept = (
                    f"the last finite checkpoint is kept: {self.last_path}"
                    if self.last_path.is_file()
                    else "no checkpoint was written"
                )
                raise NonFiniteLossError(
                    f"training stopped: weight {bad} is NaN or inf after step {trainer.global_step}; "
                    f"{kept}. Lower train.lr or check the data"
                )
            trainer.save_checkpoint(
                self.last_path, weights_only=False
            )  # full state for --resume (and no per-save log line)
            self._last_saved = trainer.global_step
        return self.last_path

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module, outputs, batch, batch_idx) -> None:
        if self.every > 0 and trainer.global_step > 0 and trainer.global_step % self.every == 0:
            self.save(trainer)

    def on_train_end(self, trainer: pl.Trainer, pl_module) -> None:
        self.save(trainer)


def _first_non_finite(module: torch.nn.Module | None) -> str | None:
    """Name of the first parameter holding NaN / inf, or None."""
    for name, p in module.named_parameters() if module is not None else ():
        if p.is_floating_point() and not bool(torch.isfinite(p.detach()).all()):
            return name
    return None


class StopAtStep(Callback):
    """Stop cleanly after ``step`` optimizer steps, as an interrupted run would (tests, sweeps)."""

    def __init__(self, step: int) -> None:
        self.step = int(step)

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_step >= self.step:
            trainer.should_stop = True


class NonFiniteLossGuard(Callback):
    """Raise NonFiniteLossError before the backward of a NaN / inf loss, naming the step and the bad terms."""

    def __init__(self, checkpoint: PeriodicCheckpoint) -> None:
        self.checkpoint = checkpoint

    def on_before_backward(self, trainer: pl.Trainer, pl_module: pl.LightningModule, loss: torch.Tensor) -> None:
        if bool(torch.isfinite(loss.detach()).all()):
            return
        terms = getattr(pl_module, "last_terms", None) or {}
        bad = {k: float(v.float().mean()) for k, v in terms.items() if not bool(torch.isfinite(v).all())}
        # name the loss terms themselves ("loss/flow"), not their parts or the diagnostics, when there are such
        top = {k: v for k, v in bad.items() if k.count("/") == 1 and k.startswith("loss/") and k != "loss/total"} or bad
        shown = [f"{k}={v:g}" for k, v in list(top.items())[:6]] + (["..."] if len(top) > 6 else [])
        which = (
            f"non-finite terms: {', '.join(shown)}" if top else "every term is finite: their weighted sum overflowed"
        )
        kept = (
            f"the last finite checkpoint is kept: {self.checkpoint.last_path}"
            if self.checkpoint.last_path.is_file()
            else "no checkpoint was written before it"
        )
        raise NonFiniteLossError(
            f"training stopped: the loss is {float(loss.detach().float()):g} at step {trainer.global_step + 1} ({which}); "
            f"{kept}. Lower train.lr or check the data"
        )


class GracefulStop(Callback):
    """SIGTERM / SIGINT: finish the current step, save ``last.ckpt`` atomically, raise RunStopped.

    Signal handlers only set flags; all work happens between steps. Lightning's own handlers
    do work inside the handler (logging, and on SLURM's requeue signal: closing the loggers,
    saving ``hpc_ckpt_N.ckpt``, ``scontrol requeue``), which deadlocks when the signal lands
    while the main thread holds a logger's lock. So at train start this callback takes the
    signals over and calls Lightning's requeue handler itself at the next step boundary; stop
    signals are still forwarded to DDP children and set Lightning's flag, which it broadcasts to
    every rank. A second SIGINT interrupts at once (no save).
    """

    def __init__(self, checkpoint: PeriodicCheckpoint, resume_command: str) -> None:
        self.checkpoint = checkpoint
        self.resume_command = resume_command
        self.signum: int | None = None
        self.trainer: pl.Trainer | None = None
        self._previous: dict[int, Any] = {}
        self._requeue_handler: Any = None
        self._requeue_pending: int | None = None

    @contextlib.contextmanager
    def installed(self) -> Iterator[None]:
        """Install the SIGTERM / SIGINT handlers for the ``with`` body (main thread only); restore after."""
        try:
            for s in (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1):
                self._previous[s] = signal.getsignal(s)
            for s in (signal.SIGTERM, signal.SIGINT):
                signal.signal(s, self._handler)
        except ValueError:  # not the main thread: signals stay as they are
            self._previous = {}
        try:
            yield
        finally:
            for signum, h in self._previous.items():
                signal.signal(signum, h)
            self._previous = {}

    def _handler(self, signum: int, frame: Any) -> None:
        if self.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt  # the user insists
        first = self.signum is None
        self.signum = signum
        trainer = self.trainer
        if trainer is None:
            return
        launcher = getattr(trainer.strategy, "launcher", None)
        if first and launcher is not None:  # DDP children started by this process get the signal too
            launcher.kill(signum)
        connector = getattr(trainer, "_signal_connector", None)
        if connector is not None:  # Lightning broadcasts this flag to every DDP rank
            connector.received_sigterm = True

    def _defer_requeue(self, signum: int, frame: Any) -> None:
        self._requeue_pending = signum

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        self.trainer = trainer

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if not self._previous:  # handlers were not ours to set (not the main thread)
            return
        usr1 = signal.getsignal(signal.SIGUSR1)
        if callable(usr1) and usr1 is not self._previous.get(signal.SIGUSR1):  # Lightning's SLURM auto-requeue
            self._requeue_handler = usr1
            signal.signal(signal.SIGUSR1, self._defer_requeue)
        for s in (signal.SIGTERM, signal.SIGINT):
            signal.signal(s, self._handler)

    def stop_error(self, step: int, path: Path | None) -> RunStopped:
        """The RunStopped for a stop at ``step`` with the checkpoint at ``path``."""
        sig = signal.Signals(self.signum or signal.SIGTERM)
        saved = f"checkpoint {path}" if path is not None else "no checkpoint saved"
        return RunStopped(
            f"stopped at step {step} ({sig.name}; {saved}); resume with: {self.resume_command}",
            exit_code=128 + int(sig),
        )

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module, outputs, batch, batch_idx) -> None:
        if self._requeue_pending is not None and self._requeue_handler is not None:
            signum, self._requeue_pending = self._requeue_pending, None
            self._requeue_handler(signum, None)  # Lightning: hpc_ckpt_N.ckpt + scontrol requeue, between steps
        if self.signum is not None and trainer.world_size == 1:
            raise self.stop_error(trainer.global_step, self.checkpoint.save(trainer))

    def on_exception(self, trainer: pl.Trainer, pl_module: pl.LightningModule, exception: BaseException) -> None:
        # Lightning raises SIGTERMException outside the batch end (validation, DDP broadcast): the state is
        # consistent there too (between steps), so save it
        if isinstance(exception, SIGTERMException):
            if self.signum is None:
                self.signum = signal.SIGTERM
            self.checkpoint.save(trainer)


class PlainProgress(Callback):
    """One plain line per ``every`` steps on stderr (for logs: no cursor escapes)."""

    def __init__(self, every: int) -> None:
        self.every = max(1, int(every))
        self._t0 = 0.0
        self._step0 = 0

    def on_train_start(self, trainer: pl.Trainer, pl_module) -> None:
        self._t0, self._step0 = time.perf_counter(), trainer.global_step
        print(
            f"uq4r train: training from step {trainer.global_step} (max_steps {trainer.max_steps})",
            file=sys.stderr,
            flush=True,
        )

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        if step % self.every:
            return
        loss = outputs.get("loss") if isinstance(outputs, dict) else outputs
        per = (time.perf_counter() - self._t0) / max(1, step - self._step0)
        text = f" loss {float(loss):.4f}" if isinstance(loss, torch.Tensor) else ""
        print(f"uq4r train: step {step}{text} ({per:.2f} s/step)", file=sys.stderr, flush=True)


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


def prepare(cfg: DictConfig):
    """Check the config's values, then build module and datamodule so a bad config fails before any training."""
    from uq4r.lit.datamodule import UQ4RDataModule
    from uq4r.lit.module import UQ4RModule

    validate_train_config(cfg)
    pl.seed_everything(int(cfg.seed), workers=True, verbose=False)
    module = UQ4RModule(cfg)  # `model.<part>.weights` files load here, strictly
    apply_freezing(cfg, module)
    dm = UQ4RDataModule(cfg, seed=int(cfg.seed))
    dm.setup("fit")  # builds every dataset: typos in names or kwargs fail here
    return module, dm


def _holds_run(out: Path) -> bool:
    return out.is_dir() and (
        safety.has_marker(out) or any((out / n).exists() for n in RUN_ARTEFACTS) or any(out.glob("hpc_ckpt_*.ckpt"))
    )


def _resume_checkpoint(out: Path) -> Path | None:
    """The newest of ``checkpoints/last.ckpt`` and Lightning's SLURM ``hpc_ckpt_N.ckpt`` in ``out``."""
    found = [p for p in [out / "checkpoints" / "last.ckpt", *out.glob("hpc_ckpt_*.ckpt")] if p.is_file()]
    return max(found, key=lambda p: p.stat().st_mtime_ns) if found else None


def _check_folder(out: Path, resume: bool, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file, not a run folder")
    if not _holds_run(out) or resume:
        return
    if not overwrite:
        ckpt = _resume_checkpoint(out)
        what = f"an earlier run (checkpoint {ckpt})" if ckpt else "an earlier run"
        raise UserError(
            f"{out} holds {what}; pass --resume to continue it, --overwrite to start it again, or choose another --out"
        )
    if not safety.has_marker(out):
        raise UserError(
            f"--overwrite replaces only run folders uq4r wrote, and {out} has no {safety.MARKER} marker; "
            "move it away or choose another --out"
        )


def _flat(node: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(node, dict):
        out: dict[str, Any] = {}
        for k, v in node.items():
            out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: node}


def check_resume(ckpt_path: str | os.PathLike, cfg: DictConfig, module: UQ4RModule) -> int:
    """UserError unless the checkpoint's model config and weight shapes match ``cfg`` / ``module`` -> its step."""
    from uq4r.io.checkpoint import checkpoint_config, model_state_dict, read_checkpoint

    ckpt = read_checkpoint(ckpt_path, mmap=True)  # mapped lazily: only the config and the shapes are read
    step = int(ckpt.get("global_step", -1))
    old = _flat(OmegaConf.to_container(checkpoint_config(ckpt).get("model", {}), resolve=True), "model")
    new = _flat(OmegaConf.to_container(cfg.model, resolve=True), "model")
    diff = [k for k in sorted(set(old) | set(new)) if old.get(k, "<absent>") != new.get(k, "<absent>")]
    if diff:
        shown = ", ".join(
            f"{k} ({old.get(k, '<absent>')!r} in the checkpoint, {new.get(k, '<absent>')!r} now)" for k in diff[:5]
        )
        more = f" and {len(diff) - 5} more" if len(diff) > 5 else ""
        raise UserError(
            f"cannot resume from {ckpt_path} (step {step}): the config differs in {shown}{more}; resume with "
            "the run's own config.yaml, or train into another --out"
        )
    sd = model_state_dict(ckpt)
    from uq4r.io.state_dict import mismatched_keys

    bad = mismatched_keys(module.model.state_dict(), sd)
    if bad:
        raise UserError(
            f"cannot resume from {ckpt_path} (step {step}): its weights do not fit the model "
            f"({len(bad)} tensors differ, e.g. {', '.join(bad[:3])})"
        )
    return step


def _start_folder(out: Path, overwrite: bool, fresh: bool) -> None:
    """Create (or, with ``overwrite``, empty of uq4r's artefacts) the run folder; remove dead temp files."""
    if overwrite and fresh:
        for name in RUN_ARTEFACTS:
            p = out / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
        for p in out.glob("hpc_ckpt_*.ckpt"):
            p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    safety.clean_stale_tmp_files(out)
    safety.clean_stale_tmp_files(out / "checkpoints")
    if not safety.has_marker(out):
        safety.write_marker(out, "train")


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
        _check_folder(out_dir, resume, overwrite)  # cheap, before building anything
    module, dm = prepare(cfg)
    with contextlib.ExitStack() as stack:
        if primary:
            stack.enter_context(safety.output_lock(out_dir))
            _check_folder(out_dir, resume, overwrite)  # again, now that no other run can change it
        ckpt = _resume_checkpoint(out_dir) if resume else None
        if ckpt is not None:
            check_resume(ckpt, cfg, module)
        elif resume and primary:
            print(f"uq4r train: no checkpoint in {out_dir / 'checkpoints'}; starting from scratch", file=sys.stderr)
        if primary:
            _start_folder(out_dir, overwrite, fresh=ckpt is None)
            (out_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
            from uq4r.io.provenance import summary_line, write_run_json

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
            from uq4r.lit.dryrun import dry_run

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
