"""``uq4r sweep SPEC``: ablation grids from a YAML spec -> per-run folders -> a paper-style results table.

A *spec* (see ``uq4r/configs/ablations/*.yaml`` and ``docs/sweeps.md``)::

    name: flow_param                  # default: the file's stem
    base: quickstart                  # config name or path (relative to the spec file first)
    overrides: [train.max_steps=300]  # applied to every variant
    axes:                             # product of the axes = the grid; label -> overrides
      flow:
        dir_mag: []
        cartesian: ["model.heads.flow.param={name: cartesian}"]
    variants:                         # and/or explicit named rows (appended after the grid)
      - {name: ref, label: "+ local depth (ref.)", overrides: []}
    seeds: [2024, 12024, 22024]       # one run per (variant, seed); the table shows mean +- std
    budget_minutes: 5                 # cap on each run's training wall-clock (null: none)
    eval: {num_clips: 4, num_views: 4, height: 56, width: 56, num_tracks: 256, max_targets: 64}
    metrics: [flow_tau, flow_epe]     # table columns and bar-chart panels
    labels: {flow_tau: "Flow tau"}    # optional column headers
    slurm: {nodes: 1, gpus_per_node: 1, timeout_min: 720, partition: null, cpus_per_task: 8}

CLI ``key=value`` overrides apply to every variant's config, after the spec's own (later wins),
except ``sweep.<key>=value``, which edits the spec itself (``sweep.base=base``,
``sweep.seeds=[2024]``, ``sweep.eval.height=504``): that is how a GPU user moves a shipped
tiny-scale spec to paper scale.

Output folder (``--out``, default ``runs/sweeps/<name>``)::

    spec.yaml                       the spec as run (with sweep.* overrides)
    runs/<variant>/seed_<seed>/     run.json (what to run), config.yaml (resolved), log.txt,
                                    csv/ tb/ logs, checkpoints/last.ckpt, metrics.json,
                                    status.json ({"status": running|done|failed, ...}), error.txt
    results.md, results.csv         variants as rows, mean +- std over finished seeds
    runs.csv, results.png           one row per run; bar chart of the chosen metrics

Choices: each run trains in its own subprocess (``python -m uq4r.sweep _worker RUN_DIR``), so
a crash, an OOM kill or a Python error in one run is recorded in its folder and never stops
the others. A run is *finished* when its ``metrics.json`` exists; re-running the same command
skips finished runs and resumes unfinished ones from ``checkpoints/last.ckpt`` (Lightning
restores optimizer, scheduler, step and the ``max_time`` timer, so a budget spans restarts).
A run folder whose stored config differs from the one the spec now resolves to is an error
(use another ``--out``) rather than a silent mix of two experiments. Validation before any
training builds every variant's model on the meta device (no memory, no weights) and its
datasets, so a typo anywhere fails the whole sweep up front with the registry's message.
"""
from __future__ import annotations

import argparse
import csv
import itertools
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from omegaconf import DictConfig, ListConfig, OmegaConf

__all__ = [
    "SweepSpec",
    "Variant",
    "Run",
    "load_spec",
    "expand",
    "resolve_run_config",
    "validate",
    "prepare_runs",
    "run_dir_for",
    "is_finished",
    "run_worker",
    "run_local",
    "run_slurm",
    "collect",
    "summarize",
    "write_results",
    "metric_higher_is_better",
    "main",
]

_SPEC_KEYS = {"name", "base", "overrides", "axes", "variants", "seeds", "budget_minutes", "eval", "metrics", "labels",
              "lower_is_better", "slurm", "description"}
_EVAL_CLIP_KEYS = {"num_clips", "num_views", "height", "width", "num_tracks", "seed", "dynamic_fraction", "object_speed", "camera_motion"}
_EVAL_CALL_KEYS = {"max_targets", "chunk_size", "depth_stride"}
_SLURM_KEYS = {"nodes", "gpus_per_node", "timeout_min", "partition", "cpus_per_task", "mem_gb", "constraint", "account",
               "additional", "cluster", "name"}
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


# ----------------------------------------------------------------------------- spec
@dataclass(frozen=True)
class Variant:
    """One table row: a name (folder-safe), a display label and its overrides."""

    name: str
    label: str
    overrides: tuple[str, ...]


@dataclass(frozen=True)
class Run:
    """One (variant, seed) training + evaluation in its own folder."""

    variant: Variant
    seed: int
    dir: Path


@dataclass
class SweepSpec:
    """A parsed sweep spec (see the module docstring for the YAML layout)."""

    name: str
    base: str
    overrides: list[str]
    variants: list[Variant]
    seeds: list[int]
    budget_minutes: float | None
    eval: dict[str, Any]
    metrics: list[str]
    labels: dict[str, str] = field(default_factory=dict)
    lower_is_better: list[str] = field(default_factory=list)
    slurm: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None
    raw: DictConfig | None = None

    def eval_clip_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``synthetic_eval_clips``."""
        return {k: v for k, v in self.eval.items() if k in _EVAL_CLIP_KEYS}

    def eval_call_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``evaluate`` (besides model and clips)."""
        return {k: v for k, v in self.eval.items() if k in _EVAL_CALL_KEYS}


