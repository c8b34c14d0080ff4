"""``uq4r predict`` / ``python -m uq4r.predict``: arguments, threads, progress, the atomic output folder."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from uq4r import safety
from uq4r.errors import UserError, check_at_least, run_cli
from uq4r.precision import add_precision_argument
from uq4r.predict.frames import parse_frame_slice, read_input_frames
from uq4r.predict.loading import free_cpu_threads
from uq4r.predict.outputs import write_outputs
from uq4r.predict.predictor import Predictor, ProgressFn

__all__ = ["main", "build_parser"]


def _tqdm_progress(enabled: bool) -> tuple[ProgressFn, Callable[[], None]]:
    """A progress callback drawing one tqdm bar per stage on a terminal, plain lines otherwise; and a closer."""
    if enabled and not sys.stderr.isatty():
        return _plain_progress()
    from tqdm import tqdm

    bars: dict[str, Any] = {}

    def update(stage: str, done: int, total: int) -> None:
        bar = bars.get(stage)
        if bar is None or bar.total != total:
            if bar is not None:
                bar.close()
            bar = bars[stage] = tqdm(
                total=total,
                desc=f"uq4r predict: {stage}",
                unit="chunk",
                leave=False,
                disable=not enabled,
                file=sys.stderr,
            )
        bar.n = done
        bar.refresh()

    def close() -> None:
        for b in bars.values():
            b.close()

    return update, close


def _plain_progress(every_s: float = 5.0) -> tuple[ProgressFn, Callable[[], None]]:
    """Progress as plain stderr lines (redirected logs): each stage's end, and at most one line per ``every_s``."""
    last = [0.0]

    def update(stage: str, done: int, total: int) -> None:
        now = time.perf_counter()
        if done == total or now - last[0] >= every_s:
            last[0] = now
            print(f"uq4r predict: {stage} {done}/{total}", file=sys.stderr, flush=True)

    return update, lambda: None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="uq4r predict",
        description="Predict cameras, depth, 3D/2D tracks, scene flow and "
        "motion masks for a video file or an image folder (see docs/predict.md).",
    )
    p.add_argument("input", help="video file (anything OpenCV decodes) or folder of images")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="uq4r checkpoint (.pt/.ckpt) with state_dict + config_yaml")
    src.add_argument("--config", help="config name or YAML: randomly initialized weights (smoke runs)")
    p.add_argument("--out", required=True, help="output folder (written atomically: temp folder, renamed at the end)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out folder (only one uq4r wrote)")
    p.add_argument("--track-grid", type=int, default=None, help="N: track an N x N grid of the source frame")
    p.add_argument("--track-source", type=int, default=None, help="source frame of the tracks (index after --frames)")
    p.add_argument(
        "--max-side", type=int, default=504, help="resize so the longer side is at most this (>= 14; multiple of 14)"
    )
    p.add_argument("--frames", default=None, help="a:b:step selection of input frames (Python slice, default all)")
    p.add_argument("--window", type=int, default=None, help="frames per window for long inputs")
    p.add_argument("--window-overlap", type=int, default=None, help="frames shared by consecutive windows")
    p.add_argument(
        "--flow-stride",
        type=int,
        default=None,
        help="pixel stride of the flow / motion-mask grid (default: from --flow-points)",
    )
    p.add_argument(
        "--flow-points",
        type=int,
        default=None,
        help="flow grid points per frame that set the stride when --flow-stride is not given (default 10000)",
    )
    p.add_argument("--full-density", action="store_true", help="flow and motion masks on every pixel (--flow-stride 1)")
    p.add_argument("--memory-budget-mb", type=float, default=None, help="decoding memory budget in MB")
    p.add_argument("--metres-per-unit", type=float, default=None, help="metres per model unit (motion threshold)")
    p.add_argument("--device", default=None, help="torch device (default cuda if available)")
    add_precision_argument(p)
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        help="CPU torch threads (default: the cores of this process's affinity that are idle now)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed for --config (random weights)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def _announce(predictor: Predictor, frames: torch.Tensor, threads: int | None, show: bool) -> float | None:
    """Print what the run will decode and, from a short probe, how long it will take -> estimated seconds (None if hidden)."""
    T, _, H, W = frames.shape
    plan = predictor.plan(T, (H, W))
    where = f"{threads} thread{'s' if threads != 1 else ''}" if threads else str(predictor.device)
    msg = (
        f"uq4r predict: {T} frames {W}x{H} in {plan['windows']} window(s), {predictor.precision}, {where}; queries: "
        f"depth {plan['depth']:,}, tracks {plan['tracks']:,}, flow {plan['flow']:,} (stride {plan['flow_stride']}"
        f"{', --full-density for every pixel' if plan['flow_stride'] > 1 else ''})"
    )
    if not show:
        return None
    est = predictor.estimate_seconds(frames)["total"]
    print(f"{msg}; prediction about {est:.0f} s", file=sys.stderr, flush=True)
    return round(est, 2)


