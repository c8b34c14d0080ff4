"""``uq4r eval --benchmark worldtrack``: the paper's WorldTrack tables from the released benchmark files.

Reads ``worldtrack_release/{pstudio,po,ds,adt}_mini/*.npz`` (``uq4r.eval.worldtrack_data``),
queries the model once per sequence (one encode of its first 64 frames, all queries x
targets in chunked query calls), scores each method row per sequence
(``uq4r.eval.worldtrack_metrics``), averages per subset, then an equal-weight macro-average.
The official evaluator followed is St4RTrack's ``dust3r/track_eval.py`` and
``dust3r/track_eval_util.py`` (HavenFeng/St4RTrack; read from the mirror zhaoliangzhang/St4RTrack).

Method rows: the model (``trained`` with a checkpoint, else ``untrained``) and ``zero_motion``
(every query's point at every target = its GT position at frame 0, its flow 0), which any
motion number must beat. ``eval.json[method]`` holds the macro-average keys and one dict per subset.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from uq4r.eval.worldtrack_data import SUBSET_LABELS, WorldTrackSequence, find_subsets, query_pixels, read_sequence
from uq4r.eval.worldtrack_metrics import PROTOCOLS, SEQUENCE_KEYS, aggregate_sequences, score_sequence

__all__ = [
    "add_arguments",
    "run_benchmark",
    "model_image_size",
    "predict_tracks",
    "zero_motion_tracks",
    "format_tables",
]

# title -> [(key, column label, format)]; the paper's two tables first, in its layout
TABLES: dict[str, list[tuple[str, str, str]]] = {
    "WorldTrack scene flow (paper table; source = frame 0, all queries x targets incl. t = 0, median scale; "
    "tau@0.1 m in %, EPE in m)": [("flow_tau", "tau", "{:.2f}"), ("flow_epe", "EPE", "{:.4f}")],
    "WorldTrack dynamic-point tracking (paper table; queries with GT path > 0.01 m, their own median scale; "
    "APD over 0.1/0.3/0.5/1.0 m in %, EPE in m)": [
        ("dyn_point_apd", "APD", "{:.2f}"),
        ("dyn_point_epe", "EPE", "{:.4f}"),
    ],
    "WorldTrack all queried points (one median scale per sequence; APD in %, EPE in m)": [
        ("point_apd", "APD", "{:.2f}"),
        ("point_epe", "EPE", "{:.4f}"),
    ],
    "Scene flow that cannot collapse onto zero motion (t >= 1; moving = GT flow > 0.02 m, scale fitted on them; "
    "static = the other pairs under the point scale; tau@0.1 m in %, EPE in m)": [
        ("flow_moving_tau", "mov tau", "{:.2f}"),
        ("flow_moving_epe", "mov EPE", "{:.4f}"),
        ("flow_static_tau", "sta tau", "{:.2f}"),
        ("flow_static_epe", "sta EPE", "{:.4f}"),
    ],
}
MACRO = "Macro Avg."


def add_arguments(group: Any) -> None:
    """Add this benchmark's options (names prefixed `--worldtrack-`) to the eval parser's argument group."""
    group.add_argument(
        "--worldtrack-protocol",
        choices=PROTOCOLS,
        default="official",
        help="official: St4RTrack's evaluator point for point; strict: its quirks fixed (docs/evaluation.md)",
    )
    group.add_argument("--worldtrack-num-frames", type=int, default=64, help="first N frames of each sequence")
    group.add_argument(
        "--worldtrack-max-side", type=int, default=504, help="model image: longer side (patch multiples, no upscale)"
    )
    group.add_argument(
        "--worldtrack-subsets", default=None, help="comma list of pstudio,po,dr,adt (default: all present)"
    )
    group.add_argument(
        "--worldtrack-max-sequences", type=int, default=None, help="first N sequences per subset (smoke runs)"
    )


def model_image_size(height: int, width: int, max_side: int, multiple: int) -> tuple[int, int]:
    """(h, w) the model sees: aspect kept, longer side <= max_side, both sides multiples of the patch."""
    from uq4r.data.video import target_size

    return target_size(height, width, max_side, multiple)


def _model_images(seq: WorldTrackSequence, size: tuple[int, int]) -> torch.Tensor:
    """RGB uint8 frames (T, H, W, 3) -> (T, 3, h, w) float in [0, 1], bilinear with antialiasing."""
    x = torch.from_numpy(seq.images).permute(0, 3, 1, 2).float() / 255.0
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True).clamp(0, 1)


def predict_tracks(
    model: Any, images: torch.Tensor, pixels: np.ndarray, chunk_size: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """One encode of images (T, 3, h, w), queries (source 0, every target) at pixels (M, 2) -> points, flow (T, M, 3)."""
    from uq4r.geometry import pixel_to_normalized
    from uq4r.geometry.motion import frame0_track_queries, tracks_from_queries

    T, _, h, w = images.shape
    device = next(model.parameters()).device
    with torch.inference_mode():
        enc = model.encode(images[None].to(device))
        uv = pixel_to_normalized(torch.as_tensor(pixels, dtype=torch.float32, device=device), h, w)
        quv, s, t = frame0_track_queries(uv[None], T)
        q = model.query(enc, quv, s, t, chunk_size)
        pts = tracks_from_queries(q.require("point").float(), T)[0]
        flw = tracks_from_queries(q.require("flow").float(), T)[0]
    return pts.double().cpu().numpy(), flw.double().cpu().numpy()


def zero_motion_tracks(gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The no-motion predictor of GT tracks (T, M, 3): points = the frame-0 GT at every target, flow = 0."""
    return np.broadcast_to(gt[:1], gt.shape).copy(), np.zeros_like(gt)