def _as_overrides(value: Any, where: str) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, (list, tuple, ListConfig)):
        raise ValueError(f"{where}: overrides must be a list of 'key=value' strings, got {type(value).__name__}")
    out = []
    for o in value:
        if not isinstance(o, str) or "=" not in o:
            raise ValueError(f"{where}: override {o!r} is not a 'key=value' string")
        out.append(o)
    return out


def _check_name(name: str, where: str) -> str:
    name = str(name)
    if not _NAME_RE.match(name):
        raise ValueError(f"{where}: name {name!r} must be folder-safe (letters, digits, _ . + -)")
    return name


def expand(axes: Mapping[str, Any] | None, variants: Sequence[Mapping[str, Any]] | None = None) -> list[Variant]:
    """The grid: product of ``axes`` (axis -> {label: overrides}) in order, then explicit ``variants``."""
    out: list[Variant] = []
    axes = dict(axes or {})
    if axes:
        levels = []
        for axis, choices in axes.items():
            if not isinstance(choices, (Mapping, DictConfig)) or len(choices) == 0:
                raise ValueError(f"axis '{axis}' must map at least one label to its overrides, got {choices!r}")
            levels.append([(_check_name(lab, f"axis '{axis}'"), _as_overrides(ov, f"axis '{axis}', label '{lab}'"))
                           for lab, ov in choices.items()])
        for combo in itertools.product(*levels):
            name = "-".join(lab for lab, _ in combo)
            out.append(Variant(name, " / ".join(lab for lab, _ in combo), tuple(o for _, ovs in combo for o in ovs)))
    for i, v in enumerate(variants or []):
        if not isinstance(v, (Mapping, DictConfig)) or "name" not in v:
            raise ValueError(f"variants[{i}] must be a mapping with a 'name' (and 'overrides', optional 'label'), got {v!r}")
        unknown = set(v.keys()) - {"name", "label", "overrides"}
        if unknown:
            raise KeyError(f"variants[{i}] ('{v['name']}'): unknown keys {sorted(unknown)}; allowed: label, name, overrides")
        name = _check_name(v["name"], f"variants[{i}]")
        out.append(Variant(name, str(v.get("label") or name), tuple(_as_overrides(v.get("overrides"), f"variant '{name}'"))))
    if not out:
        raise ValueError("the spec defines no variants: give 'axes' and/or 'variants'")
    names = [v.name for v in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"variant names must be unique, repeated: {dup}")
    return out


