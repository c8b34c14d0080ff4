"""The run folder of ``uq4r train``: what counts as a run, when it may be continued or replaced, which checkpoint resumes.

Layout (``--out``, default ``runs/<name>``)::

    .uq4r-output           marker: uq4r wrote this folder (``--overwrite`` needs it)
    config.yaml            resolved config (also inside every checkpoint)
    checkpoints/last.ckpt  written atomically every ``train.checkpoint_every`` steps, at the end and on a stop signal
    csv/, tb/              CSV and TensorBoard logs

An existing run is continued only with ``--resume`` (after checking that the checkpoint fits
the config) and replaced only with ``--overwrite``, and only when uq4r wrote it.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

from omegaconf import DictConfig, OmegaConf

from uq4r.errors import UserError
from uq4r.io import safety
from uq4r.io.checkpoint import checkpoint_config, model_state_dict, read_checkpoint
from uq4r.io.state_dict import mismatched_keys

if TYPE_CHECKING:
    from uq4r.lit.module import UQ4RModule

__all__ = ["RUN_ARTEFACTS", "holds_run", "resume_checkpoint", "check_folder", "check_resume", "start_folder"]

# what uq4r train writes into a run folder (and all that --overwrite removes)
RUN_ARTEFACTS = ("config.yaml", "checkpoints", "csv", "tb")


def holds_run(out: Path) -> bool:
    """Whether ``out`` holds a run: the uq4r marker, any of ``RUN_ARTEFACTS`` or a SLURM checkpoint."""
    return out.is_dir() and (
        safety.has_marker(out) or any((out / n).exists() for n in RUN_ARTEFACTS) or any(out.glob("hpc_ckpt_*.ckpt"))
    )


def resume_checkpoint(out: Path) -> Path | None:
    """The newest of ``checkpoints/last.ckpt`` and Lightning's SLURM ``hpc_ckpt_N.ckpt`` in ``out``."""
    found = [p for p in [out / "checkpoints" / "last.ckpt", *out.glob("hpc_ckpt_*.ckpt")] if p.is_file()]
    return max(found, key=lambda p: p.stat().st_mtime_ns) if found else None


def check_folder(out: Path, resume: bool, overwrite: bool) -> None:
    """UserError unless ``out`` may be written: new, continued with ``resume`` or replaced with ``overwrite``."""
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file, not a run folder")
    if not holds_run(out) or resume:
        return
    if not overwrite:
        ckpt = resume_checkpoint(out)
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
    bad = mismatched_keys(module.model.state_dict(), sd)
    if bad:
        raise UserError(
            f"cannot resume from {ckpt_path} (step {step}): its weights do not fit the model "
            f"({len(bad)} tensors differ, e.g. {', '.join(bad[:3])})"
        )
    return step


def start_folder(out: Path, overwrite: bool, fresh: bool) -> None:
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