def _macro(subsets: dict[str, dict[str, float]]) -> dict[str, float]:
    """Equal-weight mean over subsets of each key (NaN in a subset leaves the key NaN)."""
    return {k: float(np.mean([subsets[s][k] for s in subsets])) for k in SEQUENCE_KEYS}


def _cell(v: Any, fmt: str) -> str:
    if v is None or not isinstance(v, (int, float)) or math.isnan(float(v)):
        return "-"
    return "inf" if math.isinf(float(v)) else fmt.format(float(v))


def format_tables(results: dict[str, dict[str, Any]], subsets: list[str]) -> str:
    """Markdown tables of {method: {key: macro, subset: {key: value}}}: subsets + macro average as column groups."""
    groups = [(SUBSET_LABELS[s], s) for s in subsets] + [(MACRO, None)]
    parts = []
    for title, cols in TABLES.items():
        head1 = ["Method"] + [g if j == 0 else "" for g, _ in groups for j in range(len(cols))]
        head2 = [""] + [label for _ in groups for _, label, _ in cols]
        lines = [
            f"### {title}",
            "",
            "| " + " | ".join(head1) + " |",
            "|" + "|".join(["---"] + [":-:"] * (len(head1) - 1)) + "|",
        ]
        lines.append("| " + " | ".join(head2) + " |")
        for name, res in results.items():
            cells = [name]
            for _, key in groups:
                src = res if key is None else res[key]
                cells += [_cell(src.get(k), fmt) for k, _, fmt in cols]
            lines.append("| " + " | ".join(cells) + " |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts)


def _footer(results: dict[str, dict[str, Any]], subsets: list[str], protocol: str, notes: list[str]) -> str:
    first = next(iter(results.values()))
    counts = ", ".join(
        f"{SUBSET_LABELS[s]} {int(first[s]['num_sequences'])} ({int(first[s]['num_dynamic_sequences'])} with moving points)"
        for s in subsets
    )
    lines = [
        f"Protocol: {protocol} (docs/evaluation.md, WorldTrack). Sequences: {counts}. "
        f"{MACRO} = unweighted mean over the {len(subsets)} subset(s) present."
    ]
    lines += [f"Note: {n}." for n in notes]
    return "\n".join(lines)


def run_benchmark(model: Any, model_name: str, args: argparse.Namespace, out_dir: Path) -> str:
    """Score model on the benchmark under args.data_root; write out_dir/eval.{md,json}; return markdown."""
    from uq4r.errors import UserError
    from uq4r.eval.report import jsonable

    protocol = getattr(args, "worldtrack_protocol", "official")
    num_frames = int(getattr(args, "worldtrack_num_frames", 64))
    max_side = int(getattr(args, "worldtrack_max_side", 504))
    max_seq = getattr(args, "worldtrack_max_sequences", None)
    wanted = getattr(args, "worldtrack_subsets", None)
    for flag, v, lo in (("--worldtrack-num-frames", num_frames, 1), ("--worldtrack-max-side", max_side, 1)):
        if v < lo:
            raise UserError(f"{flag} must be >= {lo}, got {v}")
    if max_seq is not None and int(max_seq) < 1:
        raise UserError(f"--worldtrack-max-sequences must be >= 1, got {max_seq}")
    found, notes = find_subsets(args.data_root, [s.strip() for s in wanted.split(",") if s.strip()] if wanted else None)
    for n in notes:
        print(f"uq4r eval: note: {n}", file=sys.stderr)
    patch = int(getattr(model.backbone, "patch_size", 14))
    row = "trained" if getattr(args, "checkpoint", None) else "untrained"
    methods = (row, "zero_motion")
    per_seq: dict[str, dict[str, list[dict[str, Any]]]] = {m: {s: [] for s in found} for m in methods}
    for subset, files in found.items():
        files = files[: int(max_seq)] if max_seq else files
        for k, path in enumerate(files):
            seq = read_sequence(path, num_frames)
            H, W = seq.images.shape[1:3]
            size = model_image_size(H, W, max_side, patch)
            pixels, idx = query_pixels(seq, size[0], size[1], protocol)
            if idx.size == 0:
                # the official loop skips a sequence without a visible frame-0 point
                notes.append(f"{subset}/{seq.name} skipped: no frame-0 point visible inside the image")
                print(f"uq4r eval: note: {notes[-1]}", file=sys.stderr)
                continue
            gt = seq.tracks[:, idx]
            print(
                f"uq4r eval: worldtrack {subset} {k + 1}/{len(files)} {seq.name} ({gt.shape[0]} frames, {idx.size} queries, {size[0]}x{size[1]})",
                file=sys.stderr,
            )
            preds = {
                row: predict_tracks(model, _model_images(seq, size), pixels, getattr(args, "chunk_size", None)),
                "zero_motion": zero_motion_tracks(gt),
            }
            for m, (pts, flw) in preds.items():
                r = score_sequence(pts, flw, gt, protocol)
                per_seq[m][subset].append({"sequence": seq.name, **r})
    kept = [s for s in found if per_seq[row][s]]
    if not kept:
        raise UserError(f"no WorldTrack sequence under {args.data_root} had a query to score")
    results: dict[str, dict[str, Any]] = {}
    for m in methods:
        subs = {s: aggregate_sequences(per_seq[m][s], protocol) for s in kept}
        results[m] = {**_macro(subs), **subs}
    md = format_tables(results, kept) + "\n\n" + _footer(results, kept, protocol, notes) + "\n"
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "eval.md").write_text(md)
    (out_dir / "eval.json").write_text(json.dumps(jsonable(results), indent=2))
    (out_dir / "per_sequence.json").write_text(json.dumps(jsonable({"protocol": protocol, **per_seq}), indent=2))
    return md
