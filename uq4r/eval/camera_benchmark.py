"""``uq4r eval --benchmark camera``: camera pose on Sintel / ADT folders as released, scored as the public evaluators do.

Evaluators followed (facts only; the code is ours):

- AUC@5/@30: facebookresearch/vggt ``evaluation/test_co3d.py``. Over all i < j frame pairs of a
  sequence of world-to-camera extrinsics, the relative pose ``E_i inv(E_j)`` gives a rotation
  error (geodesic angle) and a sign-ambiguous translation-direction error; the AUC is the mean
  of the 1-degree cumulative histogram of max(rot, trans) up to the threshold. VGGT **pools
  the pairs of all sequences** of a category before one AUC (``--camera-auc pooled``, the
  default); ``per_sequence`` takes one AUC per sequence and their unweighted mean.
- ATE / RPE: CUT3R/CUT3R ``eval/relpose/evo_utils.py`` ``eval_metrics`` and
  ``eval/relpose/launch.py``: evo APE of the translation part (RMSE) and RPE (delta = 1 frame,
  all pairs, translation RMSE and rotation-angle RMSE in degrees), each after evo's Sim(3)
  Umeyama alignment of the camera-to-world estimate onto the ground truth
  (``--camera-align sim3``); per sequence, then the unweighted mean over sequences. A
  sequence whose alignment is degenerate (evo: "Degenerate covariance rank") is skipped
  from the ATE/RPE means, as CUT3R's launcher skips it.
- Sequences: CUT3R ``eval/relpose/metadata.py`` scores 14 Sintel sequences (``SINTEL_CAMERA_SEQUENCES``)
  with every frame of ``training/final/<seq>`` against ``training/camdata_left/<seq>/*.cam``.

Readers (``read_benchmark_sequences``): MPI-Sintel training (``[training/]{final,clean}/<seq>/frame_%04d.png``,
``camdata_left/<seq>/*.cam``, ``depth/<seq>/*.dpt``) and ADT as TAPVid-3D / WorldTrack ``.npz``
files (``images_jpeg_bytes``, ``extrinsics_w2c`` (T, 4, 4), optional ``depth_map`` (T, H, W)).

Rows: the model (``trained`` with a checkpoint, else ``untrained``): cameras from its camera head
(world(=view 0)-to-camera); ``static_camera`` (every view at view 0's pose; evo cannot align
its coincident centres, so its ATE / RPE are the Sim(3) limit s -> 0: the RMS distance of the
ground-truth centres to their centroid and the RMS ground-truth relative motion).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from uq4r.eval.metrics import ate, auc_from_errors, camera_pair_errors, rpe
from uq4r.geometry import invert_extrinsics
from uq4r.geometry.align import ALIGN_MODES, static_sim3_limit

__all__ = [
    "SINTEL_CAMERA_SEQUENCES",
    "BenchmarkSequence",
    "add_arguments",
    "run_benchmark",
    "detect_dataset",
    "read_benchmark_sequences",
    "load_sequence_images",
    "score_camera_sequence",
    "aggregate_camera",
    "static_camera_trajectory_limits",
]

# CUT3R/CUT3R eval/relpose/metadata.py, "sintel" seq_list (full_seq False)
SINTEL_CAMERA_SEQUENCES = (
    "alley_2",
    "ambush_4",
    "ambush_5",
    "ambush_6",
    "cave_2",
    "cave_4",
    "market_2",
    "market_5",
    "market_6",
    "shaman_3",
    "sleeping_1",
    "sleeping_2",
    "temple_2",
    "temple_3",
)
DATASETS = ("auto", "sintel", "adt")
AUC_THRESHOLDS = (5, 30)


@dataclass
class BenchmarkSequence:
    """One released sequence: frames (files or JPEG bytes), GT world-to-camera (T, 4, 4) and/or depth files / maps."""

    name: str
    frames: list[Any]
    gt_w2c: Tensor | None = None
    depth_files: list[Path] | None = None
    depth_maps: Tensor | None = None
    source: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        """Number of frames T."""
        return len(self.frames)


# ----------------------------------------------------------------------------- readers
def _natural_key(p: Path) -> list[Any]:
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", p.name)]


def _sintel_training(root: Path, pass_name: str) -> Path | None:
    """The folder holding ``<pass>/`` and ``camdata_left/`` or ``depth/`` (root itself or root/training), or None."""
    for cand in (root, root / "training"):
        if (cand / pass_name).is_dir() and ((cand / "camdata_left").is_dir() or (cand / "depth").is_dir()):
            return cand
    return None


def detect_dataset(root: Path, dataset: str = "auto", pass_name: str = "final") -> str:
    """``sintel`` or ``adt`` for a benchmark folder (``auto``: Sintel layout, else ``.npz`` files); UserError otherwise."""
    from uq4r.errors import UserError

    if dataset not in DATASETS:
        raise UserError(f"dataset must be one of {DATASETS}, got {dataset!r}")
    if dataset != "auto":
        return dataset
    if _sintel_training(root, pass_name) is not None:
        return "sintel"
    if any(root.rglob("*.npz")):
        return "adt"
    raise UserError(
        f"{root}: neither an MPI-Sintel training folder ([training/]{pass_name}/<seq>/ with camdata_left/ or depth/) "
        "nor TAPVid-3D .npz files (ADT)"
    )


def _select(names: list[str], wanted: tuple[str, ...] | None, root: Path) -> tuple[list[str], list[str]]:
    """(names kept in order, wanted names absent from the folder); None keeps all."""
    if wanted is None:
        return names, []
    have = set(names)
    return [n for n in wanted if n in have], [n for n in wanted if n not in have]


def _read_sintel(
    root: Path, pass_name: str, wanted: tuple[str, ...] | None, need: str
) -> tuple[list[BenchmarkSequence], list[str]]:
    from uq4r.data.sintel import read_cam
    from uq4r.errors import UserError

    tr = _sintel_training(root, pass_name)
    if tr is None:
        raise UserError(f"{root}: no MPI-Sintel training folder with {pass_name}/ (and camdata_left/ or depth/)")
    names = sorted(p.name for p in (tr / pass_name).iterdir() if p.is_dir())
    keep, missing = _select(names, wanted, root)
    out = []
    for name in keep:
        frames = sorted((tr / pass_name / name).glob("frame_*.png"), key=_natural_key)
        if not frames:
            warnings.warn(f"sintel: {tr / pass_name / name} has no frame_*.png; skipped", RuntimeWarning, stacklevel=2)
            continue
        seq = BenchmarkSequence(name=name, frames=frames, source=str(tr / pass_name / name))
        if need in ("camera", "both"):
            cams = [tr / "camdata_left" / name / f"{f.stem}.cam" for f in frames]
            absent = [str(c) for c in cams if not c.is_file()]
            if absent:
                raise FileNotFoundError(f"sintel: camera file(s) missing for {name}: {absent[:3]}")
            seq.gt_w2c = torch.stack([read_cam(c)[1] for c in cams]).double()
        if need in ("depth", "both"):
            deps = [tr / "depth" / name / f"{f.stem}.dpt" for f in frames]
            absent = [str(d) for d in deps if not d.is_file()]
            if absent:
                raise FileNotFoundError(f"sintel: depth file(s) missing for {name}: {absent[:3]}")
            seq.depth_files = deps
        out.append(seq)
    return out, missing


def _object_member(path: Path, key: str) -> Any:
    """An object-array member ``key`` of an ``.npz`` read with the restricted unpickler (no code from the file runs)."""
    import zipfile

    from uq4r.errors import UserError

    try:
        from uq4r.data.safe_pickle import load_npy
    except ImportError as e:
        raise UserError(f"{path}: '{key}' is an object array and no safe unpickler is available ({e})") from e
    import tempfile

    with zipfile.ZipFile(path) as z, tempfile.TemporaryDirectory() as tmp:
        member = Path(tmp) / f"{key}.npy"
        member.write_bytes(z.read(f"{key}.npy"))
        return load_npy(member)


def _read_adt(root: Path, wanted: tuple[str, ...] | None, need: str) -> tuple[list[BenchmarkSequence], list[str]]:

    files = sorted(root.rglob("*.npz"), key=_natural_key)
    names = [f.stem for f in files]
    keep, missing = _select(names, wanted, root)
    by_name = dict(zip(names, files, strict=True))
    out = []
    for name in keep:
        path = by_name[name]
        with np.load(path, allow_pickle=False) as d:
            keys = set(d.files)
            if "images_jpeg_bytes" not in keys:
                raise KeyError(f"{path}: missing key 'images_jpeg_bytes' (has {sorted(keys)})")
            try:
                jpeg = d["images_jpeg_bytes"]
            except ValueError:  # an object array (TAPVid-3D's own files): unpickled without running code
                jpeg = _object_member(path, "images_jpeg_bytes")
            E = np.asarray(d["extrinsics_w2c"], dtype=np.float64) if "extrinsics_w2c" in keys else None
            depth = np.asarray(d["depth_map"], dtype=np.float32) if "depth_map" in keys else None
        T = len(jpeg)
        seq = BenchmarkSequence(name=name, frames=list(jpeg), source=str(path))
        if need in ("camera", "both"):
            if E is None:
                warnings.warn(f"adt: {path} has no 'extrinsics_w2c'; no cameras to score, skipped", stacklevel=2)
                continue
            if E.shape != (T, 4, 4):
                raise ValueError(f"{path}: 'extrinsics_w2c' must be ({T}, 4, 4), got {E.shape}")
            seq.gt_w2c = torch.from_numpy(E)
        if need in ("depth", "both"):
            if depth is None:
                warnings.warn(f"adt: {path} has no 'depth_map'; no depth to score, skipped", stacklevel=2)
                continue
            if depth.ndim != 3 or depth.shape[0] != T:
                raise ValueError(f"{path}: 'depth_map' must be ({T}, H, W), got {depth.shape}")
            seq.depth_maps = torch.from_numpy(depth)
        out.append(seq)
    return out, missing


def read_benchmark_sequences(
    root: Path,
    dataset: str,
    need: str,
    sequences: tuple[str, ...] | None = None,
    pass_name: str = "final",
) -> tuple[list[BenchmarkSequence], list[str]]:
    """(sequences of a released folder, the requested names it lacks); ``need`` is camera / depth / both."""
    from uq4r.errors import UserError

    if dataset == "sintel":
        seqs, missing = _read_sintel(root, pass_name, sequences, need)
    elif dataset == "adt":
        seqs, missing = _read_adt(root, sequences, need)
    else:
        raise UserError(f"unknown benchmark dataset {dataset!r}; known: sintel, adt")
    if not seqs:
        raise UserError(f"{root}: no {dataset} sequence to score" + (f" (missing: {missing})" if missing else ""))
    return seqs, missing


def load_sequence_images(
    seq: BenchmarkSequence, num_frames: int | None, size: tuple[int, int] | None, max_side: int, multiple: int
) -> Tensor:
    """The first ``num_frames`` frames (all: None) as (T, 3, h, w) in [0, 1], resized for the backbone."""
    import cv2
    import torch.nn.functional as F

    from uq4r.data.video import read_image, resize_frames

    n = seq.num_frames if num_frames is None else min(int(num_frames), seq.num_frames)
    imgs = []
    for f in seq.frames[:n]:  # one decode per frame (file IO)
        if isinstance(f, Path):
            imgs.append(read_image(f))
            continue
        img = cv2.imdecode(np.frombuffer(bytes(f), dtype=np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"{seq.source}: undecodable JPEG frame")
        imgs.append(torch.from_numpy(cv2.cvtColor(img, cv2.COLOR_BGR2RGB)).permute(2, 0, 1).float() / 255.0)
    x = torch.stack(imgs)
    if size is not None:
        return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False, antialias=True).clamp(0, 1)
    return resize_frames(x, max_side, multiple)


# ----------------------------------------------------------------------------- scoring
def static_camera_trajectory_limits(gt_w2c: Tensor) -> dict[str, float]:
    """ATE / RPE of the static camera as the Sim(3) limit s -> 0 (evo raises there); gt (T, 4, 4) world-to-camera."""
    c2w = invert_extrinsics(gt_w2c.double())
    static = static_sim3_limit(torch.eye(4, dtype=torch.float64).expand_as(c2w), c2w)
    r = rpe(static, c2w, delta=1, align="none", all_pairs=True)
    return {"ate": ate(static, c2w, "none"), "rpe_trans": r["trans"], "rpe_rot": r["rot_deg"]}


def score_camera_sequence(pred_w2c: Tensor, gt_w2c: Tensor, align: str = "sim3") -> dict[str, Any]:
    """One sequence from world-to-camera (T, 4, 4) -> {"rot_deg", "trans_deg" (pairs,), "auc@k", "ate", "rpe_*"}.

    ATE / RPE are NaN (with a warning) when the alignment is degenerate, as CUT3R skips them.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # zero relative translation is scored 90 degrees
        pe = camera_pair_errors(pred_w2c, gt_w2c)
    out: dict[str, Any] = {"rot_deg": pe["rot_deg"], "trans_deg": pe["trans_deg"]}
    out.update(auc_from_errors(pe["rot_deg"], pe["trans_deg"], AUC_THRESHOLDS))
    Pc, Gc = invert_extrinsics(pred_w2c.double()), invert_extrinsics(gt_w2c.double())
    try:
        out["ate"] = ate(Pc, Gc, align)
        r = rpe(Pc, Gc, delta=1, align=align, all_pairs=True)
        out["rpe_trans"], out["rpe_rot"] = r["trans"], r["rot_deg"]
    except ValueError as e:
        warnings.warn(
            f"ATE / RPE undefined ({e}); the sequence is left out of their means", RuntimeWarning, stacklevel=2
        )
        out.update(ate=math.nan, rpe_trans=math.nan, rpe_rot=math.nan)
    return out


