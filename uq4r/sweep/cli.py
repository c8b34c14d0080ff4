"""``uq4r sweep`` / ``python -m uq4r.sweep``: parse, validate, prepare the folders, run, write the table."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time
import traceback
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from omegaconf import DictConfig

from uq4r.io import safety
from uq4r.io.provenance import config_hash, git_info
from uq4r.sweep.executors import run_local, run_slurm, slurm_overrides
from uq4r.sweep.spec import Run, SweepSpec, load_spec, validate
from uq4r.sweep.state import (
    atomic_write,
    clear_finished,
    finished_match,
    is_finished,
    prepare_runs,
    read_job,
    read_json,
)
from uq4r.sweep.table import write_results
from uq4r.sweep.worker import run_worker

__all__ = ["main"]


def _print_grid(spec: SweepSpec, cfgs: Mapping[tuple[str, int], DictConfig], cli: Sequence[str], out_dir: Path) -> None:
    steps = cfgs[(spec.variants[0].name, spec.seeds[0])].train.max_steps
    print(
        f"sweep '{spec.name}': base {spec.base}; {len(spec.variants)} variants x {len(spec.seeds)} seeds = "
        f"{len(spec.variants) * len(spec.seeds)} runs; {steps} steps each (equal compute), wall-clock cap "
        f"{spec.budget_minutes or 'none'} min per run; reference {spec.reference}; out {out_dir}"
    )
    if spec.overrides or cli:
        print(f"  every variant: {' '.join([*spec.overrides, *cli])}")
    for v in spec.variants:
        cfg = cfgs[(v.name, spec.seeds[0])]
        print(
            f"  {v.name:<24} [{v.label}] {' '.join(v.overrides) or '(base)'}  "
            f"(max_steps {cfg.train.max_steps}, seeds {spec.seeds})"
        )
    print(f"  metrics: {', '.join(spec.metrics)}; eval {spec.eval}")


def _build_parser() -> argparse.ArgumentParser:
    """The ``uq4r sweep`` argument parser."""
    p = argparse.ArgumentParser(
        prog="uq4r sweep",
        description="Run an ablation grid (train + evaluate each variant) and collect a results table.",
    )
    p.add_argument("spec", help="sweep spec YAML (or a shipped name: flow_param, supervised_tasks, pyramid_blocks)")
    p.add_argument(
        "overrides", nargs="*", help="key=value overrides for every variant; sweep.<key>=value edits the spec"
    )
    p.add_argument("--out", default=None, help="sweep folder (default runs/sweeps/<name>)")
    p.add_argument("--steps", type=int, default=None, help="optimizer steps of every variant (overrides the spec)")
    p.add_argument(
        "--budget-minutes",
        type=float,
        default=None,
        help="size the step count to M minutes of the reference variant (measured once, kept in steps.json); "
        "every variant then trains that many steps; the cap becomes 2 M unless --cap-minutes",
    )
    p.add_argument(
        "--cap-minutes",
        type=float,
        default=None,
        help="wall-clock cap per run (0: none); a run it stops early is marked truncated (default: the spec's)",
    )
    p.add_argument("--stats", choices=("t", "bootstrap"), default=None, help="interval of the paired differences")
    p.add_argument(
        "--keep-finished",
        action="store_true",
        help="skip every finished run, even one made by another commit (default: those are trained again)",
    )
    p.add_argument("--executor", choices=("local", "slurm"), default="local")
    p.add_argument(
        "--max-parallel", type=int, default=1, help="local executor: runs at once (default 1: trainings use every core)"
    )
    p.add_argument("--dry-run", action="store_true", help="print and validate the grid; run nothing")
    p.add_argument("--collect", action="store_true", help="only (re)write results from the run folders")
    p.add_argument("--no-wait", action="store_true", help="slurm: submit and return (collect later with --collect)")
    p.add_argument("--submitit-cluster", default=None, help="submitit cluster (default: auto/slurm; 'local' for tests)")
    return p


def _run_worker_command(run_dir: str) -> int:
    """``_worker RUN_DIR`` (internal: one run in a subprocess) -> exit code; the error is already in the run folder."""
    try:
        run_worker(run_dir)
    except Exception:  # noqa: BLE001 - already recorded in the run folder
        traceback.print_exc()
        return 1
    return 0


def _apply_flags(a: argparse.Namespace, spec: SweepSpec) -> str | None:
    """Apply ``--steps``, ``--cap-minutes`` / ``--budget-minutes`` and ``--stats`` to ``spec`` -> the error, or None."""
    if a.steps is not None:
        if a.steps < 1:
            return f"--steps must be >= 1, got {a.steps}"
        spec.steps = a.steps
    if a.budget_minutes is not None and a.budget_minutes <= 0:
        return f"--budget-minutes must be > 0, got {a.budget_minutes:g}"
    if a.cap_minutes is not None:
        spec.budget_minutes = a.cap_minutes if a.cap_minutes > 0 else None
    elif a.budget_minutes is not None:
        spec.budget_minutes = 2.0 * a.budget_minutes
    if a.stats is not None:
        spec.stats = a.stats
    return None


def _validate_grid(
    a: argparse.Namespace, spec: SweepSpec, cli: list[str], out_dir: Path
) -> tuple[dict[tuple[str, int], DictConfig], list[str]]:
    """Every run's config, with the measured step count when ``--budget-minutes`` sizes it -> (configs, overrides)."""
    cfgs = validate(spec, cli)
    if a.budget_minutes is not None and a.steps is None:
        cli = cli + _measured_steps(spec, cfgs, cli, out_dir, a.budget_minutes, a.max_parallel, a.dry_run)
        cfgs = validate(spec, cli)
    return cfgs, cli


