"""``uq4r sweep`` / ``python -m uq4r.sweep``: parse, validate, prepare the folders, run, write the table."""

from __future__ import annotations

import argparse
import signal
import sys
import time
import traceback
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from uq4r.sweep.executors import run_local, run_slurm, slurm_overrides
from uq4r.sweep.spec import Run, SweepSpec, load_spec, validate
from uq4r.sweep.state import is_finished, prepare_runs
from uq4r.sweep.table import write_results
from uq4r.sweep.worker import run_worker

__all__ = ["main"]


def _print_grid(spec: SweepSpec, cfgs: Mapping[tuple[str, int], DictConfig], cli: Sequence[str], out_dir: Path) -> None:
    print(
        f"sweep '{spec.name}': base {spec.base}; {len(spec.variants)} variants x {len(spec.seeds)} seeds = "
        f"{len(spec.variants) * len(spec.seeds)} runs; budget {spec.budget_minutes or 'none'} min per run; out {out_dir}"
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
    p = argparse.ArgumentParser(
        prog="uq4r sweep",
        description="Run an ablation grid (train + evaluate each variant) and collect a results table.",
    )
    p.add_argument("spec", help="sweep spec YAML (or a shipped name: flow_param, supervised_tasks, pyramid_blocks)")
    p.add_argument(
        "overrides", nargs="*", help="key=value overrides for every variant; sweep.<key>=value edits the spec"
    )
    p.add_argument("--out", default=None, help="sweep folder (default runs/sweeps/<name>)")
    p.add_argument(
        "--budget-minutes", type=float, default=None, help="cap on each run's training minutes (overrides the spec)"
    )
    p.add_argument("--executor", choices=("local", "slurm"), default="local")
    p.add_argument(
        "--max-parallel", type=int, default=1, help="local executor: runs at once (default 1: trainings use every core)"
    )
    p.add_argument("--dry-run", action="store_true", help="print and validate the grid; run nothing")
    p.add_argument("--collect", action="store_true", help="only (re)write results from the run folders")
    p.add_argument("--no-wait", action="store_true", help="slurm: submit and return (collect later with --collect)")
    p.add_argument("--submitit-cluster", default=None, help="submitit cluster (default: auto/slurm; 'local' for tests)")
    a = p.parse_intermixed_args(argv)  # overrides may come after options
    spec_ovs = [o[len("sweep.") :] for o in a.overrides if o.startswith("sweep.")]
    cli = [o for o in a.overrides if not o.startswith("sweep.")]
    spec = load_spec(a.spec, spec_ovs)
    if a.budget_minutes is not None:
        spec.budget_minutes = a.budget_minutes if a.budget_minutes > 0 else None
    out_dir = Path(a.out or Path("runs") / "sweeps" / spec.name)
    if a.collect:
        print(write_results(out_dir, spec))
        return 0
    if a.executor == "slurm":
        cli = slurm_overrides(spec.slurm) + cli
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