def _nanmean(values: list[float]) -> float:
    v = [x for x in values if math.isfinite(x)]
    return sum(v) / len(v) if v else math.nan


def aggregate_camera(per_seq: dict[str, dict[str, Any]], auc: str = "pooled") -> dict[str, float]:
    """Benchmark numbers from ``score_camera_sequence`` outputs: AUC pooled over pairs or per-sequence mean; ATE/RPE means.

    Both AUC aggregations are returned (``auc@k_pooled``, ``auc@k_per_sequence``); ``auc@k`` is the chosen one.
    """
    if auc not in ("pooled", "per_sequence"):
        raise ValueError(f"auc must be 'pooled' or 'per_sequence', got {auc!r}")
    if not per_seq:
        raise ValueError("no sequences to aggregate")
    rot = torch.cat([s["rot_deg"] for s in per_seq.values()])
    trans = torch.cat([s["trans_deg"] for s in per_seq.values()])
    pooled = auc_from_errors(rot, trans, AUC_THRESHOLDS)
    out: dict[str, float] = {}
    for k in AUC_THRESHOLDS:
        key = f"auc@{k}"
        out[f"{key}_pooled"] = pooled[key]
        out[f"{key}_per_sequence"] = _nanmean([s[key] for s in per_seq.values()])
        out[key] = out[f"{key}_{auc}"]
    for key in ("ate", "rpe_trans", "rpe_rot"):
        out[key] = _nanmean([float(s[key]) for s in per_seq.values()])
    out["num_sequences"] = float(len(per_seq))
    out["num_pairs"] = float(rot.numel())
    out["num_sequences_aligned"] = float(sum(math.isfinite(float(s["ate"])) for s in per_seq.values()))
    return out