def load_spec(path_or_cfg: str | os.PathLike | Mapping[str, Any] | DictConfig, overrides: Iterable[str] = ()) -> SweepSpec:
    """Parse a spec file (or mapping); ``overrides`` are ``key=value`` edits of the spec (without ``sweep.``)."""
    path: Path | None = None
    if isinstance(path_or_cfg, (Mapping, DictConfig)):
        raw = OmegaConf.create(OmegaConf.to_container(path_or_cfg) if isinstance(path_or_cfg, DictConfig) else dict(path_or_cfg))
    else:
        path = Path(path_or_cfg)
        if not path.is_file():
            from uq4r.config import CONFIG_DIR

            shipped = CONFIG_DIR / "ablations" / (path.name if path.suffix == ".yaml" else f"{path.name}.yaml")
            if not shipped.is_file():
                avail = sorted(p.stem for p in (CONFIG_DIR / "ablations").glob("*.yaml"))
                raise FileNotFoundError(f"sweep spec '{path_or_cfg}' is neither a file nor a shipped spec {avail}")
            path = shipped
        path = path.resolve()
        raw = OmegaConf.load(path)
    if not isinstance(raw, DictConfig):
        raise ValueError("a sweep spec must be a mapping at the top level")
    for o in overrides:
        if "=" not in o:
            raise ValueError(f"spec override '{o}' is not of the form key=value")
        k = o.split("=", 1)[0]
        if k.split(".", 1)[0] not in _SPEC_KEYS:
            raise KeyError(f"unknown sweep spec key '{k}' in 'sweep.{o}'; spec keys: {sorted(_SPEC_KEYS)}")
        raw.merge_with_dotlist([o])
    unknown = set(raw.keys()) - _SPEC_KEYS
    if unknown:
        raise KeyError(f"unknown sweep spec keys {sorted(unknown)}; spec keys: {sorted(_SPEC_KEYS)}")
    if "base" not in raw:
        raise KeyError("sweep spec needs 'base' (a config name or path)")
    container = OmegaConf.to_container(raw, resolve=True)
    ev = dict(container.get("eval") or {})
    bad = set(ev) - _EVAL_CLIP_KEYS - _EVAL_CALL_KEYS
    if bad:
        raise KeyError(f"unknown eval keys {sorted(bad)}; allowed: {sorted(_EVAL_CLIP_KEYS | _EVAL_CALL_KEYS)}")
    slurm = dict(container.get("slurm") or {})
    bad = set(slurm) - _SLURM_KEYS
    if bad:
        raise KeyError(f"unknown slurm keys {sorted(bad)}; allowed: {sorted(_SLURM_KEYS)}")
    metrics = list(container.get("metrics") or [])
    if not metrics or not all(isinstance(m, str) for m in metrics):
        raise ValueError(f"'metrics' must be a non-empty list of metric names, got {metrics!r}")
    seeds = container.get("seeds")
    seeds = [seeds] if isinstance(seeds, int) else list(seeds or [])
    if not seeds or not all(isinstance(s, int) for s in seeds) or len(set(seeds)) != len(seeds):
        raise ValueError(f"'seeds' must be a non-empty list of distinct integers, got {seeds!r}")
    budget = container.get("budget_minutes")
    base = str(container["base"])
    labels = {str(k): str(v) for k, v in (container.get("labels") or {}).items()}
    # 'labels' names table rows too: an axis label stays folder-safe, its display text need not
    variants = [Variant(v.name, labels.get(v.name, v.label), v.overrides) for v in expand(container.get("axes"), container.get("variants"))]
    if path is not None and (path.parent / base).is_file():
        base = str((path.parent / base).resolve())
    return SweepSpec(
        name=_check_name(container.get("name") or (path.stem if path else "sweep"), "spec"),
        base=base,
        overrides=_as_overrides(container.get("overrides"), "spec"),
        variants=variants,
        seeds=[int(s) for s in seeds],
        budget_minutes=float(budget) if budget else None,
        eval=ev,
        metrics=metrics,
        labels=labels,
        lower_is_better=list(container.get("lower_is_better") or []),
        slurm=slurm,
        path=path,
        raw=raw,
    )


def resolve_run_config(spec: SweepSpec, variant: Variant, seed: int, cli_overrides: Sequence[str] = ()) -> DictConfig:
    """The run's config: base + spec overrides + variant overrides + CLI overrides + ``seed`` (later wins)."""
    from uq4r.config import load_config

    ovs = [*spec.overrides, *variant.overrides, *cli_overrides, f"seed={int(seed)}"]
    try:
        return load_config(spec.base, ovs)
    except (KeyError, ValueError, TypeError, FileNotFoundError) as err:
        raise _prefixed(err, f"variant '{variant.name}' (seed {seed})") from err


def _prefixed(err: Exception, where: str) -> Exception:
    # str(KeyError) is the repr of its message: take the message itself so quotes do not pile up
    msg = err.args[0] if isinstance(err, KeyError) and err.args else str(err)
    return type(err)(f"{where}: {msg}")


def validate(spec: SweepSpec, cli_overrides: Sequence[str] = ()) -> dict[tuple[str, int], DictConfig]:
    """Resolve every (variant, seed) config and build each variant's model (meta device) and datasets once.

    Returns {(variant name, seed): resolved config}; raises the first KeyError/TypeError/ValueError,
    prefixed with the variant's name, before anything trains.
    """
    import torch

    from uq4r.lit.datamodule import UQ4RDataModule
    from uq4r.lit.module import UQ4RModule

    cfgs: dict[tuple[str, int], DictConfig] = {}
    for v in spec.variants:
        for s in spec.seeds:
            cfgs[(v.name, s)] = resolve_run_config(spec, v, s, cli_overrides)
        cfg = cfgs[(v.name, spec.seeds[0])]
        try:
            for key in ("model", "data", "loss", "train"):
                if key not in cfg:
                    raise KeyError(f"config has no '{key}' section (sections: {list(cfg.keys())})")
            # meta device: the registries check names and kwargs without allocating (paper-scale) weights
            with torch.device("meta"):
                UQ4RModule(cfg)
            UQ4RDataModule(cfg, seed=int(cfg.seed)).setup("fit")
        except (KeyError, ValueError, TypeError) as err:
            raise _prefixed(err, f"variant '{v.name}'") from err
    return cfgs


# ----------------------------------------------------------------------------- run folders
def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _set_status(run_dir: Path, status: str, **extra: Any) -> None:
    old = _read_json(run_dir / "status.json") or {}
    old.update(extra, status=status, time=time.strftime("%Y-%m-%d %H:%M:%S"))
    _atomic_write(run_dir / "status.json", json.dumps(old, indent=2))


def run_dir_for(out_dir: Path, variant: Variant, seed: int) -> Path:
    """Folder of one run: ``out/runs/<variant>/seed_<seed>``."""
    return Path(out_dir) / "runs" / variant.name / f"seed_{int(seed)}"


