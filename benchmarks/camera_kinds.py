"""Cameras of a checkpoint per camera motion, beside the rows a camera estimate must beat.

    python benchmarks/camera_kinds.py CKPT [--pose-from-queries] [--estimator NAME ...] [--override KEY=VALUE ...]
        [--json PATH]

Held-out generator clips of the quickstart's regime (fast objects, 112 px, T = 4), one camera
motion each: 4 orbit, 4 dolly, 4 pan, 2 static (``--clips-per-kind N``: N, N, N, N / 2, the first
14 the same) (``SyntheticScene`` seeds 1,000,000 + 10,000 k for
kind k, so each kind has its own clips). Rows: ``static_camera``, ``constant_velocity``,
``pose_from_gt`` and the checkpoint's camera head (and, with ``--estimator``, the pose solvers on
its own query outputs: ``pose_from_queries``, ``pose_from_correspondence``; ``--pose-from-queries``
is ``--estimator pose_from_queries``). Columns: ``evaluate()``'s ``"<key>|<kind>"`` camera keys (AUC@30, ATE,
RPE_t, RPE_r; a dolly's collinear centres leave ATE / RPE undefined, a fixed centre leaves all of
them undefined) and, for every kind, the mean relative-rotation error over view pairs i < j (deg).
``--override`` applies config keys that leave the weights as they are to the checkpoint's model
(``model.camera_head.motion_prior=constant_velocity``: the head's poses projected onto one constant
rate per clip, after training without it).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine_info, markdown_table  # noqa: E402

from uq4r.eval.clips import synthetic_eval_clips  # noqa: E402
from uq4r.eval.evaluation import evaluate  # noqa: E402
from uq4r.eval.scoring import CAMERA_ESTIMATOR_CHOICES  # noqa: E402
from uq4r.factory import load_model  # noqa: E402

KINDS = ("orbit", "dolly", "pan", "static")
CLIPS_PER_KIND = {"orbit": 4, "dolly": 4, "pan": 4, "static": 2}
KEYS = ("auc@30", "ate", "rpe_trans", "rpe_rot")


def balanced_clips(per_kind: int = 4) -> list[dict[str, Any]]:
    """Held-out clips grouped by camera motion: ``per_kind`` orbits, dollies and pans, half as many static clips.

    Each kind draws from its own seed range, so a larger ``per_kind`` keeps the default 14 clips and adds more.
    """
    if per_kind < 2:
        raise ValueError(
            f"per_kind must be >= 2 (two or more clips per kind for the constant-velocity row), got {per_kind}"
        )
    counts = {kind: per_kind * n // CLIPS_PER_KIND["orbit"] for kind, n in CLIPS_PER_KIND.items()}
    clips: list[dict[str, Any]] = []
    for k, kind in enumerate(KINDS):
        clips += synthetic_eval_clips(
            num_clips=counts[kind],
            num_views=4,
            height=112,
            width=112,
            seed=1_000_000 + 10_000 * k,
            object_speed=(0.15, 0.4),
            camera_motion=kind,
        )
    return clips


def pair_rotation_error(pred_w2c: torch.Tensor, true_w2c: torch.Tensor) -> float:
    """World-to-camera (T, 4, 4) each -> mean angle (deg) between predicted and true relative rotations, pairs i < j."""
    if pred_w2c.shape != true_w2c.shape or pred_w2c.shape[-2:] != (4, 4):
        raise ValueError(f"poses must both be (T, 4, 4), got {tuple(pred_w2c.shape)} and {tuple(true_w2c.shape)}")
    P, G = pred_w2c[:, :3, :3].double(), true_w2c[:, :3, :3].double()
    T = P.shape[0]
    i, j = torch.triu_indices(T, T, offset=1)
    rel_p = P[j] @ P[i].transpose(-1, -2)
    rel_g = G[j] @ G[i].transpose(-1, -2)
    d = rel_p.transpose(-1, -2) @ rel_g
    cos = ((d.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    return float(torch.rad2deg(torch.acos(cos)).mean())


def rotation_errors(clips: list[dict[str, Any]], poses: list[torch.Tensor]) -> dict[str, float]:
    """Clips + predicted world-to-camera (T, 4, 4) per clip -> {"rot_err_deg|<kind>": mean over the kind's clips}."""
    out: dict[str, float] = {}
    for kind in KINDS:
        errs = [pair_rotation_error(p, c["extrinsics"]) for c, p in zip(clips, poses) if c["camera_motion"] == kind]
        out[f"rot_err_deg|{kind}"] = sum(errs) / len(errs) if errs else math.nan
    return out


def head_poses(model: torch.nn.Module, clips: list[dict[str, Any]]) -> list[torch.Tensor]:
    """The camera head's world(= view 0)-to-camera (T, 4, 4) of every clip."""
    with torch.no_grad():
        return [model.encode(c["images"][None].float()).camera_matrices()[0][0] for c in clips]


def measure(
    ckpt: Path | None,
    estimators: list[str] | tuple[str, ...] = (),
    overrides: list[str] | None = None,
    per_kind: int = 4,
) -> dict[str, dict[str, float]]:
    """Checkpoint (or None: baselines only) -> {row: {"<key>|<kind>" and pooled keys: value}}."""
    clips = balanced_clips(per_kind)
    rows: dict[str, dict[str, float]] = {}
    static = [torch.eye(4).repeat(len(c["images"]), 1, 1) for c in clips]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # NaN keys of undefined kinds are expected here
        for name in ("static_camera", "constant_velocity", "pose_from_gt"):
            rows[name] = evaluate(None, clips, predictor=name)
        rows["static_camera"].update(rotation_errors(clips, static))
        if ckpt is not None:
            model = load_model(str(ckpt), overrides=overrides or ()).eval()
            rows["camera head"] = evaluate(model, clips, depth_stride=2)
            rows["camera head"].update(rotation_errors(clips, head_poses(model, clips)))
            for name in estimators:
                rows[name] = evaluate(model, clips, depth_stride=4, camera_estimator=name)
    return rows


COLUMNS = [
    ("auc@30|orbit", "AUC@30 orbit ↑"),
    ("ate|orbit", "ATE orbit ↓"),
    ("rpe_trans|orbit", "RPE_t orbit ↓"),
    ("rpe_rot|orbit", "RPE_r orbit (deg) ↓"),
    ("auc@30|dolly", "AUC@30 dolly ↑"),
    ("rot_err_deg|orbit", "rot err orbit (deg)"),
    ("rot_err_deg|dolly", "rot err dolly (deg)"),
    ("rot_err_deg|pan", "rot err pan (deg)"),
    ("rot_err_deg|static", "rot err static (deg)"),
    ("auc@30", "AUC@30 pooled ↑"),
    ("ate", "ATE pooled ↓"),
    ("rpe_rot", "RPE_r pooled (deg) ↓"),
]


def main(argv: list[str] | None = None) -> int:
    """Print the table; write JSON with ``--json``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path, nargs="?", help="a uq4r checkpoint (omitted: the baseline rows only)")
    ap.add_argument("--pose-from-queries", action="store_true", help="add the pose solver on the model's own points")
    ap.add_argument(
        "--estimator",
        action="append",
        default=[],
        choices=[c for c in CAMERA_ESTIMATOR_CHOICES if c != "head"],
        help="add a row of this pose solver on the model's own query outputs (repeatable)",
    )
    ap.add_argument("--override", nargs="+", default=[], metavar="KEY=VALUE", help="config keys for the checkpoint")
    ap.add_argument(
        "--clips-per-kind",
        type=int,
        default=4,
        help="orbits, dollies and pans each (static: half); the default 4 gives the 14 clips of docs/cameras.md",
    )
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if args.checkpoint is not None and not args.checkpoint.is_file():
        ap.error(f"no checkpoint file {args.checkpoint}")
    estimators = list(dict.fromkeys((["pose_from_queries"] if args.pose_from_queries else []) + args.estimator))
    if args.clips_per_kind < 2:
        ap.error(f"--clips-per-kind must be >= 2, got {args.clips_per_kind}")
    rows = measure(args.checkpoint, estimators, args.override, args.clips_per_kind)
    table = [[name] + [r.get(key, math.nan) for key, _ in COLUMNS] for name, r in rows.items()]
    print(markdown_table(["row"] + [label for _, label in COLUMNS], table))
    if args.json:
        result = {
            "machine": machine_info(torch.device("cpu")),
            "checkpoint": str(args.checkpoint),
            "overrides": args.override,
            "clips_per_kind": args.clips_per_kind,
            "rows": rows,
        }
        args.json.write_text(json.dumps(result, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