# ----------------------------------------------------------------------------- CLI
def add_arguments(group: Any) -> None:
    """Add this benchmark's options (names prefixed ``--camera-``) to the eval parser's argument group."""
    group.add_argument("--camera-dataset", default="auto", choices=DATASETS, help="folder format (auto: detect)")
    group.add_argument(
        "--camera-auc",
        default="pooled",
        choices=("pooled", "per_sequence"),
        help="AUC over the pairs of all sequences (VGGT test_co3d.py, default) or the mean of per-sequence AUCs",
    )
    group.add_argument(
        "--camera-align",
        default="sim3",
        choices=ALIGN_MODES,
        help="trajectory alignment before ATE / RPE (default sim3: evo align + correct_scale, as CUT3R)",
    )
    group.add_argument(
        "--camera-sequences",
        default="official",
        help="'official' (Sintel: CUT3R's 14 relpose sequences; ADT: all), 'all', or a comma-separated list",
    )
    group.add_argument("--camera-pass", default="final", choices=("final", "clean"), help="Sintel image pass")


def parse_sequences(value: str, dataset: str, official: dict[str, tuple[str, ...] | None]) -> tuple[str, ...] | None:
    """'official' / 'all' / 'a,b,c' -> the requested sequence names (None = every sequence in the folder)."""
    if value == "official":
        return official.get(dataset)
    if value == "all":
        return None
    names = tuple(n.strip() for n in value.split(",") if n.strip())
    if not names:
        from uq4r.errors import UserError

        raise UserError(f"no sequence names in {value!r}")
    return names


