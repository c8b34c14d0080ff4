"""One sweep run in its own process: fit -> reload -> evaluate, every outcome recorded in its folder."""

from __future__ import annotations

import json
import os
import traceback
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from uq4r.eval.clips import synthetic_eval_clips
from uq4r.io.checkpoint import read_checkpoint
from uq4r.io.provenance import write_run_json
from uq4r.sweep.state import JOB_JSON, atomic_write, read_job, set_status

__all__ = ["run_worker"]


def _start_run(run_dir: Path, job: dict[str, Any], cfg: DictConfig, resumed_from: int | None) -> dict[str, Any]:
    """Mark the run as running and write its ``run.json`` (provenance) -> that provenance."""
    (run_dir / "error.txt").unlink(missing_ok=True)
    set_status(run_dir, "running", resumed_from_step=resumed_from, pid=os.getpid())
    return write_run_json(
        run_dir,
        cfg,
        kind="sweep",
        base=job.get("base"),
        extra={
            "variant": job["variant"],
            "seed": job["seed"],
            "sweep_config_hash": job.get("config_hash"),
            "cap_minutes": job.get("budget_minutes"),
        },
    )


def _record_metrics(
    run_dir: Path, job: dict[str, Any], cfg: DictConfig, res: Any, resumed_from: int | None, prov: dict[str, Any]
) -> dict[str, float]:
    """Write ``metrics.json`` (metrics, steps, times, commit) and the final status -> the metrics."""
    max_steps = int(cfg.train.max_steps)
    truncated = res.steps is not None and res.steps < max_steps
    new_steps = (res.steps or 0) - (resumed_from or 0)
    git = prov.get("git") or {}
    out = {
        "variant": job["variant"],
        "seed": job["seed"],
        "steps": res.steps,
        "max_steps": max_steps,
        "truncated": truncated,
        "cap_minutes": job.get("budget_minutes"),
        "commit": git.get("commit"),
        "dirty": git.get("dirty"),
        "diff_sha256": git.get("diff_sha256"),
        "config_hash": job.get("config_hash"),
        "train_seconds_this_session": round(res.train_seconds, 1),
        "seconds_per_step": round(res.train_seconds / new_steps, 4) if new_steps > 0 else None,
        "eval_seconds": round(res.eval_seconds, 1),
        "resumed_from_step": resumed_from,
        "metrics": {k: float(v) for k, v in res.metrics.items()},
    }
    atomic_write(run_dir / "metrics.json", json.dumps(out, indent=2))
    set_status(run_dir, "truncated" if truncated else "done", steps=res.steps)
    return out["metrics"]


def run_worker(run_dir: str | os.PathLike, progress: bool = False) -> dict[str, float]:
    """Train (resuming from ``checkpoints/last.ckpt`` if present) then evaluate one run folder -> metrics.

    Writes ``run.json`` (provenance) at the start. A run whose wall-clock cap (``budget_minutes``)
    ended training before ``train.max_steps`` is evaluated and recorded as ``truncated``.
    On failure writes ``error.txt`` (traceback) and ``status.json`` = failed, then re-raises.
    Under DDP (several ranks) every rank trains; only rank 0 evaluates and writes.
    """
    run_dir = Path(run_dir)
    job = read_job(run_dir)
    if job is None:
        raise FileNotFoundError(f"{run_dir / JOB_JSON} is missing or unreadable: not a sweep run folder")
    rank = int(os.environ.get("RANK", os.environ.get("SLURM_PROCID", "0")))
    try:
        # imported here, inside the try: the driver imports this module without Lightning (uq4r.lit adds
        # seconds to every `uq4r sweep` / `uq4r compare` start), and a failing import is recorded in the run folder
        from uq4r.lit.fit_eval import fit_and_evaluate

        torch.set_float32_matmul_precision("high")
        cfg = OmegaConf.create(job["config_yaml"])
        ckpt = run_dir / "checkpoints" / "last.ckpt"
        resumed_from = int(read_checkpoint(ckpt)["global_step"]) if ckpt.is_file() else None
        prov = _start_run(run_dir, job, cfg, resumed_from) if rank == 0 else {}
        clips = synthetic_eval_clips(**job.get("eval_clips", {})) if rank == 0 else None
        # resume=True also for a run that never checkpointed: it starts fresh in its own (uq4r-written) folder
        res = fit_and_evaluate(
            cfg,
            run_dir,
            clips,
            resume=True,
            budget_minutes=job.get("budget_minutes"),
            progress=progress,
            anneal_to_budget=False,  # the budget is only a cap: every variant anneals over the same steps
            **job.get("eval_call", {}),
        )
        if rank != 0 or res.metrics is None:
            return {}
        return _record_metrics(run_dir, job, cfg, res, resumed_from, prov)
    except BaseException as err:  # KeyboardInterrupt too: the folder must say why it stopped
        if rank == 0:
            (run_dir / "error.txt").write_text(f"{type(err).__name__}: {err}\n\n{traceback.format_exc()}")
            set_status(run_dir, "failed", error=f"{type(err).__name__}: {err}"[:500])
        raise
