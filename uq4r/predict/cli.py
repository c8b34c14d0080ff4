"""``uq4r predict`` / ``python -m uq4r.predict``: arguments, threads, progress, the atomic output folder."""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from uq4r.errors import UserError, check_at_least, run_cli
from uq4r.io import safety
from uq4r.predict.frames import FrameSource, open_frames, parse_frame_slice, parse_intrinsics, scale_intrinsics
from uq4r.predict.loading import free_cpu_threads
from uq4r.predict.options import DEFAULT_DEPTH_POINTS, LONG_INPUT_DEPTH_POINTS, LONG_INPUT_MAX_SIDE
from uq4r.predict.outputs import PredictionWriter
from uq4r.predict.predictor import Predictor
from uq4r.predict.windows import WindowStream
from uq4r.runtime.malloc import tune_cpu_malloc
from uq4r.runtime.precision import add_precision_argument

__all__ = ["main", "build_parser", "Progress"]

DEFAULT_MAX_SIDE = 504


def _clock(seconds: float) -> str:
    """Seconds -> "1h02m", "3m12s" or "45s"."""
    seconds = max(0.0, float(seconds))
    if seconds >= 3600:
        return f"{int(seconds // 3600)}h{int(seconds % 3600 // 60):02d}m"
    if seconds >= 60:
        return f"{int(seconds // 60)}m{int(seconds % 60):02d}s"
    return f"{seconds:.0f}s"


_STAGES = ("encode", "depth", "tracks", "flow")
_WINDOW_STAGE = re.compile(r"^window (\d+)/(\d+) (\w+)$")