def model_row_name(args: argparse.Namespace) -> str:
    """``trained`` when a checkpoint was given, else ``untrained`` (as the built-in ``uq4r eval`` rows)."""
    return "trained" if getattr(args, "checkpoint", None) else "untrained"


def _fmt(v: float, f: str) -> str:
    return "-" if v is None or not math.isfinite(float(v)) else f.format(float(v))


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items() if not isinstance(v, Tensor)}
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def open_benchmark(
    model: Any, args: argparse.Namespace, root: Path, dataset: str, need: str, wanted: Any, pass_name: str
) -> tuple[list[BenchmarkSequence], list[str], int, Any, str]:
    """(sequences to score, requested ones absent (a note names them), the model's patch, device, row name)."""
    seqs, missing = read_benchmark_sequences(root, dataset, need, wanted, pass_name)
    if missing:
        print(
            f"uq4r eval: note: {len(missing)} requested sequence(s) not in {root}: {', '.join(missing)}",
            file=sys.stderr,
        )
    patch = int(getattr(model.backbone, "patch_size", 14))
    return seqs, missing, patch, next(model.parameters()).device, model_row_name(args)


def run_benchmark(model: Any, model_name: str, args: argparse.Namespace, out_dir: Path) -> str:
    """Score ``model`` on the camera benchmark under ``args.data_root``; write out_dir/eval.{md,json}; return markdown."""
    root = Path(args.data_root)
    dataset = detect_dataset(root, args.camera_dataset, args.camera_pass)
    wanted = parse_sequences(args.camera_sequences, dataset, {"sintel": SINTEL_CAMERA_SEQUENCES, "adt": None})
    seqs, missing, patch, device, row = open_benchmark(model, args, root, dataset, "camera", wanted, args.camera_pass)
    rows: dict[str, dict[str, dict[str, Any]]] = {row: {}}
    if not args.no_baseline:
        rows["static_camera"] = {}
    limits: dict[str, dict[str, float]] = {}
    for seq in seqs:  # one encoder pass per sequence
        images = load_sequence_images(seq, args.views, tuple(args.size) if args.size else None, args.max_side, patch)
        T = images.shape[0]
        if T < 3:
            raise ValueError(f"{seq.source}: {T} frame(s); camera AUC / ATE / RPE need at least 3")
        assert seq.gt_w2c is not None  # read with need="camera"
        gt = seq.gt_w2c[:T]
        with torch.inference_mode():
            enc = model.encode(images[None].to(device=device, dtype=torch.float32))
            w2c, _ = enc.camera_matrices()
        pred = w2c[0].double().cpu()
        if not bool(torch.isfinite(pred).all()):
            raise ValueError(f"{seq.name}: the model predicted non-finite cameras")
        rows[row][seq.name] = {**score_camera_sequence(pred, gt, args.camera_align), "frames": T}
        if "static_camera" in rows:
            static = torch.eye(4, dtype=torch.float64).repeat(T, 1, 1)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # its alignment is degenerate by construction
                s = score_camera_sequence(static, gt, "none")
            limits[seq.name] = static_camera_trajectory_limits(gt)
            rows["static_camera"][seq.name] = {**s, **limits[seq.name], "frames": T}
    results = {m: aggregate_camera(per, args.camera_auc) for m, per in rows.items()}
    protocol = {
        "benchmark": "camera",
        "dataset": dataset,
        "data_root": str(root),
        "auc": args.camera_auc,
        "auc_thresholds": list(AUC_THRESHOLDS),
        "align": args.camera_align,
        "rpe": "delta 1 frame, all pairs (evo)",
        "sequences": [s.name for s in seqs],
        "missing_sequences": missing,
        "frames": args.views,
        "model": model_name,
    }
    out = {m: {dataset: r, **r} for m, r in results.items()}
    (out_dir / "eval.json").write_text(json.dumps(_jsonable(out), indent=2))
    per = {m: {n: _jsonable({k: v for k, v in s.items()}) for n, s in ps.items()} for m, ps in rows.items()}
    (out_dir / "per_sequence.json").write_text(json.dumps({"protocol": protocol, "per_sequence": per}, indent=2))
    md = _markdown(results, rows, protocol)
    (out_dir / "eval.md").write_text(md + "\n")
    return md