def _claim_folder(
    stack: contextlib.ExitStack,
    a: argparse.Namespace,
    spec: SweepSpec,
    cfgs: Mapping[tuple[str, int], DictConfig],
    out_dir: Path,
) -> list[Run]:
    """Lock the sweep folder for this driver (held by ``stack``) and prepare its run folders -> the runs."""
    safety.check_not_input(out_dir, [Path(a.spec) if Path(a.spec).is_file() else None])
    # one driver per sweep folder: a second one would run the same trainings into the same folders
    stack.enter_context(safety.output_lock(out_dir))
    runs = prepare_runs(spec, out_dir, cfgs)
    if out_dir in _PENDING_STEPS_JSON:
        atomic_write(out_dir / "steps.json", _PENDING_STEPS_JSON.pop(out_dir))
    return runs


def main(argv: list[str] | None = None) -> int:
    """``uq4r sweep SPEC [key=value ...] [--out DIR] [--budget-minutes M] [--executor local|slurm] [--max-parallel N] [--dry-run]``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["_worker"]:
        return _run_worker_command(argv[1])
    a = _build_parser().parse_intermixed_args(argv)  # overrides may come after options
    spec_ovs = [o[len("sweep.") :] for o in a.overrides if o.startswith("sweep.")]
    cli = [o for o in a.overrides if not o.startswith("sweep.")]
    spec = load_spec(a.spec, spec_ovs)
    problem = _apply_flags(a, spec)
    if problem is not None:
        print(f"uq4r sweep: {problem}", file=sys.stderr)
        return 2
    out_dir = Path(a.out or Path("runs") / "sweeps" / spec.name)
    if a.collect:
        print(write_results(out_dir, spec))
        return 0
    if a.executor == "slurm":
        cli = slurm_overrides(spec.slurm) + cli
    try:
        cfgs, cli = _validate_grid(a, spec, cli, out_dir)
    except (KeyError, ValueError, TypeError, FileNotFoundError) as err:
        print(f"uq4r sweep: invalid sweep, nothing was run: {err}", file=sys.stderr)
        return 2
    _print_grid(spec, cfgs, cli, out_dir)
    if a.dry_run:
        print("uq4r sweep: dry run, all variants validated; nothing run")
        return 0
    with contextlib.ExitStack() as stack:
        try:
            runs = _claim_folder(stack, a, spec, cfgs, out_dir)
        except ValueError as err:
            print(f"uq4r sweep: {err}", file=sys.stderr)
            return 2
        return _run_and_collect(a, spec, runs, out_dir)


_PENDING_STEPS_JSON: dict[Path, str] = {}


def _measured_steps(
    spec: SweepSpec,
    cfgs: Mapping[tuple[str, int], DictConfig],
    cli: Sequence[str],
    out_dir: Path,
    budget_minutes: float,
    max_parallel: int,
    dry_run: bool,
) -> list[str]:
    """Overrides giving every variant the steps the reference variant makes in ``budget_minutes`` (``steps.json``).

    Measured once per sweep folder: a few real optimizer steps of the reference's first seed (as
    ``uq4r quickstart`` probes), then ``floor(budget / seconds per step)``. A rerun with the same
    budget and reference config reads the stored count, so every run of the folder trains as many steps.
    """
    ref_cfg = cfgs[(spec.reference, spec.seeds[0])]
    key = {"budget_minutes": budget_minutes, "reference": spec.reference, "config_hash": config_hash(ref_cfg)}
    stored = read_json(out_dir / "steps.json")
    if stored is not None and all(stored.get(k) == v for k, v in key.items()):
        steps, per_step = int(stored["steps"]), float(stored["seconds_per_step"])
        how = f"stored in {out_dir / 'steps.json'}"
    else:
        # imported only to probe: Lightning (uq4r.lit) adds seconds to every `uq4r sweep` / `uq4r compare` start
        from uq4r.apps.quickstart import probe_step_seconds

        threads = torch.get_num_threads()
        if max_parallel > 1 and "OMP_NUM_THREADS" not in os.environ:  # as each parallel run will have
            torch.set_num_threads(max(1, (os.cpu_count() or 1) // max_parallel))
        try:
            per_step = probe_step_seconds(ref_cfg)
        finally:
            torch.set_num_threads(threads)
        steps = max(1, math.floor(budget_minutes * 60.0 / per_step))
        how = f"probed on {spec.reference} seed {spec.seeds[0]}"
        if not dry_run:  # written once the folder is a sweep folder (prepare_runs refuses foreign files)
            _PENDING_STEPS_JSON[out_dir] = json.dumps(
                {**key, "steps": steps, "seconds_per_step": per_step, "time": time.strftime("%F %T")}
            )
    warmup = min(int(ref_cfg.train.warmup_steps), max(1, steps // 10))
    print(
        f"uq4r sweep: {budget_minutes:g} min of {spec.reference} at {per_step:.2f} s/step ({how}) -> "
        f"{steps} steps for every variant (warm-up {warmup}); cap {spec.budget_minutes or 'none'} min per run",
        flush=True,
    )
    return [f"train.max_steps={steps}", f"train.warmup_steps={warmup}"]


def _split_finished(runs: Sequence[Run], keep_finished: bool) -> tuple[list[Run], list[str]]:
    """(runs to train, one line per run skipped or set aside): finished = same config hash and commit."""
    commit = git_info().get("commit")
    todo, notes = [], []
    for r in runs:
        if not is_finished(r.dir):
            todo.append(r)
            continue
        job = read_job(r.dir) or {}
        ok, why = finished_match(r.dir, commit, str(job.get("config_hash")))
        if ok or keep_finished:
            notes.append(f"skip {r.variant.name} seed {r.seed}: {why}" + ("" if ok else " (--keep-finished)"))
            continue
        kept = clear_finished(r.dir)
        notes.append(f"rerun {r.variant.name} seed {r.seed}: {why}; earlier metrics kept as {kept}")
        todo.append(r)
    return todo, notes


def _seed_major(runs: Sequence[Run], spec: SweepSpec) -> list[Run]:
    """Runs ordered seed by seed, the reference first in each: a sweep stopped early still has matched seeds."""
    order = {v.name: i for i, v in enumerate(spec.variants)}
    seeds = {s: i for i, s in enumerate(spec.seeds)}
    return sorted(
        runs, key=lambda r: (seeds.get(r.seed, len(seeds)), r.variant.name != spec.reference, order[r.variant.name])
    )


def _run_and_collect(a: argparse.Namespace, spec: SweepSpec, runs: list[Run], out_dir: Path) -> int:
    """Run the unfinished runs of a prepared sweep, then write the results table -> exit code."""
    todo, notes = _split_finished(runs, bool(getattr(a, "keep_finished", False)))
    todo = _seed_major(todo, spec)
    for line in notes:
        print(f"uq4r sweep: {line}", flush=True)
    skipped = len(runs) - len(todo)
    if skipped:
        print(f"uq4r sweep: {skipped} finished run(s) skipped; {len(todo)} to run", flush=True)
    t0 = time.perf_counter()
    if a.executor == "local":
        # a `kill` of the driver must not orphan its trainings: SIGTERM unwinds run_local's cleanup
        with safety.sigterm_as_exit():
            codes = run_local(todo, a.max_parallel)
    else:
        codes = run_slurm(todo, out_dir, spec.slurm, wait=not a.no_wait, cluster=a.submitit_cluster)
        if a.no_wait:
            print(
                f"uq4r sweep: submitted {len(todo)} job(s); collect with: uq4r sweep {a.spec} --collect --out {out_dir}"
            )
            return 0
    md = write_results(out_dir, spec)
    print(md)
    failed = sum(1 for c in codes.values() if c != 0)
    print(
        f"uq4r sweep: {len(todo) - failed}/{len(todo)} run(s) finished in {(time.perf_counter() - t0) / 60:.1f} min; "
        f"results in {out_dir / 'results.md'}, results.csv, results.png"
    )
    return 1 if failed else 0