class Progress:
    """One progress line: frames written, the stage, elapsed time and an ETA.

    The ETA comes from the share of the work done: whole windows plus the current window's
    stages, each weighted by its share of the probe's time estimate (``Predictor.estimate_seconds``);
    before any work is measured it is the estimate itself. On a terminal the line is redrawn in
    place; in a log, one line at most every ``every_s`` seconds and at each window's end.
    """

    def __init__(
        self,
        total_frames: int,
        windows: int,
        estimate: dict[str, float] | None,
        enabled: bool = True,
        every_s: float = 5.0,
    ) -> None:
        self.T, self.windows, self.enabled, self.every_s = total_frames, max(1, windows), enabled, every_s
        est = {k: max(0.0, float((estimate or {}).get(k, 0.0))) for k in _STAGES}
        tot = sum(est.values())
        self.weights = {k: (v / tot if tot > 0 else 1 / len(_STAGES)) for k, v in est.items()}
        self.estimate = float((estimate or {}).get("total", 0.0)) or None
        self.t0 = time.perf_counter()
        self.frames_done = 0
        self.window = 0
        self.stage_name = "start"
        self.fraction = 0.0
        self._last = 0.0
        self._tty = sys.stderr.isatty()

    def update(self, stage: str, done: int, total: int) -> None:
        """A predictor / writer callback: (stage, done, total), stages prefixed "window k/n " for long inputs."""
        m = _WINDOW_STAGE.match(stage)
        k, name = (int(m.group(1)) - 1, m.group(3)) if m else (0 if self.windows == 1 else self.window, stage)
        self.window = k
        if name in self.weights:
            before = sum(self.weights[s] for s in _STAGES[: _STAGES.index(name)])
            within = before + self.weights[name] * (done / max(1, total))
            self.fraction = max(self.fraction, min(1.0, (k + within) / self.windows))
        self.stage_name = (
            f"window {k + 1}/{self.windows} {name} {done}/{total}" if self.windows > 1 else f"{name} {done}/{total}"
        )
        self._show(done == total)

    def frames(self, done: int) -> None:
        """Frames written so far."""
        self.frames_done = done
        self._show(True, final=done >= self.T)

    def eta(self) -> float | None:
        """Seconds left: elapsed * (1 - f) / f for the share f done; the estimate minus elapsed before that."""
        el = time.perf_counter() - self.t0
        if self.fraction >= 0.01:
            return el * (1 - self.fraction) / self.fraction
        return None if self.estimate is None else max(0.0, self.estimate - el)

    def line(self) -> str:
        """The progress text, e.g. "uq4r predict: 120/795 frames, window 5/33 depth 40/120, 3m12s elapsed, ETA 17m40s"."""
        eta = self.eta()
        el = time.perf_counter() - self.t0
        return (
            f"uq4r predict: {self.frames_done}/{self.T} frames, {self.stage_name}, {_clock(el)} elapsed, "
            f"ETA {_clock(eta) if eta is not None else '?'}"
        )

    def _show(self, force: bool, final: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if final and not self._tty:
            self._last = now
            print(self.line(), file=sys.stderr, flush=True)
        elif self._tty:
            if force or now - self._last >= 0.5:
                self._last = now
                print("\r" + self.line().ljust(100), end="", file=sys.stderr, flush=True)
        elif force and now - self._last >= 1.0 or now - self._last >= self.every_s:
            self._last = now
            print(self.line(), file=sys.stderr, flush=True)

    def close(self) -> None:
        """End the redrawn line on a terminal."""
        if self.enabled and self._tty:
            print(file=sys.stderr, flush=True)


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
        "--max-side",
        type=int,
        default=None,
        help=f"resize so the longer side is at most this (>= 14; multiple of 14); default {DEFAULT_MAX_SIDE}, "
        f"{LONG_INPUT_MAX_SIDE} for inputs longer than one window",
    )
    p.add_argument(
        "--intrinsics",
        default=None,
        help="known camera: fx,fy,cx,cy or a .txt/.json/.npy file (4 numbers or 3x3 K), pixels of the input frames",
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
    p.add_argument(
        "--depth-stride",
        type=int,
        default=None,
        help="pixel stride of the depth queries, upsampled to every pixel (default: from --depth-points)",
    )
    p.add_argument(
        "--depth-points",
        type=int,
        default=None,
        help="depth queries per frame that set the stride when --depth-stride is not given (default 50000)",
    )
    p.add_argument(
        "--full-density",
        action="store_true",
        help="depth, flow and motion masks on every pixel (--depth-stride 1 --flow-stride 1)",
    )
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
    p.add_argument(
        "--motion-prior",
        choices=("checkpoint", "none", "constant_velocity"),
        default="checkpoint",
        help="camera_head.motion_prior: as the checkpoint was trained (default), none, or one constant rate per window",
    )
    p.add_argument("--seed", type=int, default=0, help="seed for --config (random weights)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def _motion_prior(predictor: Predictor) -> str | None:
    """The camera head's ``motion_prior`` (None without a camera head or without the option)."""
    return getattr(getattr(predictor.model, "camera_head", None), "motion_prior", None)


def _announce(
    predictor: Predictor, src: FrameSource, threads: int | None, show: bool, long_default: bool
) -> dict[str, float] | None:
    """Print what the run will decode and, from a short probe, how long it will take -> the estimate (None if hidden)."""
    T = len(src)
    H, W = src.image_size
    plan = predictor.plan(T, (H, W))
    where = f"{threads} thread{'s' if threads != 1 else ''}" if threads else str(predictor.device)
    msg = (
        f"uq4r predict: {T} frames {W}x{H} in {plan['windows']} window(s), {predictor.precision}, {where}; queries: "
        f"depth {plan['depth']:,} (stride {plan['depth_stride']}), tracks {plan['tracks']:,}, flow {plan['flow']:,} "
        f"(stride {plan['flow_stride']}{'; --full-density for every pixel' if max(plan['flow_stride'], plan['depth_stride']) > 1 else ''})"
    )
    if long_default:
        msg += f"; long input: --max-side {LONG_INPUT_MAX_SIDE} (pass --max-side {DEFAULT_MAX_SIDE} for the full size)"
    if len(src) > predictor.options.window and predictor.options.depth_points == LONG_INPUT_DEPTH_POINTS:
        msg += f", depth {LONG_INPUT_DEPTH_POINTS:,} points per frame (--depth-points / --full-density for more)"
    if _motion_prior(predictor):
        # a prior on the shape of the camera path: right for short smooth clips, not for a shaky or turning one
        msg += "; cameras: one constant rate per window (camera_head.motion_prior; --motion-prior none to turn it off)"
    if not show:
        return None
    probe = src.read(0, min(T, 2))
    est = predictor.estimate_seconds(probe, num_frames=T)
    print(f"{msg}; prediction about {_clock(est['total'])}", file=sys.stderr, flush=True)
    return est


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
            ("--depth-stride", a.depth_stride, 1),
            ("--depth-points", a.depth_points, 1),
            ("--threads", a.threads, 1),
        )
    )
    if a.full_density and a.flow_stride not in (None, 1):
        raise UserError(f"--full-density means --flow-stride 1; got --flow-stride {a.flow_stride} as well")
    if a.full_density and a.depth_stride not in (None, 1):
        raise UserError(f"--full-density means --depth-stride 1; got --depth-stride {a.depth_stride} as well")
    for flag, v in (("--memory-budget-mb", a.memory_budget_mb), ("--metres-per-unit", a.metres_per_unit)):
        if v is not None and not (math.isfinite(v) and v > 0):
            raise UserError(f"{flag} must be a number > 0, got {v}")


