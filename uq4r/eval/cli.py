"""``uq4r eval``: build or load a model, evaluate it on synthetic or folder clips, write the tables."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import torch

from uq4r.eval.clips import EVAL_SEED, load_folder_clips, synthetic_eval_clips
from uq4r.eval.evaluation import evaluate, write_report
from uq4r.eval.scoring import CAMERA_ESTIMATOR_CHOICES
from uq4r.runtime.precision import PrecisionModel, add_precision_argument, precision_name, resolve_precision

__all__ = ["main", "BENCHMARKS"]

# --benchmark NAME -> module with ``add_arguments(parser)`` and
# ``run_benchmark(model, model_name, args, out_dir) -> markdown``; "synthetic" / a folder is the built-in path
BENCHMARKS: dict[str, str] = {
    "worldtrack": "uq4r.eval.worldtrack",
    "camera": "uq4r.eval.camera_benchmark",
    "video_depth": "uq4r.eval.video_depth",
}


def _benchmark_module(name: str) -> Any:
    """The module behind ``--benchmark name`` (an unknown name is a UserError listing the known ones)."""
    import importlib

    from uq4r.errors import UserError

    if name not in BENCHMARKS:
        raise UserError(f"unknown --benchmark '{name}'; known: {', '.join(sorted(BENCHMARKS))}")
    return importlib.import_module(BENCHMARKS[name])


def _build_model(
    config: str | None, checkpoint: str | None, overrides: list[str], device: str
) -> tuple[torch.nn.Module, str]:
    """(model on ``device``, its display name) from a checkpoint (+ overrides its weights allow) or a config."""
    from uq4r.config import load_config
    from uq4r.errors import UserError
    from uq4r.factory import create_model

    if checkpoint:
        from uq4r.factory import load_model

        # overrides apply to the checkpoint's own config; one that changes its architecture fails, named
        model = load_model(checkpoint, device, overrides=overrides)
        if config:
            want = load_config(config, overrides).get("model")
            if want is not None and dict(want) != dict(model.config.get("model", {})):
                print(
                    f"uq4r eval: note: the model is built from the checkpoint's config, not '{config}'", file=sys.stderr
                )
        return model, str(model.config.get("name", Path(checkpoint).stem))
    if not config:
        raise UserError("give a CONFIG, a --checkpoint, or both")
    cfg = load_config(config, overrides)
    return create_model(cfg).to(device), str(cfg.get("name", Path(config).stem))


def main(argv: list[str] | None = None) -> int:
    """``uq4r eval [CONFIG] [--checkpoint CKPT] --data synthetic|FOLDER ...``: print the tables, write md/csv/json."""
    p = argparse.ArgumentParser(
        prog="uq4r eval", description="Evaluate a model: WorldTrack points/flow, camera pose, video depth."
    )
    p.add_argument("config", nargs="?", default=None, help="config name or YAML (optional with --checkpoint)")
    p.add_argument("--checkpoint", default=None, help="uq4r checkpoint (omitted: random init, for smoke runs)")
    p.add_argument(
        "--data", default="synthetic", help="'synthetic' (held-out clips) or a folder rgb/*.png + condition.npz"
    )
    p.add_argument(
        "--benchmark",
        default=None,
        choices=sorted(BENCHMARKS),
        help="score a released benchmark under --data-root (docs/evaluation.md) instead of --data",
    )
    p.add_argument("--data-root", default=None, help="the benchmark's folder as released (with --benchmark)")
    p.add_argument("--out", default=None, help="output folder (default runs/eval/<model>-<data>)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out folder (only one uq4r wrote)")
    p.add_argument("--num-clips", type=int, default=8)
    p.add_argument("--views", type=int, default=None, help="frames per clip (synthetic default 8; folder default all)")
    p.add_argument(
        "--size",
        type=int,
        nargs=2,
        default=None,
        metavar=("H", "W"),
        help="image size (synthetic default 112 112; folder default: --max-side)",
    )
    p.add_argument(
        "--max-side", type=int, default=224, help="folder data without --size: longer side (patch multiples)"
    )
    p.add_argument("--num-tracks", type=int, default=256)
    p.add_argument("--seed", type=int, default=EVAL_SEED)
    p.add_argument("--max-targets", type=int, default=64)
    p.add_argument("--chunk-size", type=int, default=None)
    p.add_argument("--depth-stride", type=int, default=1, help="dense depth queries every N pixels")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument(
        "--no-baseline",
        action="store_true",
        help="skip the baseline rows (zero motion, static / constant-velocity camera)",
    )
    p.add_argument(
        "--camera-estimator",
        default="head",
        choices=CAMERA_ESTIMATOR_CHOICES,
        help="the model's cameras: its camera head, or solved per view from its own queries (point + depth "
        "Procrustes, or depth + correspondence PnP)",
    )
    p.add_argument("--override", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    # fp32 by default: recorded evaluation numbers stay comparable; bf16 differences are bounded in tests
    add_precision_argument(p, default="fp32")
    for name in sorted(BENCHMARKS):  # each benchmark adds its own options, prefixed by its name
        _benchmark_module(name).add_arguments(p.add_argument_group(f"--benchmark {name}"))
    a = p.parse_args(argv)
    from uq4r.errors import run_cli

    return run_cli("uq4r eval", lambda: _run_eval(a))


def _run_eval(a: argparse.Namespace) -> int:
    """The body of ``uq4r eval`` after parsing (user errors raise; ``main`` reports them)."""
    from uq4r.errors import UserError, check_at_least
    from uq4r.io import safety

    check_at_least(
        (
            ("--num-clips", a.num_clips, 1),
            ("--views", a.views, 1),
            ("--num-tracks", a.num_tracks, 1),
            ("--max-targets", a.max_targets, 1),
            ("--depth-stride", a.depth_stride, 1),
            ("--chunk-size", a.chunk_size, 1),
            ("--max-side", a.max_side, 14),
        )
    )
    if a.size is not None and min(a.size) < 14:
        raise UserError(f"--size must be at least 14 x 14 (one patch), got {a.size[0]} x {a.size[1]}")
    if a.benchmark is not None:
        return _run_benchmark(a)
    if a.data != "synthetic" and not Path(a.data).is_dir():
        raise UserError(f"--data must be 'synthetic' or a folder, got {a.data!r}")
    model, model_name = _build_model(a.config, a.checkpoint, a.override, a.device)
    patch = int(getattr(model.backbone, "patch_size", 14))
    dtype = resolve_precision(a.precision, a.device)
    if dtype != torch.float32:  # only encode / query enter bf16; alignment and metrics stay fp32
        model = PrecisionModel(model, dtype, a.device)
    if a.precision != "fp32":  # say what auto / bf16 chose; the default stays silent (one-line errors)
        print(f"uq4r eval: precision {precision_name(dtype)} ({a.precision})", file=sys.stderr)
    if a.data == "synthetic":
        H, W = a.size or (112, 112)
        tag = "synthetic"
    else:
        tag = Path(a.data).name
    out_dir = Path(a.out) if a.out else Path("runs") / "eval" / f"{model_name}-{tag}"
    output = safety.AtomicOutput(
        out_dir, "eval", a.overwrite, inputs=[a.checkpoint, None if a.data == "synthetic" else a.data]
    )
    with safety.sigterm_as_exit(), output as tmp:
        from uq4r.io.provenance import write_eval_run_json

        write_eval_run_json(tmp, model, a)  # run.json: which code, machine and model config made this folder
        if a.data == "synthetic":
            clips = synthetic_eval_clips(a.num_clips, a.views or 8, H, W, a.num_tracks, a.seed)
        else:
            clips = load_folder_clips(Path(a.data), a.views, tuple(a.size) if a.size else None, a.max_side, patch)
        row = "trained" if a.checkpoint else "untrained"
        per_seq: list[dict[str, Any]] = []
        results = {
            row: evaluate(
                model,
                clips,
                "model",
                a.max_targets,
                a.chunk_size,
                a.depth_stride,
                per_sequence=per_seq,
                camera_estimator=a.camera_estimator,
            )
        }
        if not a.no_baseline and any("trajectories" in c for c in clips):
            results["zero_motion"] = evaluate(None, clips, "zero_motion", a.max_targets)
        if not a.no_baseline and any(c.get("has_cameras", True) for c in clips):
            for cam_row in ("static_camera", "constant_velocity", "pose_from_gt"):
                r = evaluate(None, clips, cam_row, a.max_targets)
                if any(math.isfinite(r.get(k, math.nan)) for k in ("auc@30", "ate")):  # rows with nothing dropped
                    results[cam_row] = r
        md = write_report(results, tmp)
        from uq4r.eval.report import jsonable

        (tmp / "per_sequence.json").write_text(json.dumps(jsonable(per_seq), indent=2))
    out_dir = output.out
    print(md)
    print(f"uq4r eval: wrote {out_dir / 'eval.md'}, eval.csv, eval.json, per_sequence.json")
    return 0


def _run_benchmark(a: argparse.Namespace) -> int:
    """``uq4r eval --benchmark NAME --data-root DIR``: build the model, score, write OUT/eval.{md,json}."""
    from uq4r.errors import UserError
    from uq4r.io import safety

    if not a.data_root or not Path(a.data_root).is_dir():
        raise UserError(f"--benchmark {a.benchmark} needs --data-root DIR (a folder), got {a.data_root!r}")
    module = _benchmark_module(a.benchmark)
    model, model_name = _build_model(a.config, a.checkpoint, a.override, a.device)
    dtype = resolve_precision(a.precision, a.device)
    if dtype != torch.float32:
        model = PrecisionModel(model, dtype, a.device)
    out_dir = Path(a.out) if a.out else Path("runs") / "eval" / f"{model_name}-{a.benchmark}"
    output = safety.AtomicOutput(out_dir, "eval", a.overwrite, inputs=[a.checkpoint, a.data_root])
    with safety.sigterm_as_exit(), output as tmp:
        from uq4r.io.provenance import write_eval_run_json

        write_eval_run_json(tmp, model, a)  # run.json: which code, machine and model config made this folder
        md = module.run_benchmark(model, model_name, a, tmp)
    print(md)
    print(f"uq4r eval: wrote {output.out / 'eval.md'}, eval.json")
    return 0
