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
    lower_is_better: []               # directions of metrics uq4r.eval.directions does not list
    higher_is_better: []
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

# one module per concern; every name below keeps importing from ``uq4r.sweep``
from uq4r.sweep.cli import main
from uq4r.sweep.executors import run_local, run_slurm
from uq4r.sweep.spec import (
    Run,
    SweepSpec,
    Variant,
    expand,
    load_spec,
    metric_higher_is_better,
    resolve_run_config,
    validate,
)
from uq4r.sweep.state import is_finished, prepare_runs, run_dir_for
from uq4r.sweep.table import collect, summarize, write_results
from uq4r.sweep.worker import run_worker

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