def prepare_runs(spec: SweepSpec, out_dir: str | os.PathLike, cfgs: Mapping[tuple[str, int], DictConfig]) -> list[Run]:
    """Create run folders with ``run.json`` (config + eval + budget); refuses a folder holding another config."""
    from uq4r import safety

    out_dir = Path(out_dir)
    if out_dir.is_dir() and any(out_dir.iterdir()) and not safety.has_marker(out_dir) and not (out_dir / "spec.yaml").is_file():
        raise ValueError(f"--out {out_dir} is a non-empty folder that holds no sweep; choose another --out")
    out_dir.mkdir(parents=True, exist_ok=True)
    if not safety.has_marker(out_dir):
        safety.write_marker(out_dir, "sweep")
    if spec.raw is not None:
        _atomic_write(out_dir / "spec.yaml", OmegaConf.to_yaml(spec.raw))
    runs = []
    for v in spec.variants:
        for s in spec.seeds:
            d = run_dir_for(out_dir, v, s)
            d.mkdir(parents=True, exist_ok=True)
            cfg_yaml = OmegaConf.to_yaml(cfgs[(v.name, s)], resolve=True)
            job = {"variant": v.name, "label": v.label, "seed": int(s), "overrides": list(v.overrides),
                   "config_yaml": cfg_yaml, "budget_minutes": spec.budget_minutes,
                   "eval_clips": spec.eval_clip_kwargs(), "eval_call": spec.eval_call_kwargs()}
            old = _read_json(d / "run.json")
            if old is not None and old.get("config_yaml") != cfg_yaml:
                raise ValueError(
                    f"run folder {d} was made with a different config than the spec now gives for variant "
                    f"'{v.name}' seed {s}; use another --out (or delete that folder) instead of mixing experiments")
            if old is None or old != job:
                _atomic_write(d / "run.json", json.dumps(job, indent=2))
            runs.append(Run(v, int(s), d))
    return runs


def is_finished(run_dir: Path) -> bool:
    """A run is finished when it has written its metrics."""
    return (Path(run_dir) / "metrics.json").is_file()


def run_worker(run_dir: str | os.PathLike, progress: bool = False) -> dict[str, float]:
    """Train (resuming from ``checkpoints/last.ckpt`` if present) then evaluate one run folder -> metrics.

    On failure writes ``error.txt`` (traceback) and ``status.json`` = failed, then re-raises.
    Under DDP (several ranks) every rank trains; only rank 0 evaluates and writes.
    """
    run_dir = Path(run_dir)
    job = _read_json(run_dir / "run.json")
    if job is None:
        raise FileNotFoundError(f"{run_dir / 'run.json'} is missing or unreadable: not a sweep run folder")
    rank = int(os.environ.get("RANK", os.environ.get("SLURM_PROCID", "0")))
    try:
        import torch

        from uq4r.checkpoint import load_model, read_checkpoint
        from uq4r.eval.protocols import evaluate, synthetic_eval_clips
        from uq4r.lit.train import fit

        torch.set_float32_matmul_precision("high")
        cfg = OmegaConf.create(job["config_yaml"])
        ckpt = run_dir / "checkpoints" / "last.ckpt"
        resumed_from = int(read_checkpoint(ckpt)["global_step"]) if ckpt.is_file() else None
        if rank == 0:
            (run_dir / "error.txt").unlink(missing_ok=True)
            _set_status(run_dir, "running", resumed_from_step=resumed_from, pid=os.getpid())
        t0 = time.perf_counter()
        # resume=True also for a run that never checkpointed: it starts fresh in its own (uq4r-written) folder
        ckpt = fit(cfg, run_dir, resume=True, budget_minutes=job.get("budget_minutes"), progress=progress)
        train_s = time.perf_counter() - t0
        if rank != 0:
            return {}
        steps = int(read_checkpoint(ckpt)["global_step"])
        model = load_model(ckpt).eval()
        clips = synthetic_eval_clips(**job.get("eval_clips", {}))
        t1 = time.perf_counter()
        with torch.no_grad():
            metrics = evaluate(model, clips, **job.get("eval_call", {}))
        out = {"variant": job["variant"], "seed": job["seed"], "steps": steps, "max_steps": int(cfg.train.max_steps),
               "train_seconds_this_session": round(train_s, 1), "eval_seconds": round(time.perf_counter() - t1, 1),
               "resumed_from_step": resumed_from, "metrics": {k: float(v) for k, v in metrics.items()}}
        _atomic_write(run_dir / "metrics.json", json.dumps(out, indent=2))
        _set_status(run_dir, "done", steps=steps)
        return out["metrics"]
    except BaseException as err:  # KeyboardInterrupt too: the folder must say why it stopped
        if rank == 0:
            (run_dir / "error.txt").write_text(f"{type(err).__name__}: {err}\n\n{traceback.format_exc()}")
            _set_status(run_dir, "failed", error=f"{type(err).__name__}: {err}"[:500])
        raise


