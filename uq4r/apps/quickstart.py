"""``uq4r quickstart``: train the tiny model on the synthetic generator, evaluate, draw pictures.

The README's main job. It trains ``uq4r_tiny`` (with the tiny-scale loss balance, see
``uq4r/configs/quickstart.yaml``) for a bounded wall-clock budget, evaluates on held-out
synthetic clips (seeds never used in training) next to two reference rows -- the untrained
model and the zero-motion predictor -- and writes ``metrics.json``, ``results.md`` and
pictures into the run folder.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import torch

from uq4r.config import load_config
from uq4r.eval.diagnostics import DIAGNOSTIC_KEYS

__all__ = ["probe_step_seconds", "training_minutes", "run_quickstart", "main", "METRIC_KEYS"]

METRIC_KEYS = (
    "dyn_point_apd",
    "dyn_point_epe",
    "flow_tau",
    "flow_epe",
    "flow_epe_unaligned",
    "flow_tau_t1",
    "flow_epe_t1",
    "depth_abs_rel",
    *DIAGNOSTIC_KEYS,
)


CAMERA_ROWS = ("static_camera", "constant_velocity", "pose_from_gt")


def probe_step_seconds(cfg, probe_steps: int = 4) -> float:
    """Time a few real optimizer steps -> seconds per step (median step + one item's data time)."""
    from uq4r.lit.datamodule import UQ4RDataModule, collate
    from uq4r.lit.module import UQ4RModule

    module = UQ4RModule(cfg)
    dm = UQ4RDataModule(cfg, seed=int(cfg.seed) + 12345)
    dm.setup("fit")
    train_set = dm.train_set
    assert train_set is not None  # setup("fit") builds it
    opt = torch.optim.AdamW(module.parameters(), lr=1e-6)
    times = []
    for i in range(probe_steps + 1):
        batch = collate([train_set[i]])
        t0 = time.perf_counter()
        loss = module.compute_loss(batch)[0]
        loss.backward()
        opt.step()
        opt.zero_grad()
        if i:  # the first step pays one-off costs
            times.append(time.perf_counter() - t0)
    # data time counts too, it runs in the training loop's process
    t_data = time.perf_counter()
    collate([train_set[probe_steps + 1]])
    return sorted(times)[len(times) // 2] + (time.perf_counter() - t_data)


def training_minutes(budget_minutes: float, elapsed_s: float, eval_s: float) -> float:
    """Minutes of training that fit in the budget -> float: what remains after ``elapsed_s``, less a reserve for the end.

    After training come the trained model's evaluation (as long as the untrained one's,
    ``eval_s``, measured before training), reloading the checkpoint and the pictures: the
    reserve is twice ``eval_s`` plus a margin of 10 % of the budget, at most 30 s. (A fixed
    85 % share left 4.3 of 30 minutes unused: the end took 4 s.)
    """
    margin_s = min(30.0, 6.0 * budget_minutes)
    left = budget_minutes - (elapsed_s + 2.0 * eval_s + margin_s) / 60.0
    if left <= 0:
        raise ValueError(
            f"--budget-minutes {budget_minutes:g} leaves no time to train: the probe took {elapsed_s - eval_s:.0f} s "
            f"and evaluation {eval_s:.0f} s (reserved twice more, plus {margin_s:.0f} s); give a larger budget"
        )
    return left


def run_quickstart(
    out_dir: str | Path,
    budget_minutes: float = 8.0,
    overrides: list[str] | None = None,
    eval_clips: int = 8,
    progress: bool = True,
    config: str = "quickstart",
    overwrite: bool = False,
) -> dict:
    """Train, evaluate and draw; returns {"trained": {...}, "untrained": {...}, "zero_motion": {...}}."""
    from uq4r.eval.clips import synthetic_eval_clips
    from uq4r.eval.evaluation import evaluate, write_report
    from uq4r.lit.fit_eval import fit_and_evaluate
    from uq4r.lit.validate import check_quickstart

    t_start = time.monotonic()
    out_dir = Path(out_dir)
    cfg = load_config(config, overrides or [])
    check_quickstart(
        cfg, out_dir, budget_minutes, overwrite
    )  # values and --out, before the probe or anything is written
    if overwrite and out_dir.is_dir():
        import shutil

        shutil.rmtree(out_dir)  # checked above: a folder an earlier uq4r run wrote (its marker)
    out_dir.mkdir(parents=True, exist_ok=True)
    per_step = probe_step_seconds(cfg)
    # The wall clock alone ends training (max_time; the LR schedule anneals against it): any
    # probe-derived step cap ends the run early when the probe's steps were slow (another
    # process on the CPU: 220 steps in 1 of 8 minutes). A max_steps the user gave still holds.
    if not any(o.split("=", 1)[0].strip() == "train.max_steps" for o in overrides or []):
        cfg.train.max_steps = 10**9

    d = cfg.data.train.datasets.synthetic
    scene = held_out_regime(d)  # held-out clips come from the training generator's regime
    clips = synthetic_eval_clips(
        num_clips=eval_clips, num_views=int(d.num_views), height=int(d.height), width=int(d.width), **scene
    )
    import lightning.pytorch as pl

    from uq4r.lit.module import UQ4RModule

    pl.seed_everything(int(cfg.seed), verbose=False)  # the same seed as fit(): the trained run's initial weights
    untrained = UQ4RModule(cfg).model.eval()
    ev: dict[str, Any] = {"depth_stride": 2}  # dense depth at every other pixel keeps CPU evaluation short
    t_eval = time.monotonic()
    results = {
        "untrained": evaluate(untrained, clips, **ev),
        "zero_motion": evaluate(untrained, clips, predictor="zero_motion"),
        "constant_depth": evaluate(None, clips, predictor="constant_depth", **ev),
        # camera rows a camera head must beat (no model call): eval/camera_baselines.py
        **{row: evaluate(None, clips, predictor=row) for row in CAMERA_ROWS},
    }
    train_minutes = training_minutes(budget_minutes, time.monotonic() - t_start, time.monotonic() - t_eval)
    cfg.train.warmup_steps = min(int(cfg.train.warmup_steps), max(1, int(train_minutes * 60 / per_step) // 10))
    print(
        f"uq4r quickstart: {per_step:.2f} s/step (probe) -> about {int(train_minutes * 60 / per_step)} steps in "
        f"{train_minutes:.1f} min of training, {train_minutes / budget_minutes:.0%} of the {budget_minutes:g}-minute "
        "budget (the rest: probe, evaluation and pictures)"
    )

    from uq4r.io.provenance import write_run_json

    write_run_json(out_dir, cfg, kind="quickstart", base=config)  # fit() refreshes it and prints its line
    run = fit_and_evaluate(cfg, out_dir, clips, budget_minutes=train_minutes, progress=progress, **ev)
    assert run.metrics is not None  # clips were given, so the run was evaluated
    model, results["trained"] = run.model, run.metrics
    ordered = {k: results[k] for k in ("trained", "untrained", "zero_motion", "constant_depth", *CAMERA_ROWS)}
    (out_dir / "metrics.json").write_text(json.dumps(ordered, indent=2))
    report = write_report(ordered, out_dir)
    print(report)
    print(f"trained {run.steps} steps in {run.train_seconds / 60:.1f} min; run folder {out_dir}")
    _pictures(model, clips[0], out_dir, scene, clips)
    return ordered


def held_out_regime(d) -> dict:
    """The generator regime (``object_speed``, ``camera_motion``) of a synthetic dataset node, for its held-out clips."""
    out: dict = {}
    if d.get("object_speed"):
        out["object_speed"] = tuple(float(v) for v in d.object_speed)
    if d.get("camera_motion"):
        out["camera_motion"] = str(d.camera_motion)
    return out


def _pictures(model, clip: dict, out_dir: Path, scene: dict | None = None, clips: list | None = None) -> None:
    """``comparison.png``, ``cameras.png`` (trajectories of up to 4 clips) and predict's ``pictures/``."""
    from uq4r.data.synthetic import SyntheticScene
    from uq4r.eval.camera_figure import camera_trajectories_figure
    from uq4r.eval.figures import comparison_figure

    camera_trajectories_figure(model, clips or [clip], out_dir / "cameras.png")
    from uq4r.predict import Predictor, write_outputs

    T, _, H, W = clip["images"].shape
    gt_scene = SyntheticScene(int(clip["seed"]), T, H, W, **(scene or {})) if "seed" in clip else None
    comparison_figure(model, clip, out_dir / "comparison.png", scene=gt_scene)

    pred_dir = out_dir / "pictures"
    pred_dir.mkdir(parents=True, exist_ok=True)
    predictor = Predictor(model, track_grid=12, flow_stride=2)
    with torch.no_grad():
        pred = predictor.predict(clip["images"])
    write_outputs(pred, pred_dir, predictor.options)


def main(argv: list[str] | None = None) -> int:
    """CLI entry: ``uq4r quickstart [--out DIR] [--budget-minutes M] [key=value ...]``."""
    p = argparse.ArgumentParser(prog="uq4r quickstart", description=__doc__.splitlines()[0])
    p.add_argument("overrides", nargs="*", help="key=value overrides of the quickstart config")
    p.add_argument("--out", default="runs/quickstart")
    p.add_argument("--budget-minutes", type=float, default=8.0)
    p.add_argument("--eval-clips", type=int, default=8)
    p.add_argument("--config", default="quickstart")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--overwrite", action="store_true", help="replace an earlier quickstart's --out (only a folder uq4r wrote)"
    )
    a = p.parse_args(argv)
    run_quickstart(a.out, a.budget_minutes, a.overrides, a.eval_clips, not a.no_progress, a.config, a.overwrite)
    return 0
