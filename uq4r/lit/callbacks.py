"""Training callbacks: the rolling atomic checkpoint, a step stop, the non-finite loss guard, safe signal stops, plain progress.

Safety (docs/reliability.md): SIGTERM / SIGINT finish the current step, save ``last.ckpt`` and
exit with 128 + signal, printing the command that resumes. A NaN or inf loss stops at once,
naming the step and the loss terms; the last finite checkpoint stays. SLURM: on the requeue
signal (SIGUSR1) Lightning's auto-requeue handler runs at the next step boundary (``GracefulStop``).
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.utilities.exceptions import SIGTERMException

from uq4r.errors import NonFiniteLossError, RunStopped

__all__ = ["PeriodicCheckpoint", "StopAtStep", "NonFiniteLossGuard", "GracefulStop", "PlainProgress"]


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
