"""Run folders on disk: ``run.json`` / ``status.json`` / ``metrics.json``, written atomically."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from uq4r.sweep.spec import Run, SweepSpec, Variant

__all__ = ["run_dir_for", "prepare_runs", "is_finished", "read_json", "set_status", "atomic_write", "tail"]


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


def prepare_runs(spec: SweepSpec, out_dir: str | os.PathLike, cfgs: Mapping[tuple[str, int], DictConfig]) -> list[Run]:
    """Create run folders with ``run.json`` (config + eval + budget); refuses a folder holding another config."""
    from uq4r import safety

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
                "config_yaml": cfg_yaml,
                "budget_minutes": spec.budget_minutes,
                "eval_clips": spec.eval_clip_kwargs(),
                "eval_call": spec.eval_call_kwargs(),
            }
            old = read_json(d / "run.json")
            if old is not None and old.get("config_yaml") != cfg_yaml:
                raise ValueError(
                    f"run folder {d} was made with a different config than the spec now gives for variant "
                    f"'{v.name}' seed {s}; use another --out (or delete that folder) instead of mixing experiments"
                )
            if old is None or old != job:
                atomic_write(d / "run.json", json.dumps(job, indent=2))
            runs.append(Run(v, int(s), d))
    return runs


def is_finished(run_dir: Path) -> bool:
    """A run is finished when it has written its metrics."""
    return (Path(run_dir) / "metrics.json").is_file()


def tail(path: Path, n: int = 40) -> str:
    """The last ``n`` lines of a text file ("" when unreadable)."""
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""