def _check_args(a: argparse.Namespace) -> None:
    """UserError for option values no run could use (before anything is loaded)."""
    if a.max_side is not None and a.max_side < 14:
        raise UserError(f"--max-side must be >= 14 (one 14-pixel patch), got {a.max_side}")
    check_at_least(
        (
            ("--track-grid", a.track_grid, 1),
            ("--track-source", a.track_source, 0),
            ("--window", a.window, 2),
            ("--window-overlap", a.window_overlap, 1),
            ("--flow-stride", a.flow_stride, 1),
            ("--flow-points", a.flow_points, 1),
            ("--threads", a.threads, 1),
        )
    )
    if a.full_density and a.flow_stride not in (None, 1):
        raise UserError(f"--full-density means --flow-stride 1; got --flow-stride {a.flow_stride} as well")
    for flag, v in (("--memory-budget-mb", a.memory_budget_mb), ("--metres-per-unit", a.metres_per_unit)):
        if v is not None and not (math.isfinite(v) and v > 0):
            raise UserError(f"{flag} must be a number > 0, got {v}")


def main(argv: Sequence[str] | None = None) -> int:
    """``uq4r predict INPUT (--checkpoint CKPT | --config NAME) --out DIR [...]``; returns the exit code."""
    a = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    return run_cli("uq4r predict", lambda: _run(a))


def _run(a: argparse.Namespace) -> int:
    _check_args(a)
    frame_sel = parse_frame_slice(a.frames)
    if not Path(a.input).exists():
        raise FileNotFoundError(f"input not found: {a.input} (expected a video file or a folder of images)")
    opts = {
        "track_grid": a.track_grid,
        "track_source": a.track_source,
        "window": a.window,
        "window_overlap": a.window_overlap,
        "flow_stride": 1 if a.full_density else a.flow_stride,
        "flow_points": a.flow_points,
        "memory_budget_mb": a.memory_budget_mb,
        "metres_per_unit": a.metres_per_unit,
        "precision": a.precision,
    }
    update, close = _tqdm_progress(not a.no_progress)
    output = safety.AtomicOutput(a.out, "predict", a.overwrite, inputs=[a.input, a.checkpoint])
    # SIGTERM unwinds like an error: the temp folder goes, the lock is released, nothing half-written stays
    with safety.sigterm_as_exit(), output as tmp:
        try:
            torch.manual_seed(a.seed)
            t0 = time.perf_counter()
            if a.checkpoint:
                predictor = Predictor.from_checkpoint(a.checkpoint, device=a.device, **opts)
            else:
                predictor = Predictor(a.config, device=a.device, **opts)
            threads = None
            if predictor.device.type == "cpu":
                from uq4r.malloc import tune_cpu_malloc

                tune_cpu_malloc()  # a whole process of decoding: reuse freed memory (UQ4R_MALLOC=default: off)
                threads = a.threads or free_cpu_threads()
                torch.set_num_threads(threads)
            frames, indices, orig = read_input_frames(a.input, a.max_side, frame_sel, predictor.patch_size)
            t1 = time.perf_counter()
            estimate = _announce(predictor, frames, threads, not a.no_progress)
            pred = predictor.predict_video(frames, progress=update)
            pred["frame_indices"] = indices
            pred["original_size"] = np.asarray(orig, dtype=np.int64)
            t2 = time.perf_counter()
            summary = write_outputs(pred, tmp, predictor.options, progress=update)
        finally:
            close()
        meta = {
            "input": str(Path(a.input).resolve()),
            "checkpoint": str(Path(a.checkpoint).resolve()) if a.checkpoint else None,
            "config": a.config if a.config else None,
            "options": asdict(predictor.options),
            "device": str(predictor.device),
            "precision": predictor.precision,
            "threads": threads,
            "estimated_seconds": estimate,
            "seconds": {
                "load": round(t1 - t0, 3),
                "predict": round(t2 - t1, 3),
                "write": round(time.perf_counter() - t2, 3),
            },
            **summary,
        }
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(
        f"uq4r predict: wrote {output.out} ({summary['frames']} frames {summary['image_size'][1]}x{summary['image_size'][0]}, "
        f"{summary['tracks']} tracks, {summary['static_points']} fused static points) in {time.perf_counter() - t0:.1f} s"
    )
    return 0
