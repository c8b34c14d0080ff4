"""Diagnostics that tell learning from priors: depth correlation, 2D correspondence error, flow direction.

The paper's WorldTrack numbers align scale by medians, which can flatter a model that
learned nothing (a collapsed flow is blown up to the median magnitude) or punish it against
zero motion. These numbers are alignment-free and are reported beside them:

- ``depth_pearson``: Pearson correlation of predicted vs true source depth over the clip's
  valid dense pixels (scale-free; a constant or a position prior scores ~0).
- ``corr_px_median``: median 2D correspondence error in pixels over visible queries with s != t.
- ``flow_cos_t1``: mean cosine between predicted and true flow on dynamic tracks, t >= 1
  (a zero prediction scores 0; a random direction ~0).
- ``flow_epe_t1_unaligned``: mean flow end-point error on dynamic tracks, t >= 1, in metres
  (the prediction restored with the clip's recorded scale, no alignment).
- ``flow_cos_t1_lateral`` / ``flow_axial_r_t1``: the same flows split in view t's camera frame:
  the mean cosine of their image-plane (x, y) components, and the Pearson r of their
  optical-axis (z) components. Motion along the axis shows only as a change of depth, motion
  across it as 2D motion; the split tells which of the two limits the flow.
"""

from __future__ import annotations

import torch
from torch import Tensor

from uq4r.geometry import normalized_to_pixel, project, transform_points

__all__ = ["DIAGNOSTIC_KEYS", "pearson", "depth_pearson", "corr_px_errors", "flow_cos", "flow_in_views", "gt_track_uv"]

DIAGNOSTIC_KEYS = (
    "depth_pearson",
    "corr_px_median",
    "flow_cos_t1",
    "flow_epe_t1_unaligned",
    "flow_cos_t1_lateral",
    "flow_axial_r_t1",
)


def pearson(x: Tensor, y: Tensor) -> float:
    """Pearson correlation of two equally shaped tensors (flattened); NaN-free inputs -> float in [-1, 1]."""
    if x.shape != y.shape:
        raise ValueError(f"pearson: shapes differ, {tuple(x.shape)} vs {tuple(y.shape)}")
    if x.numel() < 2:
        raise ValueError("pearson needs at least two values")
    x = x.double().reshape(-1) - x.double().mean()
    y = y.double().reshape(-1) - y.double().mean()
    den = float(x.norm() * y.norm())
    if den == 0.0:
        return 0.0  # a constant prediction carries no depth ordering
    return float((x * y).sum()) / den


def depth_pearson(pred: Tensor, gt: Tensor, valid: Tensor) -> float:
    """pred, gt (T, H, W) depth, valid (T, H, W) bool -> Pearson correlation over the valid pixels."""
    if pred.shape != gt.shape or valid.shape != gt.shape:
        raise ValueError(
            f"depth_pearson: pred {tuple(pred.shape)}, gt {tuple(gt.shape)}, valid {tuple(valid.shape)} differ"
        )
    m = valid.bool() & torch.isfinite(pred) & torch.isfinite(gt)
    if int(m.sum()) < 2:
        raise ValueError("fewer than two valid depth pixels")
    return pearson(pred[m], gt[m])


def gt_track_uv(trajectories: Tensor, extrinsics: Tensor, intrinsics: Tensor, height: int, width: int) -> Tensor:
    """Track positions (T, N, 3) in the world frame, w2c (T, 4, 4), K (T, 3, 3) -> normalized uv (T, N, 2) in each view."""
    cam = transform_points(extrinsics.double(), trajectories.double())
    uv, _ = project(cam, intrinsics.double(), height, width)
    return uv


def corr_px_errors(pred_uv: Tensor, gt_uv: Tensor, mask: Tensor, height: int, width: int) -> Tensor:
    """pred/gt normalized uv (..., 2), mask (...) -> pixel distances of the masked entries (M,)."""
    d = normalized_to_pixel(pred_uv.double(), height, width) - normalized_to_pixel(gt_uv.double(), height, width)
    return d.norm(dim=-1)[mask.bool()]


def flow_cos(pred: Tensor, gt: Tensor, mask: Tensor, eps: float = 1e-12) -> float:
    """Mean cosine of pred vs gt flow (..., 3) over ``mask`` (...) where the true flow is non-zero; zero pred -> 0."""
    gn = gt.double().norm(dim=-1)
    m = mask.bool() & (gn > eps)
    if not bool(m.any()):
        raise ValueError("no moving track in the mask")
    pn = pred.double().norm(dim=-1)
    cos = (pred.double() * gt.double()).sum(-1) / (pn.clamp_min(eps) * gn.clamp_min(eps))
    return float(cos[m].mean())


def flow_in_views(flow: Tensor, extrinsics: Tensor) -> Tensor:
    """World-frame flow (T, N, 3) at times t, world-to-camera extrinsics (T, 4, 4) -> in view t's frame (T, N, 3)."""
    if flow.ndim != 3 or flow.shape[-1] != 3:
        raise ValueError(f"flow must be (T, N, 3), got {tuple(flow.shape)}")
    if extrinsics.shape != (flow.shape[0], 4, 4):
        raise ValueError(f"extrinsics must be ({flow.shape[0]}, 4, 4), got {tuple(extrinsics.shape)}")
    rot = extrinsics[:, :3, :3].to(flow.dtype)
    return torch.einsum("tij,tnj->tni", rot, flow)
