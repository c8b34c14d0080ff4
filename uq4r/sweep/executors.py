"""Executors: each run in a local subprocess (``python -m uq4r.sweep _worker``) or a submitit/SLURM job."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from uq4r.sweep.spec import Run
from uq4r.sweep.state import set_status, tail
from uq4r.sweep.worker import run_worker

__all__ = ["run_local", "run_slurm", "slurm_overrides"]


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
                active.append(
                    (r, subprocess.Popen(_worker_cmd(r.dir), stdout=log, stderr=subprocess.STDOUT, env=env), log)
                )
            time.sleep(poll_s)
            still = []
            for _r, p, log in active:
                rc = p.poll()
                if rc is None:
                    still.append((r, p, log))
                    continue
                log.close()
                codes[r.dir] = rc
                if rc != 0 and not (r.dir / "error.txt").is_file():
                    # killed from outside (OOM, signal): the worker could not write its own error
                    (r.dir / "error.txt").write_text(
                        f"worker exited with code {rc}; see log.txt\n\n{tail(r.dir / 'log.txt')}"
                    )
                    set_status(r.dir, "failed", error=f"exit code {rc}")
                if echo:
                    what = "done" if rc == 0 else f"FAILED (exit {rc}, see {r.dir / 'error.txt'})"
                    print(f"uq4r sweep: {what}: {r.variant.name} seed {r.seed}", flush=True)
            active = still
    finally:
        for _r, p, log in active:  # the driver was interrupted: leave no orphan trainings behind
            p.terminate()
            p.wait()
            log.close()
    return codes


def _slurm_job(run_dir: str) -> int:
    """What one submitit job runs (picklable top-level function)."""
    run_worker(run_dir)
    return 0


def run_slurm(
    runs: Sequence[Run],
    out_dir: str | os.PathLike,
    slurm: Mapping[str, Any],
    wait: bool = True,
    cluster: str | None = None,
) -> dict[Path, int]:
    """Submit one submitit job per run (resources from the spec's ``slurm``); wait -> {run dir: 0 ok / 1 failed}.

    ``cluster`` is submitit's (None = auto-detect SLURM; "local" runs jobs as local processes,
    "debug" in-process) -- tests use "local". ``gpus_per_node`` tasks per node, one per GPU, so
    Lightning's SLURM environment sets up DDP inside each job.
    """
    try:  # submitit is optional (uq4r[slurm])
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
        set_status(r.dir, "submitted", job_id=str(job.job_id))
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
                set_status(r.dir, "failed", error=str(err)[:500])
    return codes


def slurm_overrides(slurm: Mapping[str, Any]) -> list[str]:
    """Lightning DDP across the job's GPUs/nodes when a job has more than one."""
    nodes, gpus = int(slurm.get("nodes", 1)), int(slurm.get("gpus_per_node", 1) or 0)
    if nodes * max(gpus, 1) <= 1:
        return []
    return [f"train.devices={max(gpus, 1)}", f"train.num_nodes={nodes}", "train.strategy=ddp", "train.accelerator=gpu"]
