"""Evaluation metrics (WorldTrack points / scene flow, camera pose, video depth) as functions.

Each takes torch tensors or numpy arrays and returns Python floats / dicts; evaluation
(``uq4r.eval.scoring``) calls them per clip and ``uq4r.eval.aggregation`` takes the means.
Whether a reported number is better high or low is declared once, in ``uq4r.eval.directions``.

Units and conventions (chosen to match the published tables and reference code):

- ``apd`` and ``flow_tau`` are **percent** (0-100); thresholds are strict (``err < thr``).
- ``camera_auc`` and ``depth_metrics``' ``delta1`` are **fractions** in [0, 1].
- Camera pose inputs are named by convention: ``*_w2c`` world-to-camera extrinsics (AUC,
  as VGGT evaluates), ``*_c2w`` camera-to-world poses (ATE / RPE, as evo evaluates).
- All arithmetic is float64.
- Bad input raises ``ValueError`` naming the problem: mismatched lengths or shapes,
  non-finite poses or points, non-SO(3) rotations, fewer than 3 poses for an aligned
  trajectory, empty masks.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from uq4r.geometry import invert_extrinsics
from uq4r.geometry.align import (
    _flatten_points,
    _median_scale,
    align_trajectory,
    as_tensor64,
    check_poses,
    median,
    median_scale,
)

__all__ = [
    "median_scale",
    "apd",
    "epe",
    "flow_tau",
    "worldtrack_points",
    "scene_flow_metrics",
    "camera_pair_errors",
    "auc_from_errors",
    "camera_auc",
    "ate_errors",
    "ate",
    "rpe_errors",
    "rpe",
    "camera_metrics",
    "depth_metrics",
    "VIDEO_DEPTH_ALIGN",
    "lower_median",
    "irls_scale",
    "l1_scale_shift",
    "video_depth_metrics",
]

APD_THRESHOLDS = (0.1, 0.3, 0.5, 1.0)


# ----------------------------------------------------------------------------- points
def _apd(p: Tensor, g: Tensor, thresholds: Sequence[float]) -> float:
    if len(thresholds) == 0 or any(not (float(t) > 0) for t in thresholds):
        raise ValueError(f"thresholds must be a non-empty list of positive numbers, got {thresholds}")
    err = (p - g).norm(dim=-1)
    thr = err.new_tensor([float(t) for t in thresholds])
    return float((err[None, :] < thr[:, None]).to(torch.float64).mean()) * 100.0


def _epe(p: Tensor, g: Tensor) -> float:
    return float((p - g).norm(dim=-1).mean())


def apd(pred: Any, gt: Any, thresholds: Sequence[float] = APD_THRESHOLDS, mask: Any | None = None) -> float:
    """Percent of points (..., 3) with ||pred - gt|| < thr, averaged over thresholds (metres); mask (...)."""
    p, g = _flatten_points(pred, gt, mask)
    return _apd(p, g, thresholds)


def epe(pred: Any, gt: Any, mask: Any | None = None) -> float:
    """Mean Euclidean error of points or flow vectors (..., 3) over mask (...)."""
    p, g = _flatten_points(pred, gt, mask)
    return _epe(p, g)


def flow_tau(pred_flow: Any, gt_flow: Any, threshold: float = 0.1, mask: Any | None = None) -> float:
    """Percent of scene-flow vectors (..., 3) whose end-point error is < threshold (metres); mask (...)."""
    p, g = _flatten_points(pred_flow, gt_flow, mask)
    return _apd(p, g, (threshold,))


def _broadcast_mask(mask: Any | None, shape: torch.Size, device: torch.device, name: str) -> Tensor | None:
    if mask is None:
        return None
    m = as_tensor64(mask, name).to(device) != 0
    try:
        return torch.broadcast_to(m, shape)
    except RuntimeError as err:
        raise ValueError(f"{name} of shape {tuple(m.shape)} does not broadcast to points {tuple(shape)}") from err


def worldtrack_points(
    pred: Any,
    gt: Any,
    valid: Any | None = None,
    dynamic: Any | None = None,
    thresholds: Sequence[float] = APD_THRESHOLDS,
) -> dict[str, float]:
    """WorldTrack dynamic points of one sequence: pred/gt (..., 3) in the view-0 frame, valid/dynamic (...) broadcastable.

    The scale ``median ||gt|| / median ||pred||`` is fitted on all valid points (occluded
    included), APD/EPE computed after scaling; with ``dynamic`` the scale is re-fitted on
    the dynamic subset and ``apd_dynamic``/``epe_dynamic`` added (ValueError if empty).
    Returns {"apd", "epe", "scale"[, "apd_dynamic", "epe_dynamic", "scale_dynamic"]}.
    """
    p_all = as_tensor64(pred, "pred")
    shape = p_all.shape[:-1] if p_all.ndim >= 1 else p_all.shape
    v = _broadcast_mask(valid, shape, p_all.device, "valid")
    p, g = _flatten_points(p_all, gt, v)
    s = _median_scale(p, g)
    out = {"apd": _apd(s * p, g, thresholds), "epe": _epe(s * p, g), "scale": s}
    if dynamic is not None:
        d = _broadcast_mask(dynamic, shape, p_all.device, "dynamic")
        assert d is not None  # a given mask broadcasts to a tensor
        d = d if v is None else d & v
        if not bool(d.any()):
            raise ValueError("the dynamic subset is empty (all points static or invalid)")
        pd, gd = _flatten_points(p_all, gt, d)
        sd = _median_scale(pd, gd)
        out.update(apd_dynamic=_apd(sd * pd, gd, thresholds), epe_dynamic=_epe(sd * pd, gd), scale_dynamic=sd)
    return out


def scene_flow_metrics(
    pred_flow: Any, gt_flow: Any, valid: Any | None = None, threshold: float = 0.1
) -> dict[str, float]:
    """WorldTrack scene flow of one sequence, flows (..., 3): median-scale the flow vectors, then tau (%) and EPE.

    Returns {"tau", "epe", "scale"}.
    """
    p, g = _flatten_points(pred_flow, gt_flow, valid)
    s = _median_scale(p, g)
    return {"tau": _apd(s * p, g, (threshold,)), "epe": _epe(s * p, g), "scale": s}


# ----------------------------------------------------------------------------- camera
def _rotation_angle_deg(R: Tensor) -> Tensor:
    """Geodesic angle of rotations (..., 3, 3) in degrees; atan2 keeps small angles accurate."""
    cos = (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0) * 0.5
    w = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], dim=-1)
    sin = 0.5 * w.norm(dim=-1)
    return torch.rad2deg(torch.atan2(sin, cos))


def _pair_errors(P: Tensor, G: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    n = P.shape[0]
    i, j = torch.triu_indices(n, n, offset=1, device=P.device)
    # Relative pose T_i @ inv(T_j) of world-to-camera extrinsics: camera j -> camera i.
    rel_p = P[i] @ invert_extrinsics(P[j])
    rel_g = G[i] @ invert_extrinsics(G[j])
    rot = _rotation_angle_deg(rel_g[:, :3, :3].transpose(-1, -2) @ rel_p[:, :3, :3])
    a, b = rel_g[:, :3, 3], rel_p[:, :3, 3]
    cross = torch.linalg.cross(a, b).norm(dim=-1)
    dot = (a * b).sum(dim=-1).abs()
    trans = torch.rad2deg(torch.atan2(cross, dot))
    zero = (a.norm(dim=-1) == 0) | (b.norm(dim=-1) == 0)
    if bool(zero.any()):
        # No direction to compare: score it as the worst sign-ambiguous angle (VGGT's
        # normalisation also ends at 90 degrees there) rather than a free 0.
        warnings.warn(
            f"{int(zero.sum())} camera pair(s) have zero relative translation; scored as 90 degrees",
            RuntimeWarning,
            stacklevel=2,
        )
        trans = torch.where(zero, torch.full_like(trans, 90.0), trans)
    return i, j, rot, trans


def _check_w2c_pair(pred_w2c: Any, gt_w2c: Any) -> tuple[Tensor, Tensor]:
    P = check_poses(pred_w2c, "pred_w2c", min_poses=2)
    G = check_poses(gt_w2c, "gt_w2c", min_poses=2).to(P.device)
    if P.shape[0] != G.shape[0]:
        raise ValueError(f"pred_w2c and gt_w2c must have the same number of views, got {P.shape[0]} and {G.shape[0]}")
    return P, G


def camera_pair_errors(pred_w2c: Any, gt_w2c: Any) -> dict[str, Tensor]:
    """All i<j view pairs of world-to-camera extrinsics (N, 4|3, 4) -> {"i", "j", "rot_deg", "trans_deg"} (N(N-1)/2,).

    ``rot_deg``: geodesic angle between relative rotations; ``trans_deg``: angle between
    relative translation directions, sign-ambiguous (in [0, 90]), as VGGT's evaluation.
    """
    P, G = _check_w2c_pair(pred_w2c, gt_w2c)
    i, j, rot, trans = _pair_errors(P, G)
    return {"i": i, "j": j, "rot_deg": rot, "trans_deg": trans}


def _check_thresholds(thresholds: Sequence[int]) -> list[int]:
    out = []
    for t in thresholds:
        if float(t) != int(t) or int(t) < 1:
            raise ValueError(f"AUC thresholds are whole degrees >= 1 (1-degree bins), got {t!r}")
        out.append(int(t))
    if not out:
        raise ValueError("at least one AUC threshold is needed")
    return out


def _auc(max_err: Tensor, threshold: int) -> float:
    # np.histogram(bins=0..thr) + cumsum: bin k counts err < k, the last bin is closed (<= thr).
    edges = torch.arange(1, threshold + 1, dtype=max_err.dtype, device=max_err.device)
    below = max_err[None, :] < edges[:, None]
    below[-1] = max_err <= threshold
    return float(below.to(torch.float64).mean(dim=1).mean())


def auc_from_errors(rot_deg: Any, trans_deg: Any, thresholds: Sequence[int] = (5, 30)) -> dict[str, float]:
    """AUC from per-pair errors (P,) in degrees: mean of the 1-degree cumulative histogram of max(rot, trans)."""
    r = as_tensor64(rot_deg, "rot_deg").reshape(-1)
    t = as_tensor64(trans_deg, "trans_deg").reshape(-1).to(r.device)
    if r.shape != t.shape or r.numel() == 0:
        raise ValueError(f"rot_deg and trans_deg must be non-empty with equal length, got {r.numel()} and {t.numel()}")
    e = torch.maximum(r, t)
    if not bool(torch.isfinite(e).all()):
        raise ValueError("pair errors contain non-finite values")
    return {f"auc@{k}": _auc(e, k) for k in _check_thresholds(thresholds)}


def camera_auc(pred_w2c: Any, gt_w2c: Any, thresholds: Sequence[int] = (5, 30)) -> dict[str, float]:
    """AUC@k (fractions) over all i<j pairs of world-to-camera extrinsics (N, 4|3, 4) -> {"auc@5": ..., "auc@30": ...}."""
    ks = _check_thresholds(thresholds)
    P, G = _check_w2c_pair(pred_w2c, gt_w2c)
    _, _, rot, trans = _pair_errors(P, G)
    e = torch.maximum(rot, trans)
    return {f"auc@{k}": _auc(e, k) for k in ks}


def _check_c2w_pair(pred_c2w: Any, gt_c2w: Any, align: str) -> tuple[Tensor, Tensor]:
    G = check_poses(gt_c2w, "gt_c2w")
    P, _ = align_trajectory(pred_c2w, G, align)
    return P, G.to(P.device)


def ate_errors(pred_c2w: Any, gt_c2w: Any, align: str = "sim3") -> Tensor:
    """Per-pose translation error (N,) after Umeyama alignment of camera-to-world poses (N, 4|3, 4) (evo's APE)."""
    P, G = _check_c2w_pair(pred_c2w, gt_c2w, align)
    return (P[:, :3, 3] - G[:, :3, 3]).norm(dim=-1)


def ate(pred_c2w: Any, gt_c2w: Any, align: str = "sim3") -> float:
    """ATE: RMSE of camera-centre error after ``sim3``/``se3``/``scale``/``none`` alignment; poses (N, 4|3, 4) c2w."""
    e = ate_errors(pred_c2w, gt_c2w, align)
    return float(torch.sqrt((e**2).mean()))


def _pairs_by_path(P: Tensor, delta: float) -> tuple[Tensor, Tensor]:
    # evo's consecutive path pairs: the path length restarts from zero at each selected pose,
    # so the order of additions must be the same sequential one to pick identical poses.
    steps = (P[1:, :3, 3] - P[:-1, :3, 3]).norm(dim=-1).tolist()
    ids = [0]
    acc = 0.0
    for k, step in enumerate(steps, start=1):
        acc += step
        if acc >= delta:
            ids.append(k)
            acc = 0.0
    idx = torch.tensor(ids, dtype=torch.long, device=P.device)
    return idx[:-1], idx[1:]


def rpe_errors(
    pred_c2w: Any,
    gt_c2w: Any,
    delta: float = 1,
    align: str = "sim3",
    delta_unit: str = "frames",
    all_pairs: bool = False,
) -> dict[str, Tensor]:
    """Relative pose errors of camera-to-world poses (N, 4|3, 4) -> {"i", "j", "trans", "rot_deg"} (pairs,).

    Pairs follow evo: ``frames`` with ``all_pairs=False`` takes (0, d), (d, 2d), ...; with
    ``all_pairs=True`` every (i, i+d). ``m`` takes consecutive pairs whose path length on
    the (aligned) estimate reaches ``delta`` metres. The error pose is
    ``inv(inv(G_i) G_j) @ inv(P_i) P_j``; translation norm and rotation angle in degrees.
    """
    if delta_unit not in ("frames", "m"):
        raise ValueError(f"delta_unit must be 'frames' or 'm', got {delta_unit!r}")
    P, G = _check_c2w_pair(pred_c2w, gt_c2w, align)
    n = P.shape[0]
    if n < 2:
        raise ValueError(f"RPE needs at least 2 poses, got {n}")
    if delta_unit == "frames":
        if float(delta) != int(delta) or int(delta) < 1:
            raise ValueError(f"delta in frames must be a positive integer, got {delta!r}")
        d = int(delta)
        i = torch.arange(0, n - d, device=P.device) if all_pairs else torch.arange(0, n, d, device=P.device)[:-1]
        j = i + d
    else:
        if all_pairs:
            raise ValueError("all_pairs is only supported with delta_unit='frames'")
        if not float(delta) > 0:
            raise ValueError(f"delta in metres must be positive, got {delta!r}")
        i, j = _pairs_by_path(P, float(delta))
    if i.numel() == 0:
        raise ValueError(f"delta = {delta} ({delta_unit}) selects no pose pairs among {n} poses")
    # Closed-form rigid inverses (R^T, -R^T t), as evo and VGGT use: stored poses are only
    # orthonormal to ~1e-7, and a general 4x4 inverse would differ from them at that level.
    rel_g = invert_extrinsics(G[i]) @ G[j]
    rel_p = invert_extrinsics(P[i]) @ P[j]
    E = invert_extrinsics(rel_g) @ rel_p
    return {"i": i, "j": j, "trans": E[:, :3, 3].norm(dim=-1), "rot_deg": _rotation_angle_deg(E[:, :3, :3])}


def rpe(
    pred_c2w: Any,
    gt_c2w: Any,
    delta: float = 1,
    align: str = "sim3",
    delta_unit: str = "frames",
    all_pairs: bool = False,
) -> dict[str, float]:
    """RPE RMSE of camera-to-world poses (N, 4|3, 4) -> {"trans": metres (aligned units), "rot_deg": degrees}."""
    e = rpe_errors(pred_c2w, gt_c2w, delta, align, delta_unit, all_pairs)
    return {
        "trans": float(torch.sqrt((e["trans"] ** 2).mean())),
        "rot_deg": float(torch.sqrt((e["rot_deg"] ** 2).mean())),
    }


def camera_metrics(
    pred_w2c: Any,
    gt_w2c: Any,
    thresholds: Sequence[int] = (5, 30),
    align: str = "sim3",
    delta: int = 1,
) -> dict[str, float]:
    """All camera numbers of one sequence from world-to-camera extrinsics (N, 4|3, 4).

    Returns {"auc@k"..., "ate", "rpe_trans", "rpe_rot"}; ATE/RPE invert to camera-to-world
    and use ``align`` (needs N >= 3 unless ``align='none'``) with consecutive pairs.
    """
    P, G = _check_w2c_pair(pred_w2c, gt_w2c)
    out = camera_auc(P, G, thresholds)
    Pc, Gc = invert_extrinsics(P), invert_extrinsics(G)
    out["ate"] = ate(Pc, Gc, align)
    r = rpe(Pc, Gc, delta=delta, align=align)
    out["rpe_trans"], out["rpe_rot"] = r["trans"], r["rot_deg"]
    return out


# ----------------------------------------------------------------------------- depth
DEPTH_ALIGN = ("median", "scale_shift", "none")


def _depth_pair(pred: Any, gt: Any, mask: Any | None, max_depth: float | None) -> tuple[Tensor, Tensor, Tensor]:
    """Depth maps as float64 of one shape -> (pred, gt, valid): finite 0 < gt (< max_depth), and mask."""
    p = as_tensor64(pred, "pred")
    g = as_tensor64(gt, "gt").to(p.device)
    if p.shape != g.shape:
        raise ValueError(f"pred and gt depth must have equal shapes, got {tuple(p.shape)} and {tuple(g.shape)}")
    valid = torch.isfinite(g) & (g > 0)
    if max_depth is not None:
        valid &= g < float(max_depth)
    if mask is not None:
        m = as_tensor64(mask, "mask").to(p.device)
        if m.shape != p.shape:
            raise ValueError(f"mask must have the depth shape {tuple(p.shape)}, got {tuple(m.shape)}")
        valid &= m != 0
    return p, g, valid


def depth_metrics(
    pred: Any,
    gt: Any,
    mask: Any | None = None,
    align: str = "median",
    max_depth: float | None = None,
) -> dict[str, float]:
    """Video depth of one sequence, depth maps (T, H, W) (any equal shapes), pooled over frames.

    Valid pixels: ``mask`` and finite ``0 < gt`` (``gt < max_depth`` when given). Alignment on
    the valid pixels: ``median`` (s = median gt / median pred), ``scale_shift`` (least
    squares s, t in depth), ``none``. A non-positive aligned prediction never counts as a
    delta inlier. Returns {"abs_rel", "delta1", "scale", "shift"} (delta1 a fraction).
    """
    if align not in DEPTH_ALIGN:
        raise ValueError(f"align must be one of {DEPTH_ALIGN}, got {align!r}")
    p, g, valid = _depth_pair(pred, gt, mask, max_depth)
    if not bool(valid.any()):
        raise ValueError("no valid depth pixels (check mask, max_depth and gt > 0)")
    p, g = p[valid], g[valid]
    if not bool(torch.isfinite(p).all()):
        raise ValueError("predicted depth has non-finite values at valid pixels")
    scale, shift = 1.0, 0.0
    if align == "median":
        den = float(median(p))
        if den <= 0:
            raise ValueError("median predicted depth is not positive: median alignment is undefined")
        scale = float(median(g)) / den
    elif align == "scale_shift":
        pc = p - p.mean()
        var = float((pc**2).sum())
        if var <= 0:
            raise ValueError("predicted depth is constant: scale-and-shift alignment is undefined")
        scale = float((pc * (g - g.mean())).sum()) / var
        shift = float(g.mean() - scale * p.mean())
    p = scale * p + shift
    abs_rel = float(((p - g).abs() / g).mean())
    ratio = torch.where(
        p > 0, torch.maximum(p / g, g / p.clamp_min(torch.finfo(p.dtype).tiny)), torch.full_like(p, math.inf)
    )
    return {
        "abs_rel": abs_rel,
        "delta1": float((ratio < 1.25).to(torch.float64).mean()),
        "scale": scale,
        "shift": shift,
    }


# ----------------------------------------------------------------------------- video depth, CUT3R's evaluator
# CUT3R/CUT3R eval/video_depth/tools.py ``depth_evaluation`` (used by eval/video_depth/eval_depth.py) decides
# these: validity gt > 0 (and gt < max_depth), one alignment per sequence over all its frames, a clamp of the
# aligned depth, AbsRel before and delta after a 1e-5 floor, and per-sequence results weighted by valid pixels.
VIDEO_DEPTH_ALIGN = ("median", "scale", "scale&shift", "metric")


def lower_median(x: Any) -> Tensor:
    """Median of values (M,) as ``torch.median`` takes it: the lower of the two middle values for even M -> scalar."""
    t = as_tensor64(x, "x").reshape(-1)
    if t.numel() == 0:
        raise ValueError("lower_median needs at least one value")
    return torch.kthvalue(t, (t.numel() + 1) // 2).values


def irls_scale(pred: Any, gt: Any, iterations: int = 10, eps: float = 1e-8, min_scale: float = 1e-3) -> float:
    """CUT3R's ``scale`` alignment of depths (M,): s minimizing sum |s p - g| by reweighted least squares.

    Starts at mean(gt) / mean(pred); each step weights pixels by 1 / (|s p - g| + eps) and
    solves the weighted least squares for s (a Weiszfeld-style L1 fit); the result is clamped
    to >= min_scale. A fixed number of steps, not a converged L1 minimum.
    """
    p = as_tensor64(pred, "pred").reshape(-1)
    g = as_tensor64(gt, "gt").reshape(-1).to(p.device)
    if p.shape != g.shape or p.numel() == 0:
        raise ValueError(f"pred and gt must be non-empty with equal sizes, got {p.numel()} and {g.numel()}")
    den = p.mean()
    if float(den) == 0.0:
        raise ValueError("mean predicted depth is zero: the scale alignment is undefined")
    s = g.mean() / den
    for _ in range(int(iterations)):  # steps of the fit, each vectorized over all pixels
        w = 1.0 / ((s * p - g).abs() + eps)
        s = (w * p * g).sum() / (w * p * p).sum()
    return float(s.clamp_min(min_scale))


def l1_scale_shift(
    pred: Any,
    gt: Any,
    scale_init: float,
    shift_init: float = 0.0,
    lr: float = 1e-4,
    max_iters: int = 1000,
    tol: float = 1e-6,
) -> tuple[float, float]:
    """CUT3R's ``scale&shift`` alignment (``align_with_lad2``) of depths (M,) -> (s, t).

    Adam (learning rate ``lr``, default betas) on the L1 loss sum |s p + t - g| from
    (scale_init, shift_init), at most ``max_iters`` steps, stopping once the loss changed by
    less than ``tol`` between two steps. With lr = 1e-4 each step moves s and t by about 1e-4,
    so after 1000 steps they lie within ~0.1 of the start: close to the initial median scale,
    not a converged L1 fit.
    """
    p0 = as_tensor64(pred, "pred").reshape(-1)
    g0 = as_tensor64(gt, "gt").reshape(-1).to(p0.device)
    if p0.shape != g0.shape or p0.numel() == 0:
        raise ValueError(f"pred and gt must be non-empty with equal sizes, got {p0.numel()} and {g0.numel()}")
    # callers may run under inference_mode; the fit needs autograd on ordinary tensors
    with torch.inference_mode(False), torch.enable_grad():
        p, g = p0.clone(), g0.clone()
        s = torch.tensor([float(scale_init)], dtype=p.dtype, device=p.device, requires_grad=True)
        t = torch.tensor([float(shift_init)], dtype=p.dtype, device=p.device, requires_grad=True)
        opt = torch.optim.Adam([s, t], lr=float(lr))
        prev: float | None = None
        for _ in range(int(max_iters)):  # optimizer steps, each vectorized over all pixels
            opt.zero_grad()
            loss = (s * p + t - g).abs().sum()
            loss.backward()
            opt.step()
            cur = float(loss.detach())
            if prev is not None and abs(prev - cur) < tol:
                break
            prev = cur
        return float(s.detach()), float(t.detach())


def video_depth_metrics(
    pred: Any,
    gt: Any,
    align: str = "scale",
    max_depth: float | None = 70.0,
    post_clip_max: float | None = None,
    mask: Any | None = None,
) -> dict[str, float]:
    """One sequence's video depth as CUT3R's ``depth_evaluation``; depth maps (T, H, W) (any equal shapes).

    Valid pixels: finite ``gt > 0``, ``gt < max_depth`` when given, and ``mask``. One alignment
    over all valid pixels of the sequence: ``median`` (s = median gt / median pred, torch's
    lower-middle median), ``scale`` (``irls_scale``), ``scale&shift`` (``l1_scale_shift`` from
    the median scale, shift 0), ``metric`` (none). The aligned depth is clamped to
    <= ``post_clip_max``; AbsRel = mean |p - g| / g; delta1 = fraction of max(p/g, g/p) < 1.25
    with p floored at 1e-5 first. Returns {"abs_rel", "delta1", "scale", "shift", "valid_pixels"}.
    """
    if align not in VIDEO_DEPTH_ALIGN:
        raise ValueError(f"align must be one of {VIDEO_DEPTH_ALIGN}, got {align!r}")
    p, g, valid = _depth_pair(pred, gt, mask, max_depth)
    n = int(valid.sum())
    if n == 0:
        raise ValueError("no valid depth pixels (check mask, max_depth and gt > 0)")
    p, g = p[valid], g[valid]
    if not bool(torch.isfinite(p).all()):
        raise ValueError("predicted depth has non-finite values at valid pixels")
    scale, shift = 1.0, 0.0
    if align in ("median", "scale&shift"):
        den = float(lower_median(p))
        if den <= 0:
            raise ValueError(f"median predicted depth is {den}, not positive: {align} alignment is undefined")
        scale = float(lower_median(g)) / den
        if align == "scale&shift":
            scale, shift = l1_scale_shift(p, g, scale)
    elif align == "scale":
        scale = irls_scale(p, g)
    p = scale * p + shift
    if post_clip_max is not None:
        p = p.clamp_max(float(post_clip_max))
    abs_rel = float(((p - g).abs() / g).mean())
    pf = p.clamp_min(1e-5)
    ratio = torch.maximum(pf / g, g / pf)
    return {
        "abs_rel": abs_rel,
        "delta1": float((ratio < 1.25).to(torch.float64).mean()),
        "scale": scale,
        "shift": shift,
        "valid_pixels": float(n),
    }