# ----------------------------------------------------------------------------- executors
def _worker_cmd(run_dir: Path) -> list[str]:
    return [sys.executable, "-m", "uq4r.sweep", "_worker", str(run_dir)]


def run_local(runs: Sequence[Run], max_parallel: int = 1, poll_s: float = 0.5, echo: bool = True) -> dict[Path, int]:
    """Run each pending run in its own subprocess, at most ``max_parallel`` at once -> {run dir: exit code}."""
    if max_parallel < 1:
        raise ValueError(f"--max-parallel must be >= 1, got {max_parallel}")
    pending = list(runs)
    active: list[tuple[Run, subprocess.Popen, Any]] = []
    codes: dict[Path, int] = {}
    env = dict(os.environ)
    if max_parallel > 1 and "OMP_NUM_THREADS" not in env:
        # parallel runs would otherwise each grab every core and thrash
        env["OMP_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // max_parallel))
    try:
        while pending or active:
            while pending and len(active) < max_parallel:
                r = pending.pop(0)
                log = open(r.dir / "log.txt", "a")
                log.write(f"\n==== uq4r sweep {time.strftime('%Y-%m-%d %H:%M:%S')} {' '.join(_worker_cmd(r.dir))}\n")
                log.flush()
                if echo:
                    print(f"uq4r sweep: start {r.variant.name} seed {r.seed} -> {r.dir}", flush=True)
                active.append((r, subprocess.Popen(_worker_cmd(r.dir), stdout=log, stderr=subprocess.STDOUT, env=env), log))
            time.sleep(poll_s)
            still = []
            for r, p, log in active:
                rc = p.poll()
                if rc is None:
                    still.append((r, p, log))
                    continue
                log.close()
                codes[r.dir] = rc
                if rc != 0 and not (r.dir / "error.txt").is_file():
                    # killed from outside (OOM, signal): the worker could not write its own error
                    (r.dir / "error.txt").write_text(f"worker exited with code {rc}; see log.txt\n\n{_tail(r.dir / 'log.txt')}")
                    _set_status(r.dir, "failed", error=f"exit code {rc}")
                if echo:
                    what = "done" if rc == 0 else f"FAILED (exit {rc}, see {r.dir / 'error.txt'})"
                    print(f"uq4r sweep: {what}: {r.variant.name} seed {r.seed}", flush=True)
            active = still
    finally:
        for r, p, log in active:  # the driver was interrupted: leave no orphan trainings behind
            p.terminate()
            p.wait()
            log.close()
    return codes


def _tail(path: Path, n: int = 40) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return ""


def _slurm_job(run_dir: str) -> int:
    """What one submitit job runs (picklable top-level function)."""
    run_worker(run_dir)
    return 0


def run_slurm(runs: Sequence[Run], out_dir: str | os.PathLike, slurm: Mapping[str, Any], wait: bool = True,
              cluster: str | None = None) -> dict[Path, int]:
    """Submit one submitit job per run (resources from the spec's ``slurm``); wait -> {run dir: 0 ok / 1 failed}.

    ``cluster`` is submitit's (None = auto-detect SLURM; "local" runs jobs as local processes,
    "debug" in-process) -- tests use "local". ``gpus_per_node`` tasks per node, one per GPU, so
    Lightning's SLURM environment sets up DDP inside each job.
    """
    try:
        import submitit
    except ImportError as err:
        raise SystemExit("--executor slurm needs submitit: pip install 'uq4r[slurm]'") from err
    s = dict(slurm)
    gpus = int(s.get("gpus_per_node", 1) or 0)
    executor = submitit.AutoExecutor(folder=str(Path(out_dir) / "submitit" / "%j"), cluster=cluster or s.get("cluster"))
    params: dict[str, Any] = {
        "nodes": int(s.get("nodes", 1)),
        "tasks_per_node": max(1, gpus),
        "gpus_per_node": gpus,
        "timeout_min": int(s.get("timeout_min", 60)),
        "cpus_per_task": int(s.get("cpus_per_task", 4)),
        "name": str(s.get("name", "uq4r-sweep")),
    }
    if s.get("mem_gb"):
        params["mem_gb"] = int(s["mem_gb"])
    if executor.cluster == "slurm":
        for k in ("partition", "constraint", "account"):
            if s.get(k):
                params[f"slurm_{k}"] = s[k]
        if s.get("additional"):
            params["slurm_additional_parameters"] = dict(s["additional"])
    else:  # the local/debug executors know neither GPUs per node nor several nodes
        params = {k: v for k, v in params.items() if k in ("timeout_min", "name", "cpus_per_task")}
        params["tasks_per_node"] = 1
    executor.update_parameters(**params)
    jobs = []
    for r in runs:
        job = executor.submit(_slurm_job, str(r.dir))
        _set_status(r.dir, "submitted", job_id=str(job.job_id))
        print(f"uq4r sweep: submitted {r.variant.name} seed {r.seed} as job {job.job_id}", flush=True)
        jobs.append((r, job))
    codes: dict[Path, int] = {}
    if not wait:
        return codes
    for r, job in jobs:
        try:
            job.result()
            codes[r.dir] = 0
        except Exception as err:  # noqa: BLE001 - recorded in the run folder, the sweep goes on
            codes[r.dir] = 1
            if not (r.dir / "error.txt").is_file():
                (r.dir / "error.txt").write_text(f"submitit job {job.job_id} failed: {err}\n")
                _set_status(r.dir, "failed", error=str(err)[:500])
    return codes


def _slurm_overrides(slurm: Mapping[str, Any]) -> list[str]:
    """Lightning DDP across the job's GPUs/nodes when a job has more than one."""
    nodes, gpus = int(slurm.get("nodes", 1)), int(slurm.get("gpus_per_node", 1) or 0)
    if nodes * max(gpus, 1) <= 1:
        return []
    return [f"train.devices={max(gpus, 1)}", f"train.num_nodes={nodes}", "train.strategy=ddp", "train.accelerator=gpu"]


# ----------------------------------------------------------------------------- results
_LOWER = ("epe", "abs_rel", "ate", "rpe", "err", "loss", "seconds", "time", "_px")
_HIGHER = ("apd", "tau", "auc", "delta", "acc", "pearson", "cos")


def metric_higher_is_better(name: str, lower_is_better: Sequence[str] = ()) -> bool:
    """Direction of a metric from its name (``*epe*``, ``*abs_rel*``, ``ate``, ``rpe*`` are lower-better)."""
    if name in lower_is_better:
        return False
    low = name.lower()
    if any(k in low for k in _HIGHER):
        return True
    return not any(k in low for k in _LOWER)


def collect(out_dir: str | os.PathLike, spec: SweepSpec | None = None) -> list[dict[str, Any]]:
    """One record per run folder under ``out/runs``: variant, label, seed, status, steps, metrics, error."""
    out_dir = Path(out_dir)
    rows = []
    for job_path in sorted((out_dir / "runs").glob("*/seed_*/run.json")):
        d = job_path.parent
        job = _read_json(job_path) or {}
        m = _read_json(d / "metrics.json")
        st = _read_json(d / "status.json") or {}
        status = "done" if m is not None else st.get("status", "pending")
        err = None
        if status == "failed":
            err = st.get("error") or _tail(d / "error.txt", 1)
        rows.append({"variant": job.get("variant", d.parent.name), "label": job.get("label", d.parent.name),
                     "seed": job.get("seed"), "dir": str(d), "status": status,
                     "steps": (m or {}).get("steps"), "metrics": (m or {}).get("metrics", {}), "error": err})
    if spec is not None:  # rows in spec order; folders of variants no longer in the spec are left out
        order = {v.name: i for i, v in enumerate(spec.variants)}
        labels = {v.name: v.label for v in spec.variants}
        seeds = set(spec.seeds)
        rows = [dict(r, label=labels[r["variant"]]) for r in rows if r["variant"] in order and r["seed"] in seeds]
        rows.sort(key=lambda r: (order[r["variant"]], spec.seeds.index(r["seed"])))
    return rows


def _mean_std(vals: Sequence[float]) -> tuple[float, float, int]:
    vals = [v for v in vals if v is not None and math.isfinite(v)]
    if not vals:
        return math.nan, math.nan, 0
    mu = sum(vals) / len(vals)
    sd = math.sqrt(sum((v - mu) ** 2 for v in vals) / (len(vals) - 1)) if len(vals) > 1 else 0.0
    return mu, sd, len(vals)


def _fmt(mu: float, sd: float, n: int) -> str:
    if n == 0:
        return "–"
    digits = 4 if abs(mu) < 1 else 2
    return f"{mu:.{digits}f} ± {sd:.{digits}f}" if n > 1 else f"{mu:.{digits}f}"


def summarize(rows: Sequence[Mapping[str, Any]], metrics: Sequence[str]) -> list[dict[str, Any]]:
    """Per variant (first-seen order): label, finished/total runs, steps, {metric: (mean, std, n)}, errors."""
    by: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        by.setdefault(r["variant"], []).append(r)
    out = []
    for name, rs in by.items():
        done = [r for r in rs if r["status"] == "done"]
        out.append({
            "variant": name, "label": rs[0]["label"], "done": len(done), "total": len(rs),
            "seeds": [r["seed"] for r in done],
            "steps": sorted({r["steps"] for r in done if r["steps"] is not None}),
            "stats": {m: _mean_std([r["metrics"].get(m, math.nan) for r in done]) for m in metrics},
            "errors": [f"seed {r['seed']}: {r['error']}" for r in rs if r["status"] == "failed"],
        })
    return out


def write_results(out_dir: str | os.PathLike, spec: SweepSpec, title: str | None = None) -> str:
    """Write results.md / results.csv / runs.csv / results.png from the run folders; returns the markdown."""
    out_dir = Path(out_dir)
    rows = collect(out_dir, spec)
    summ = summarize(rows, spec.metrics)
    hdr = [spec.labels.get(m, m) + (" ↑" if metric_higher_is_better(m, spec.lower_is_better) else " ↓") for m in spec.metrics]
    best: dict[str, float] = {}
    for m in spec.metrics:
        vals = [s["stats"][m][0] for s in summ if s["stats"][m][2] > 0 and math.isfinite(s["stats"][m][0])]
        if vals:
            best[m] = max(vals) if metric_higher_is_better(m, spec.lower_is_better) else min(vals)
    lines = [f"# {title or spec.name}", "",
             f"base `{Path(spec.base).name}`, seeds {spec.seeds}, mean ± std over finished seeds (sample std); best per column in bold.",
             "", "| Variant | " + " | ".join(hdr) + " | runs | steps |",
             "|---|" + "---|" * len(hdr) + "---|---|"]
    for s in summ:
        cells = []
        for m in spec.metrics:
            mu, sd, n = s["stats"][m]
            c = _fmt(mu, sd, n)
            cells.append(f"**{c}**" if n and m in best and mu == best[m] and len(summ) > 1 else c)
        steps = "/".join(str(x) for x in s["steps"]) or "–"
        lines.append(f"| {s['label']} | " + " | ".join(cells) + f" | {s['done']}/{s['total']} | {steps} |")
    errs = [(s["label"], e) for s in summ for e in s["errors"]]
    if errs:
        lines += ["", "Failed runs:", ""] + [f"- {lab}, {e}" for lab, e in errs]
    md = "\n".join(lines) + "\n"
    _atomic_write(out_dir / "results.md", md)
    with open(out_dir / "results.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["variant", "label", "runs_done", "runs_total"] + [f"{m}_{k}" for m in spec.metrics for k in ("mean", "std", "n")])
        for s in summ:
            w.writerow([s["variant"], s["label"], s["done"], s["total"]] + [x for m in spec.metrics for x in s["stats"][m]])
    all_metrics = sorted({k for r in rows for k in r["metrics"]})
    with open(out_dir / "runs.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["variant", "seed", "status", "steps", "dir", "error"] + all_metrics)
        for r in rows:
            w.writerow([r["variant"], r["seed"], r["status"], r["steps"], r["dir"], r["error"] or ""]
                       + [r["metrics"].get(k, "") for k in all_metrics])
    _bar_chart(summ, spec, out_dir / "results.png", title or spec.name)
    return md


def _bar_chart(summ: Sequence[Mapping[str, Any]], spec: SweepSpec, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(spec.metrics)
    fig, axes = plt.subplots(1, n, figsize=(max(3.2, 1.1 * len(summ) + 1.5) * n, 3.6), squeeze=False)
    labels = [s["label"] for s in summ]
    for ax, m in zip(axes[0], spec.metrics):
        mus = [s["stats"][m][0] if s["stats"][m][2] else 0.0 for s in summ]
        sds = [s["stats"][m][1] if s["stats"][m][2] else 0.0 for s in summ]
        ax.bar(range(len(summ)), mus, yerr=sds, capsize=4, color=[f"C{i}" for i in range(len(summ))])
        ax.set_xticks(range(len(summ)), labels, rotation=25, ha="right", fontsize=8)
        ax.set_title(spec.labels.get(m, m) + (" ↑" if metric_higher_is_better(m, spec.lower_is_better) else " ↓"), fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


# ----------------------------------------------------------------------------- CLI
def _print_grid(spec: SweepSpec, cfgs: Mapping[tuple[str, int], DictConfig], cli: Sequence[str], out_dir: Path) -> None:
    print(f"sweep '{spec.name}': base {spec.base}; {len(spec.variants)} variants x {len(spec.seeds)} seeds = "
          f"{len(spec.variants) * len(spec.seeds)} runs; budget {spec.budget_minutes or 'none'} min per run; out {out_dir}")
    if spec.overrides or cli:
        print(f"  every variant: {' '.join([*spec.overrides, *cli])}")
    for v in spec.variants:
        cfg = cfgs[(v.name, spec.seeds[0])]
        print(f"  {v.name:<24} [{v.label}] {' '.join(v.overrides) or '(base)'}  "
              f"(max_steps {cfg.train.max_steps}, seeds {spec.seeds})")
    print(f"  metrics: {', '.join(spec.metrics)}; eval {spec.eval}")


def _raise_on_sigterm(signum: int, frame: Any) -> None:
    raise SystemExit(128 + signum)


def main(argv: list[str] | None = None) -> int:
    """``uq4r sweep SPEC [key=value ...] [--out DIR] [--budget-minutes M] [--executor local|slurm] [--max-parallel N] [--dry-run]``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["_worker"]:  # internal: one run in a subprocess
        try:
            run_worker(argv[1])
        except Exception:  # noqa: BLE001 - already recorded in the run folder
            traceback.print_exc()
            return 1
        return 0
    p = argparse.ArgumentParser(prog="uq4r sweep", description="Run an ablation grid (train + evaluate each variant) and collect a results table.")
    p.add_argument("spec", help="sweep spec YAML (or a shipped name: flow_param, supervised_tasks, pyramid_blocks)")
    p.add_argument("overrides", nargs="*", help="key=value overrides for every variant; sweep.<key>=value edits the spec")
    p.add_argument("--out", default=None, help="sweep folder (default runs/sweeps/<name>)")
    p.add_argument("--budget-minutes", type=float, default=None, help="cap on each run's training minutes (overrides the spec)")
    p.add_argument("--executor", choices=("local", "slurm"), default="local")
    p.add_argument("--max-parallel", type=int, default=1, help="local executor: runs at once (default 1: trainings use every core)")
    p.add_argument("--dry-run", action="store_true", help="print and validate the grid; run nothing")
    p.add_argument("--collect", action="store_true", help="only (re)write results from the run folders")
    p.add_argument("--no-wait", action="store_true", help="slurm: submit and return (collect later with --collect)")
    p.add_argument("--submitit-cluster", default=None, help="submitit cluster (default: auto/slurm; 'local' for tests)")
    a = p.parse_intermixed_args(argv)  # overrides may come after options
    spec_ovs = [o[len("sweep."):] for o in a.overrides if o.startswith("sweep.")]
    cli = [o for o in a.overrides if not o.startswith("sweep.")]
    spec = load_spec(a.spec, spec_ovs)
    if a.budget_minutes is not None:
        spec.budget_minutes = a.budget_minutes if a.budget_minutes > 0 else None
    out_dir = Path(a.out or Path("runs") / "sweeps" / spec.name)
    if a.collect:
        print(write_results(out_dir, spec))
        return 0
    if a.executor == "slurm":
        cli = _slurm_overrides(spec.slurm) + cli
    try:
        cfgs = validate(spec, cli)
    except (KeyError, ValueError, TypeError, FileNotFoundError) as err:
        print(f"uq4r sweep: invalid sweep, nothing was run: {err}", file=sys.stderr)
        return 2
    _print_grid(spec, cfgs, cli, out_dir)
    if a.dry_run:
        print("uq4r sweep: dry run, all variants validated; nothing run")
        return 0
    import contextlib

    from uq4r import safety

    with contextlib.ExitStack() as stack:
        try:
            safety.check_not_input(out_dir, [Path(a.spec) if Path(a.spec).is_file() else None])
            # one driver per sweep folder: a second one would run the same trainings into the same folders
            stack.enter_context(safety.output_lock(out_dir))
            runs = prepare_runs(spec, out_dir, cfgs)
        except ValueError as err:
            print(f"uq4r sweep: {err}", file=sys.stderr)
            return 2
        return _run_and_collect(a, spec, runs, out_dir)


def _run_and_collect(a: argparse.Namespace, spec: SweepSpec, runs: list[Run], out_dir: Path) -> int:
    """Run the unfinished runs of a prepared sweep, then write the results table -> exit code."""
    todo = [r for r in runs if not is_finished(r.dir)]
    skipped = len(runs) - len(todo)
    if skipped:
        print(f"uq4r sweep: {skipped} finished run(s) skipped; {len(todo)} to run", flush=True)
    t0 = time.perf_counter()
    if a.executor == "local":
        # a `kill` of the driver must not orphan its trainings: SIGTERM unwinds run_local's cleanup
        signal.signal(signal.SIGTERM, _raise_on_sigterm)
        codes = run_local(todo, a.max_parallel)
    else:
        codes = run_slurm(todo, out_dir, spec.slurm, wait=not a.no_wait, cluster=a.submitit_cluster)
        if a.no_wait:
            print(f"uq4r sweep: submitted {len(todo)} job(s); collect with: uq4r sweep {a.spec} --collect --out {out_dir}")
            return 0
    md = write_results(out_dir, spec)
    print(md)
    failed = sum(1 for c in codes.values() if c != 0)
    print(f"uq4r sweep: {len(todo) - failed}/{len(todo)} run(s) finished in {(time.perf_counter() - t0) / 60:.1f} min; "
          f"results in {out_dir / 'results.md'}, results.csv, results.png")
    return 1 if failed else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
