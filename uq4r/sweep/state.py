"""Run folders on disk: ``job.json`` (what to run) / ``status.json`` / ``metrics.json``, written atomically.

``run.json`` (provenance: code, machine, config; ``uq4r.io.provenance``) is written by the worker when the
run starts. Folders made before ``job.json`` existed kept the job in ``run.json``; they still read.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from uq4r.io import safety
from uq4r.io.provenance import config_hash
from uq4r.sweep.spec import Run, SweepSpec, Variant

__all__ = [
    "JOB_JSON",
    "run_dir_for",
    "prepare_runs",
    "read_job",
    "is_finished",
    "finished_match",
    "clear_finished",
    "read_json",
    "set_status",
    "atomic_write",
    "tail",
]

JOB_JSON = "job.json"


def atomic_write(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file, so a reader never sees half a file."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def read_json(path: Path) -> dict[str, Any] | None:
    """The JSON object in ``path``; None when it is missing or unreadable."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def set_status(run_dir: Path, status: str, **extra: Any) -> None:
    """Update the run's ``status.json`` (status, time, ``extra`` fields; earlier fields kept)."""
    old = read_json(run_dir / "status.json") or {}
    old.update(extra, status=status, time=time.strftime("%Y-%m-%d %H:%M:%S"))
    atomic_write(run_dir / "status.json", json.dumps(old, indent=2))


def run_dir_for(out_dir: Path, variant: Variant, seed: int) -> Path:
    """Folder of one run: ``out/runs/<variant>/seed_<seed>``."""
    return Path(out_dir) / "runs" / variant.name / f"seed_{int(seed)}"


def read_job(run_dir: str | os.PathLike) -> dict[str, Any] | None:
    """A run folder's job (``job.json``, or the ``run.json`` of folders from before it) -> dict or None."""
    d = Path(run_dir)
    job = read_json(d / JOB_JSON)
    if job is None:
        legacy = read_json(d / "run.json")
        job = legacy if legacy is not None and "config_yaml" in legacy else None
    return job


def prepare_runs(spec: SweepSpec, out_dir: str | os.PathLike, cfgs: Mapping[tuple[str, int], DictConfig]) -> list[Run]:
    """Create run folders with ``job.json`` (config + hash + eval + cap); refuses a folder holding another config."""
    out_dir = Path(out_dir)
    if (
        out_dir.is_dir()
        and any(out_dir.iterdir())
        and not safety.has_marker(out_dir)
        and not (out_dir / "spec.yaml").is_file()
    ):
        raise ValueError(f"--out {out_dir} is a non-empty folder that holds no sweep; choose another --out")
    out_dir.mkdir(parents=True, exist_ok=True)
    if not safety.has_marker(out_dir):
        safety.write_marker(out_dir, "sweep")
    if spec.raw is not None:
        atomic_write(out_dir / "spec.yaml", OmegaConf.to_yaml(spec.raw))
    runs = []
    for v in spec.variants:
        for s in spec.seeds:
            d = run_dir_for(out_dir, v, s)
            d.mkdir(parents=True, exist_ok=True)
            cfg_yaml = OmegaConf.to_yaml(cfgs[(v.name, s)], resolve=True)
            job = {
                "variant": v.name,
                "label": v.label,
                "seed": int(s),
                "overrides": list(v.overrides),
                "base": spec.base,
                "config_yaml": cfg_yaml,
                "config_hash": config_hash(cfgs[(v.name, s)]),
                "budget_minutes": spec.budget_minutes,
                "eval_clips": spec.eval_clip_kwargs(),
                "eval_call": spec.eval_call_kwargs(),
            }
            old = read_job(d)
            if old is not None and old.get("config_yaml") != cfg_yaml:
                raise ValueError(
                    f"run folder {d} was made with a different config than the spec now gives for variant "
                    f"'{v.name}' seed {s}; use another --out (or delete that folder) instead of mixing experiments"
                )
            if old is None or old != job or not (d / JOB_JSON).is_file():
                atomic_write(d / JOB_JSON, json.dumps(job, indent=2))
            runs.append(Run(v, int(s), d))
    return runs


def is_finished(run_dir: Path) -> bool:
    """A run is finished when it has written its metrics."""
    return (Path(run_dir) / "metrics.json").is_file()


def finished_match(run_dir: Path, commit: str | None, cfg_hash: str) -> tuple[bool, str]:
    """(finished with this config hash and commit, why not) for a run folder with ``metrics.json``."""
    m = read_json(Path(run_dir) / "metrics.json")
    if m is None:
        return False, "not finished"
    old_commit, old_hash = m.get("commit"), m.get("config_hash")
    if old_hash is not None and old_hash != cfg_hash:
        return False, f"finished with config {str(old_hash)[:12]}, now {cfg_hash[:12]}"
    if "commit" in m and old_commit != commit:
        return False, f"finished at commit {str(old_commit)[:10]}, now {str(commit)[:10]}"
    return True, f"finished at commit {str(old_commit)[:10]} with config {cfg_hash[:12]}"


def clear_finished(run_dir: Path) -> Path | None:
    """Set a finished run aside to train it again: ``metrics.json`` -> ``metrics.<commit>.json``; logs, checkpoints go."""
    d = Path(run_dir)
    m = read_json(d / "metrics.json") or {}
    kept = None
    if (d / "metrics.json").is_file():
        kept = d / f"metrics.{str(m.get('commit') or 'unknown')[:10]}.json"
        os.replace(d / "metrics.json", kept)
    for name in ("checkpoints", "csv", "tb"):
        if (d / name).is_dir():
            shutil.rmtree(d / name)
    for name in ("status.json", "error.txt", "config.yaml"):
        (d / name).unlink(missing_ok=True)
    return kept


def tail(path: Path, n: int = 40) -> str:
    """The last ``n`` lines of a text file ("" when unreadable)."""
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""