def _markdown(results: dict[str, dict[str, float]], rows: dict[str, dict[str, Any]], protocol: dict[str, Any]) -> str:
    ds = protocol["dataset"]
    auc = (
        "pooled over the pairs of all sequences (VGGT)" if protocol["auc"] == "pooled" else "mean of per-sequence AUCs"
    )
    lines = [
        f"## Camera pose: {ds} ({len(protocol['sequences'])} sequences)",
        "",
        f"AUC@5/@30 (fraction) {auc}; ATE, RPE_t (aligned units), RPE_r (deg) after {protocol['align']} "
        "alignment (evo, as CUT3R), mean over sequences.",
        "",
        "| Method | A5 | A30 | ATE | R_t | R_r |",
        "|---|---|---|---|---|---|",
    ]
    for m, r in results.items():
        cells = [_fmt(r["auc@5"], "{:.3f}"), _fmt(r["auc@30"], "{:.3f}")]
        cells += [_fmt(r[k], "{:.3f}") for k in ("ate", "rpe_trans", "rpe_rot")]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "AUC aggregations side by side:",
        "",
        "| Method | A5 pooled | A30 pooled | A5 per seq | A30 per seq |",
    ]
    lines.append("|---|---|---|---|---|")
    for m, r in results.items():
        keys = ("auc@5_pooled", "auc@30_pooled", "auc@5_per_sequence", "auc@30_per_sequence")
        lines.append(f"| {m} | " + " | ".join(_fmt(r[k], "{:.3f}") for k in keys) + " |")
    lines += ["", "| Sequence | frames | Method | A5 | A30 | ATE | R_t | R_r |", "|---|---|---|---|---|---|---|---|"]
    for m, per in rows.items():
        for n, s in per.items():
            cells = [_fmt(s[k], "{:.3f}") for k in ("auc@5", "auc@30", "ate", "rpe_trans", "rpe_rot")]
            lines.append(f"| {n} | {s['frames']} | {m} | " + " | ".join(cells) + " |")
    if protocol["missing_sequences"]:
        lines += ["", f"Not in the folder (not scored): {', '.join(protocol['missing_sequences'])}."]
    return "\n".join(lines)