def main(argv: Sequence[str] | None = None) -> int:
    """``uq4r predict INPUT (--checkpoint CKPT | --config NAME) --out DIR [...]``; returns the exit code."""
    a = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    return run_cli("uq4r predict", lambda: _run(a))


def _predict_options(a: argparse.Namespace) -> dict[str, Any]:
    """The ``PredictOptions`` the flags set (None: the config's or the default value)."""
    return {
        "track_grid": a.track_grid,
        "track_source": a.track_source,
        "window": a.window,
        "window_overlap": a.window_overlap,
        "flow_stride": 1 if a.full_density else a.flow_stride,
        "flow_points": a.flow_points,
        "depth_stride": 1 if a.full_density else a.depth_stride,
        "depth_points": a.depth_points,
        "memory_budget_mb": a.memory_budget_mb,
        "metres_per_unit": a.metres_per_unit,
        "precision": a.precision,
    }


def _load_predictor(a: argparse.Namespace) -> tuple[Predictor, int | None]:
    """The predictor of ``--checkpoint`` or ``--config`` -> (it, the CPU threads it runs on; None on another device)."""
    opts = _predict_options(a)
    if a.checkpoint:
        predictor = Predictor.from_checkpoint(a.checkpoint, device=a.device, **opts)
    else:
        predictor = Predictor(a.config, device=a.device, **opts)
    head = getattr(predictor.model, "camera_head", None)
    if a.motion_prior != "checkpoint" and head is not None:
        if not hasattr(head, "motion_prior"):
            raise UserError(f"--motion-prior: this model's camera head ({type(head).__name__}) has no motion_prior")
        # a pure function of the head's poses, no weights: any checkpoint takes either value
        head.motion_prior = None if a.motion_prior == "none" else a.motion_prior
    threads = None
    if predictor.device.type == "cpu":
        tune_cpu_malloc()  # a whole process of decoding: reuse freed memory (UQ4R_MALLOC=default: off)
        threads = a.threads or free_cpu_threads()
        torch.set_num_threads(threads)
    return predictor, threads


def _open_input(a: argparse.Namespace, predictor: Predictor, frame_sel: slice) -> tuple[FrameSource, bool]:
    """The input's frames -> (them, whether the long-input size applies); a long input gets its defaults unless chosen."""
    src = open_frames(a.input, a.max_side or DEFAULT_MAX_SIDE, frame_sel, predictor.patch_size)
    opt = predictor.options
    long_input = len(src) > opt.window
    long_default = long_input and a.max_side is None
    if long_default:
        src.set_max_side(LONG_INPUT_MAX_SIDE)
    if long_input and opt.depth_stride is None and opt.depth_points == DEFAULT_DEPTH_POINTS:
        opt.depth_points = LONG_INPUT_DEPTH_POINTS  # neither the flags nor the config chose one
    return src, long_default


