"""Alignment used before metrics: Umeyama Sim(3)/SE(3) for trajectories, median scale for points.

Conventions
-----------
- Trajectories here are **camera-to-world** poses ``(N, 4, 4)`` or ``(N, 3, 4)`` (the
  camera centre is the translation column), as evo and the MonST3R/CUT3R/pi3 video-pose
  evaluations use them. World-to-camera extrinsics must be inverted first
  (``uq4r.geometry.invert_extrinsics``).
- Everything is computed in float64 on the input's device; numpy arrays become CPU tensors.
- Umeyama follows the paper's equations (Umeyama 1991, eqs. 34-43) exactly as evo does:
  the *estimate* is mapped onto the *reference*, ``p' = s R p + t``, and a covariance of
  rank < 2 is refused (collinear or fewer than 3 camera centres).
- ``median_scale`` is WorldTrack's global scale: ``median ||gt|| / median ||pred||`` over
  all pooled points of one sequence (norms from the view-0 origin). The median of an
  even count is the mean of the two middle values (numpy's convention).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "as_tensor64",
    "static_sim3_limit",
    "check_poses",
    "median",
    "median_scale",
    "umeyama",
    "align_trajectory",
]

ALIGN_MODES = ("sim3", "se3", "scale", "none")


def as_tensor64(x: Any, name: str) -> Tensor:
    """Torch tensor or numpy array (any shape) -> float64 tensor on the same device."""
    if isinstance(x, Tensor):
        return x.detach().to(torch.float64)
    if isinstance(x, np.ndarray) or isinstance(x, (list, tuple)):
        return torch.as_tensor(np.asarray(x, dtype=np.float64))
    raise TypeError(f"{name} must be a torch.Tensor or numpy.ndarray, got {type(x).__name__}")


def check_poses(poses: Any, name: str, min_poses: int = 1, orth_tol: float = 1e-4) -> Tensor:
    """Validate poses (N, 4, 4) or (N, 3, 4) -> float64 (N, 4, 4); raises ValueError naming the problem."""
    T = as_tensor64(poses, name)
    if T.ndim != 3 or T.shape[-1] != 4 or T.shape[-2] not in (3, 4):
        raise ValueError(f"{name} must be (N, 4, 4) or (N, 3, 4) poses, got shape {tuple(T.shape)}")
    if T.shape[0] < min_poses:
        raise ValueError(f"{name} needs at least {min_poses} poses, got {T.shape[0]}")
    finite = torch.isfinite(T).flatten(1).all(dim=1)
    if not bool(finite.all()):
        bad = torch.nonzero(~finite).flatten()[:5].tolist()
        raise ValueError(f"{name} has non-finite values in pose(s) {bad}")
    if T.shape[-2] == 3:
        bottom = T.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(T.shape[0], 1, 4)
        T = torch.cat([T, bottom], dim=1)
    else:
        # A transposed matrix (translation in the bottom row) is the usual mistake here.
        bottom_err = (T[:, 3] - T.new_tensor([0.0, 0.0, 0.0, 1.0])).abs().amax(dim=1)
        if bool((bottom_err > 1e-6).any()):
            i = int(torch.argmax(bottom_err))
            raise ValueError(f"{name}[{i}] bottom row is {T[i, 3].tolist()}, expected [0, 0, 0, 1] (transposed?)")
    R = T[:, :3, :3]
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    orth_err = (R.transpose(-1, -2) @ R - eye).abs().flatten(1).amax(dim=1)
    det = torch.linalg.det(R)
    bad = (orth_err > orth_tol) | (det <= 0)
    if bool(bad.any()):
        i = int(torch.nonzero(bad).flatten()[0])
        raise ValueError(
            f"{name}[{i}] rotation is not in SO(3) (max |R^T R - I| = {float(orth_err[i]):.2e}, det = {float(det[i]):.4f})"
        )
    return T


def median(x: Tensor) -> Tensor:
    """Median of a 1-D tensor (M,) -> scalar; mean of the two middle values for even M (numpy's convention)."""
    if x.ndim != 1 or x.numel() == 0:
        raise ValueError(f"median needs a non-empty 1-D tensor, got shape {tuple(x.shape)}")
    m = x.numel()
    lo = torch.kthvalue(x, (m + 1) // 2).values
    if m % 2 == 1:
        return lo
    hi = torch.kthvalue(x, m // 2 + 1).values
    return 0.5 * (lo + hi)


def _flatten_points(pred: Any, gt: Any, mask: Any | None) -> tuple[Tensor, Tensor]:
    """pred, gt (..., 3) and mask (...) -> selected points (M, 3) each, M >= 1."""
    p = as_tensor64(pred, "pred")
    g = as_tensor64(gt, "gt").to(p.device)
    if p.shape != g.shape or p.ndim < 1 or p.shape[-1] != 3:
        raise ValueError(
            f"pred and gt must both be (..., 3) with equal shapes, got {tuple(p.shape)} and {tuple(g.shape)}"
        )
    p = p.reshape(-1, 3)
    g = g.reshape(-1, 3)
    if mask is not None:
        m = as_tensor64(mask, "mask").to(p.device)
        if m.numel() != p.shape[0]:
            raise ValueError(f"mask must have {p.shape[0]} entries (one per point), got shape {tuple(m.shape)}")
        m = m.reshape(-1) != 0
        p, g = p[m], g[m]
    if p.shape[0] == 0:
        raise ValueError("no points selected (empty input or empty mask)")
    if not bool(torch.isfinite(p).all() and torch.isfinite(g).all()):
        raise ValueError("pred or gt has non-finite values among the selected points")
    return p, g


def median_scale(pred: Any, gt: Any, mask: Any | None = None) -> float:
    """WorldTrack global scale: median ||gt|| / median ||pred|| over points (..., 3) selected by mask (...)."""
    p, g = _flatten_points(pred, gt, mask)
    return _median_scale(p, g)


def _median_scale(p: Tensor, g: Tensor) -> float:
    den = float(median(p.norm(dim=-1)))
    if den <= 0.0:
        raise ValueError("median predicted norm is zero: the scale alignment is undefined")
    return float(median(g.norm(dim=-1))) / den


def umeyama(src: Any, dst: Any, with_scale: bool = True) -> tuple[Tensor, Tensor, float]:
    """Least-squares ``dst ~ s R src + t`` for points (N, 3) -> R (3, 3), t (3,), s (1.0 unless with_scale)."""
    x = as_tensor64(src, "src")
    y = as_tensor64(dst, "dst").to(x.device)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"src and dst must both be (N, 3) with equal N, got {tuple(x.shape)} and {tuple(y.shape)}")
    n = x.shape[0]
    if n < 3:
        raise ValueError(f"Umeyama alignment needs at least 3 points, got {n}")
    mx, my = x.mean(dim=0), y.mean(dim=0)
    xc, yc = x - mx, y - my
    sigma_x = (xc**2).sum() / n
    cov = yc.T @ xc / n
    U, d, Vh = torch.linalg.svd(cov)
    # Same rank test as evo: two independent directions are needed to fix a rotation.
    if int((d > torch.finfo(d.dtype).eps).sum()) < 2:
        raise ValueError("degenerate trajectory (collinear or coincident points): Umeyama alignment is not possible")
    S = torch.eye(3, dtype=x.dtype, device=x.device)
    if float(torch.linalg.det(U) * torch.linalg.det(Vh)) < 0.0:
        S[2, 2] = -1.0
    R = U @ S @ Vh
    s = float((d * torch.diagonal(S)).sum() / sigma_x) if with_scale else 1.0
    t = my - s * (R @ mx)
    return R, t, s


def align_trajectory(pred_c2w: Any, gt_c2w: Any, align: str = "sim3") -> tuple[Tensor, dict[str, Any]]:
    """Align predicted camera-to-world poses (N, 4|3, 4) onto gt -> aligned (N, 4, 4) float64 and {R, t, s}.

    ``sim3``/``se3``: Umeyama on camera centres (with/without scale), applied as evo does
    (positions scaled by s, then every pose left-multiplied by [R | t]). ``scale``: only the
    Umeyama scale (evo's ``correct_only_scale``). ``none``: unchanged.
    """
    if align not in ALIGN_MODES:
        raise ValueError(f"align must be one of {ALIGN_MODES}, got {align!r}")
    P = check_poses(pred_c2w, "pred_c2w", min_poses=3 if align != "none" else 1)
    G = check_poses(gt_c2w, "gt_c2w").to(P.device)
    if P.shape[0] != G.shape[0]:
        raise ValueError(f"pred_c2w and gt_c2w must have the same number of poses, got {P.shape[0]} and {G.shape[0]}")
    eye = torch.eye(3, dtype=P.dtype, device=P.device)
    if align == "none":
        return P.clone(), {"R": eye, "t": torch.zeros(3, dtype=P.dtype, device=P.device), "s": 1.0}
    R, t, s = umeyama(P[:, :3, 3], G[:, :3, 3], with_scale=align in ("sim3", "scale"))
    out = P.clone()
    if align == "scale":
        out[:, :3, 3] = s * P[:, :3, 3]
        return out, {"R": eye, "t": torch.zeros_like(t), "s": s}
    out[:, :3, :3] = R @ P[:, :3, :3]
    out[:, :3, 3] = s * P[:, :3, 3] @ R.T + t
    return out, {"R": R, "t": t, "s": s}


def static_sim3_limit(pred_c2w: Tensor, gt_c2w: Tensor) -> Tensor:
    """A prediction whose cameras share one centre, as Sim(3) aligns it in the limit s -> 0: (N, 4, 4) c2w.

    Umeyama is undefined for a single predicted centre (evo raises); the optimum's limit puts every
    camera at the ground truth's centroid with its own rotation, so ATE / RPE follow with ``align="none"``.
    """
    out = pred_c2w.double().clone()
    out[:, :3, 3] = gt_c2w.double()[:, :3, 3].mean(0)
    return out
