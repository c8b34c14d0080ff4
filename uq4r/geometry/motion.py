"""Derived products: motion masks from dense scene flow, frame-0 query tracks, dynamic-track subsets.

These are pure tensor functions; the model is queried by the caller (``model.query``):

- Motion masks (supplementary, "Motion Masks from Scene Flow"): decode dense grid queries
  on the consecutive pairs ``(0,1), (1,2), ..., (N-2,N-1)`` plus the single reverse pair
  ``(N-1,N-2)`` (``motion_mask_pairs``), so pair ``n`` gives the mask of source frame
  ``n``. A pixel is dynamic when ``scale * ||dP|| > 0.02`` m, ``scale`` restoring metric
  units (the recorded normalisation factor, or the median alignment at evaluation).
- Frame-0 tracks: ``frame0_track_queries`` lays out one query per (target frame, point)
  with source 0, ``tracks_from_queries`` folds the answers back to ``(T, Q, 3)``.
- WorldTrack's dynamic subset: queries whose ground-truth path length exceeds 0.01 m.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from uq4r.geometry.align import as_tensor64

__all__ = [
    "MOVING_THRESHOLD_M",
    "DYNAMIC_PATH_THRESHOLD_M",
    "motion_mask_pairs",
    "motion_masks_from_flow",
    "frame0_track_queries",
    "tracks_from_queries",
    "track_path_length",
    "dynamic_track_mask",
]

MOVING_THRESHOLD_M = 0.02
DYNAMIC_PATH_THRESHOLD_M = 0.01


def motion_mask_pairs(n_frames: int, device: torch.device | str | None = None) -> tuple[Tensor, Tensor]:
    """Source/target views (N,) each: (0,1), ..., (N-2,N-1), then the reverse (N-1,N-2); entry n is frame n's pair."""
    if int(n_frames) != n_frames or n_frames < 2:
        raise ValueError(f"motion masks need at least 2 frames, got n_frames={n_frames!r}")
    n = int(n_frames)
    s = torch.arange(n, device=device)
    t = s + 1
    t[-1] = n - 2
    return s, t


def motion_masks_from_flow(
    flow: Any,
    scale: Any = 1.0,
    threshold: float = MOVING_THRESHOLD_M,
    valid: Any | None = None,
) -> Tensor:
    """Dense scene flow (N, H, W, 3) (or (N, ..., 3)) per ``motion_mask_pairs`` -> bool motion masks (N, H, W).

    ``scale`` (scalar or (N,)) multiplies the flow into metres before the strict
    ``> threshold`` test; ``valid`` (N, H, W) marks pixels that may be dynamic at all.
    """
    f = as_tensor64(flow, "flow")
    if f.ndim < 2 or f.shape[-1] != 3:
        raise ValueError(f"flow must be (N, ..., 3), got shape {tuple(f.shape)}")
    if not bool(torch.isfinite(f).all()):
        raise ValueError("flow has non-finite values")
    s = as_tensor64(scale, "scale").to(f.device) if not isinstance(scale, (int, float)) else f.new_tensor(float(scale))
    if s.ndim > 1 or (s.ndim == 1 and s.shape[0] != f.shape[0]):
        raise ValueError(f"scale must be a scalar or one value per frame ({f.shape[0]},), got shape {tuple(s.shape)}")
    if not bool(torch.isfinite(s).all() and (s > 0).all()):
        raise ValueError(f"scale must be finite and positive, got {s.tolist()}")
    if not float(threshold) > 0:
        raise ValueError(f"threshold must be positive, got {threshold!r}")
    s = s.reshape(-1, *([1] * (f.ndim - 2))) if s.ndim == 1 else s
    mask = f.norm(dim=-1) * s > float(threshold)
    if valid is not None:
        v = as_tensor64(valid, "valid").to(f.device)
        if v.shape != mask.shape:
            raise ValueError(f"valid must have shape {tuple(mask.shape)}, got {tuple(v.shape)}")
        mask &= v != 0
    return mask


def frame0_track_queries(uv: Any, n_frames: int) -> tuple[Tensor, Tensor, Tensor]:
    """Frame-0 points uv (..., Q, 2) -> queries uv (..., T*Q, 2), s (..., T*Q) = 0, t (..., T*Q), target-frame major."""
    x = uv if isinstance(uv, Tensor) else torch.as_tensor(uv)
    if x.ndim < 2 or x.shape[-1] != 2:
        raise ValueError(f"uv must be (..., Q, 2), got shape {tuple(x.shape)}")
    if int(n_frames) != n_frames or n_frames < 1:
        raise ValueError(f"n_frames must be a positive integer, got {n_frames!r}")
    T, Q = int(n_frames), x.shape[-2]
    lead = x.shape[:-2]
    uv_q = x.unsqueeze(-3).expand(*lead, T, Q, 2).reshape(*lead, T * Q, 2)
    t = torch.arange(T, device=x.device).repeat_interleave(Q).expand(*lead, T * Q).clone()
    s = torch.zeros_like(t)
    return uv_q, s, t


def tracks_from_queries(values: Tensor, n_frames: int) -> Tensor:
    """Answers to ``frame0_track_queries`` (..., T*Q, C) -> tracks (..., T, Q, C)."""
    if values.ndim < 2 or int(n_frames) < 1 or values.shape[-2] % int(n_frames) != 0:
        raise ValueError(f"values (..., T*Q, C) with T={n_frames} expected, got shape {tuple(values.shape)}")
    T = int(n_frames)
    return values.reshape(*values.shape[:-2], T, values.shape[-2] // T, values.shape[-1])


def track_path_length(tracks: Any, valid: Any | None = None) -> Tensor:
    """Path length (Q,) of 3D tracks (T, Q, 3): sum of ||X_{t+1} - X_t|| over steps whose both ends are valid (T, Q)."""
    x = as_tensor64(tracks, "tracks")
    if x.ndim != 3 or x.shape[-1] != 3:
        raise ValueError(f"tracks must be (T, Q, 3), got shape {tuple(x.shape)}")
    steps = (x[1:] - x[:-1]).norm(dim=-1)
    if valid is not None:
        v = as_tensor64(valid, "valid").to(x.device) != 0
        if v.shape != x.shape[:2]:
            raise ValueError(f"valid must be (T, Q) = {tuple(x.shape[:2])}, got {tuple(v.shape)}")
        ok = v[1:] & v[:-1]
        steps = torch.where(ok, steps, torch.zeros_like(steps))
    else:
        ok = torch.ones_like(steps, dtype=torch.bool)
    if not bool(torch.isfinite(steps[ok]).all()):
        raise ValueError("tracks have non-finite values at valid steps")
    return steps.sum(dim=0)


def dynamic_track_mask(tracks: Any, threshold: float = DYNAMIC_PATH_THRESHOLD_M, valid: Any | None = None) -> Tensor:
    """WorldTrack dynamic subset: bool (Q,) for GT tracks (T, Q, 3) whose path length > threshold metres."""
    return track_path_length(tracks, valid) > float(threshold)