def _write_stream(
    stream: WindowStream, src: FrameSource, writer: PredictionWriter, progress: Progress
) -> tuple[dict[str, Any], float]:
    """Predict window by window, writing each window's final frames at once -> (the writer's summary, seconds writing)."""
    t_write = 0.0
    orig = np.asarray(src.original_size, dtype=np.int64)
    for chunk in stream:  # each window's final frames: written at once, then dropped
        n = int(chunk["depth"].shape[0])
        start = int(chunk["start"])
        chunk["frame_indices"] = src.indices[start : start + n]
        tw = time.perf_counter()
        writer.add({**stream.static, "original_size": orig, **chunk})
        t_write += time.perf_counter() - tw
        progress.frames(start + n)
    tw = time.perf_counter()
    static = {
        **stream.static,
        "original_size": orig,
        "windows": np.asarray(stream.ranges, dtype=np.int64),
        "window_sim3": np.stack(stream.sims),
    }
    summary = writer.close(static)
    return summary, t_write + time.perf_counter() - tw


def _meta(
    a: argparse.Namespace,
    predictor: Predictor,
    src: FrameSource,
    K_input: np.ndarray | None,
    threads: int | None,
    estimate: dict[str, float] | None,
    seconds: dict[str, float],
    summary: dict[str, Any],
) -> dict[str, Any]:
    """The run's ``meta.json``: input, model, options, device, timings and the writer's summary."""
    return {
        "input": str(Path(a.input).resolve()),
        "checkpoint": str(Path(a.checkpoint).resolve()) if a.checkpoint else None,
        "config": a.config if a.config else None,
        "options": asdict(predictor.options),
        "max_side": src.max_side,
        "intrinsics": "given" if K_input is not None else "predicted",
        "intrinsics_input": None if K_input is None else K_input.tolist(),
        "device": str(predictor.device),
        "precision": predictor.precision,
        "camera_motion_prior": _motion_prior(predictor),
        "threads": threads,
        "estimated_seconds": None if estimate is None else round(estimate["total"], 2),
        "seconds": seconds,
        **summary,
    }


def _run(a: argparse.Namespace) -> int:
    _check_args(a)
    frame_sel = parse_frame_slice(a.frames)
    if not Path(a.input).exists():
        raise FileNotFoundError(f"input not found: {a.input} (expected a video file or a folder of images)")
    K_input = parse_intrinsics(a.intrinsics) if a.intrinsics else None
    output = safety.AtomicOutput(a.out, "predict", a.overwrite, inputs=[a.input, a.checkpoint])
    progress: Progress | None = None
    # SIGTERM unwinds like an error: the temp folder goes, the lock is released, nothing half-written stays
    with safety.sigterm_as_exit(), output as tmp:
        writer: PredictionWriter | None = None
        src: FrameSource | None = None
        try:
            torch.manual_seed(a.seed)
            t0 = time.perf_counter()
            predictor, threads = _load_predictor(a)
            src, long_default = _open_input(a, predictor, frame_sel)
            opt = predictor.options
            T = len(src)
            K = None if K_input is None else scale_intrinsics(K_input, src.original_size, src.image_size)
            t1 = time.perf_counter()
            estimate = _announce(predictor, src, threads, not a.no_progress, long_default)
            stream = WindowStream(predictor, src, opt.window, opt.window_overlap, intrinsics=K)
            progress = Progress(T, len(stream.ranges), estimate, enabled=not a.no_progress)
            stream.progress = progress.update
            writer = PredictionWriter(tmp, T, opt)
            summary, t_write = _write_stream(stream, src, writer, progress)
            t2 = time.perf_counter()
        except BaseException:
            if writer is not None:
                writer.abort()
            raise
        finally:
            if progress is not None:
                progress.close()
            if src is not None:
                src.close()
        seconds = {"load": round(t1 - t0, 3), "predict": round(t2 - t1 - t_write, 3), "write": round(t_write, 3)}
        meta = _meta(a, predictor, src, K_input, threads, estimate, seconds, summary)
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(
        f"uq4r predict: wrote {output.out} ({summary['frames']} frames {summary['image_size'][1]}x{summary['image_size'][0]}, "
        f"{summary['tracks']} tracks, {summary['static_points']} fused static points) in {time.perf_counter() - t0:.1f} s"
    )
    return 0
