"""The evaluation-clip contract: ``validate_eval_clip`` names the clip and the problem (table: ``uq4r.eval.protocols``)."""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

__all__ = ["TRACK_FIELDS", "clip_name", "validate_eval_clip"]

TRACK_FIELDS = ("query_uv", "trajectories", "track_valid")


def clip_name(clip: dict[str, Any], index: int) -> str:
    """How messages name a clip: its index, dataset and seed."""
    seed = f", seed {clip['seed']}" if "seed" in clip else ""
    return f"clip {index} ({clip.get('dataset', '?')}{seed})"


def validate_eval_clip(clip: dict[str, Any], index: int = 0) -> None:
    """Raise KeyError/ValueError naming the problem unless ``clip`` follows the evaluation-clip table."""
    who = clip_name(clip, index) if isinstance(clip, dict) else f"clip {index}"
    if not isinstance(clip, dict):
        raise ValueError(f"{who} must be a dict, got {type(clip).__name__}")
    missing = [k for k in ("images", "extrinsics", "intrinsics", "dataset") if k not in clip]
    if missing:
        raise KeyError(f"{who} lacks required keys {missing} (has {sorted(clip)})")
    img = clip["images"]
    if not isinstance(img, Tensor) or img.ndim != 4 or img.shape[1] != 3 or img.shape[0] < 1:
        raise ValueError(f"{who}: images must be a (T, 3, H, W) tensor, got {tuple(getattr(img, 'shape', ()))}")
    T, H, W = img.shape[0], img.shape[2], img.shape[3]
    if not bool(torch.isfinite(img).all()):
        raise ValueError(f"{who}: images contain NaN or inf")
    if not isinstance(clip["dataset"], str) or not clip["dataset"] or "/" in clip["dataset"]:
        raise ValueError(f"{who}: dataset must be a non-empty str without '/', got {clip['dataset']!r}")
    for key, shape in (("extrinsics", (T, 4, 4)), ("intrinsics", (T, 3, 3))):
        x = clip[key]
        if not isinstance(x, Tensor) or tuple(x.shape) != shape:
            raise ValueError(f"{who}: {key} must be {shape} for {T} views, got {tuple(getattr(x, 'shape', ()))}")
        if not bool(torch.isfinite(x).all()):
            bad = torch.nonzero(~torch.isfinite(x).flatten(1).all(1)).flatten()[:5].tolist()
            raise ValueError(f"{who}: {key} has non-finite values in view(s) {bad}")
    if "depth" in clip:
        for key in ("depth", "depth_valid"):
            x = clip.get(key)
            if not isinstance(x, Tensor) or tuple(x.shape) != (T, H, W):
                raise ValueError(f"{who}: {key} must be (T, H, W) = {(T, H, W)}, got {tuple(getattr(x, 'shape', ()))}")
    scale = clip.get("scale", 1.0)
    if not (math.isfinite(float(scale)) and float(scale) > 0):
        raise ValueError(f"{who}: scale must be finite and positive, got {float(scale)}")
    present = [k for k in TRACK_FIELDS if k in clip]
    if not present:
        return
    if len(present) != len(TRACK_FIELDS):
        raise KeyError(
            f"{who}: track fields come together: has {present}, lacks {sorted(set(TRACK_FIELDS) - set(present))}"
        )
    uv, tr, v = clip["query_uv"], clip["trajectories"], clip["track_valid"]
    if uv.ndim != 2 or uv.shape[-1] != 2 or uv.shape[0] < 1:
        raise ValueError(f"{who}: query_uv must be (N, 2) with N >= 1, got {tuple(uv.shape)}")
    N = uv.shape[0]
    if tuple(tr.shape) != (T, N, 3):
        raise ValueError(
            f"{who}: trajectories must be (T, N, 3) = {(T, N, 3)} (T views, N queries), got {tuple(tr.shape)}"
        )
    if tuple(v.shape) != (T, N):
        raise ValueError(f"{who}: track_valid must be (T, N) = {(T, N)}, got {tuple(v.shape)}")
    if "track_visible" in clip and tuple(clip["track_visible"].shape) != (T, N):
        raise ValueError(f"{who}: track_visible must be (T, N) = {(T, N)}, got {tuple(clip['track_visible'].shape)}")
    if not bool(torch.isfinite(uv).all()):
        raise ValueError(f"{who}: query_uv contains NaN or inf")
    if not bool(v[0].all()):
        raise ValueError(f"{who}: {int((~v[0].bool()).sum())} queries are not valid at frame 0 (the source frame)")
    if not bool(torch.isfinite(tr[v.bool()]).all()):
        raise ValueError(f"{who}: trajectories have non-finite values at valid entries")
