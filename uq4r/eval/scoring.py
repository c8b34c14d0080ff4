"""The numbers of one evaluation clip: WorldTrack points / flow, diagnostics, camera pose, video depth.

The protocol choices are written down in ``uq4r.eval.protocols``; undefined numbers are NaN with a
``RuntimeWarning`` naming the clip.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Any, cast

import torch
from torch import Tensor

from uq4r.eval import camera_baselines as cb
from uq4r.eval.camera_baselines import CAMERA_ESTIMATORS
from uq4r.eval.clips import first_frames
from uq4r.eval.diagnostics import corr_px_errors, depth_pearson, flow_cos, flow_in_views, gt_track_uv, pearson
from uq4r.eval.directions import registered_metrics
from uq4r.eval.metrics import (
    apd,
    ate,
    camera_auc,
    depth_metrics,
    epe,
    flow_tau,
    rpe,
    scene_flow_metrics,
    worldtrack_points,
)
from uq4r.eval.validation import clip_name, validate_eval_clip
from uq4r.geometry import invert_extrinsics, pixel_grid
from uq4r.geometry.align import static_sim3_limit
from uq4r.geometry.motion import DYNAMIC_PATH_THRESHOLD_M, dynamic_track_mask, frame0_track_queries, tracks_from_queries

if TYPE_CHECKING:
    from uq4r.model import UniQuery4R

__all__ = [
    "PREDICTORS",
    "CAMERA_PREDICTORS",
    "CAMERA_ESTIMATOR_CHOICES",
    "TRACK_KEYS",
    "CAMERA_KEYS",
    "DEPTH_KEYS",
    "gt_trajectory_kind",
    "evaluate_clip",
    "dense_source_depth",
]

# camera-only rows: the poses a camera head must beat, and the pose solver on ground truth (eval/camera_baselines.py)
CAMERA_PREDICTORS = ("static_camera", "constant_velocity", "pose_from_gt")
PREDICTORS = ("model", "zero_motion", "constant_depth", *CAMERA_PREDICTORS)
# where the model's cameras come from: its head, or a solver on its own query outputs
CAMERA_ESTIMATOR_CHOICES = ("head", "pose_from_queries", "pose_from_correspondence")
TRACK_KEYS = (
    "dyn_point_apd",
    "dyn_point_epe",
    "point_apd",
    "point_epe",
    "point_epe_unaligned",
    "flow_tau",
    "flow_epe",
    "flow_epe_unaligned",
    "flow_tau_t1",
    "flow_epe_t1",
)
CAMERA_KEYS = ("auc@5", "auc@30", "ate", "rpe_trans", "rpe_rot")
DEPTH_KEYS = ("depth_abs_rel", "depth_delta1", "depth_pearson")
FLOW_DIAGNOSTICS = ("flow_cos_t1", "flow_epe_t1_unaligned", "flow_cos_t1_lateral", "flow_axial_r_t1")


def _nan_dict(keys: Iterable[str]) -> dict[str, float]:
    return {k: math.nan for k in keys}


def _guarded(
    fn: Callable[[], dict[str, float]], keys: Sequence[str], who: str, what: str, stacklevel: int = 3
) -> dict[str, float]:
    """Run a metric block; a ValueError (undefined for this clip) becomes NaN with a warning."""
    try:
        return fn()
    except ValueError as err:
        warnings.warn(f"{who}: {what} undefined ({err}); reported as NaN", RuntimeWarning, stacklevel=stacklevel)
        return _nan_dict(keys)


MetricBlock = Callable[[], dict[str, float]]


def _aligned_blocks(
    pred_pts: Tensor, pred_flow: Tensor, gt: Tensor, gt_flow: Tensor, valid: Tensor, dyn: Tensor, who: str
) -> tuple[MetricBlock, MetricBlock, Callable[[Tensor, str], MetricBlock]]:
    """Point, dynamic-point and flow metric blocks of predictions up to scale (the protocol aligns them)."""

    def points() -> dict[str, float]:
        r = worldtrack_points(pred_pts, gt, valid)
        return {"point_apd": r["apd"], "point_epe": r["epe"]}

    def dyn_points() -> dict[str, float]:
        r = worldtrack_points(pred_pts, gt, valid, dyn)
        return {"dyn_point_apd": r["apd_dynamic"], "dyn_point_epe": r["epe_dynamic"]}

    def flow(mask: Tensor, suffix: str) -> MetricBlock:
        def run() -> dict[str, float]:
            if not bool(mask.any()):
                raise ValueError("no target frame t >= 1 (a single-frame clip)")
            r = scene_flow_metrics(pred_flow, gt_flow, mask)
            if r["scale"] == 0.0:
                # More than half the pooled GT flows are zero: the aligned flow collapses to 0.
                warnings.warn(
                    f"{who}: median GT flow magnitude{suffix} is 0, the median-aligned flow is all zero",
                    RuntimeWarning,
                    stacklevel=4,
                )
            return {f"flow_tau{suffix}": r["tau"], f"flow_epe{suffix}": r["epe"]}

        return run

    return points, dyn_points, flow


def _metric_frame_blocks(
    pred_pts: Tensor, pred_flow: Tensor, gt: Tensor, gt_flow: Tensor, valid: Tensor, dyn: Tensor
) -> tuple[MetricBlock, MetricBlock, Callable[[Tensor, str], MetricBlock]]:
    """Point, dynamic-point and flow metric blocks of predictions already in the clip's metric frame (no alignment)."""

    def points() -> dict[str, float]:
        return {"point_apd": apd(pred_pts, gt, mask=valid), "point_epe": epe(pred_pts, gt, mask=valid)}

    def dyn_points() -> dict[str, float]:
        if not bool((dyn & valid).any()):
            raise ValueError("the dynamic subset is empty (all points static or invalid)")
        m = dyn & valid
        return {"dyn_point_apd": apd(pred_pts, gt, mask=m), "dyn_point_epe": epe(pred_pts, gt, mask=m)}

    def flow(mask: Tensor, suffix: str) -> MetricBlock:
        def run() -> dict[str, float]:
            if not bool(mask.any()):
                raise ValueError("no target frame t >= 1 (a single-frame clip)")
            return {
                f"flow_tau{suffix}": flow_tau(pred_flow, gt_flow, mask=mask),
                f"flow_epe{suffix}": epe(pred_flow, gt_flow, mask=mask),
            }

        return run

    return points, dyn_points, flow


def _track_metrics(
    pred_pts: Tensor, pred_flow: Tensor, clip: dict[str, Any], aligned: bool, who: str
) -> dict[str, float]:
    """WorldTrack points/flow of one clip from predictions (T, N, 3) in the clip's metric frame (aligned=False) or up to scale."""
    gt = clip["trajectories"].double()
    valid = clip["track_valid"].bool()
    T = gt.shape[0]
    gt_flow = gt - gt[:1]
    flow_valid = valid & valid[:1]
    t1 = flow_valid & (torch.arange(T)[:, None] >= 1)
    dyn = dynamic_track_mask(gt, DYNAMIC_PATH_THRESHOLD_M, valid)[None].expand_as(valid)
    scale = float(clip.get("scale", 1.0))
    if aligned:
        points, dyn_points, flow = _aligned_blocks(pred_pts, pred_flow, gt, gt_flow, valid, dyn, who)
    else:
        points, dyn_points, flow = _metric_frame_blocks(pred_pts, pred_flow, gt, gt_flow, valid, dyn)
    out: dict[str, float] = {}
    out.update(_guarded(points, ("point_apd", "point_epe"), who, "point metrics"))
    out.update(_guarded(dyn_points, ("dyn_point_apd", "dyn_point_epe"), who, "dynamic-point metrics"))
    out.update(_guarded(flow(flow_valid, ""), ("flow_tau", "flow_epe"), who, "scene-flow metrics"))
    out.update(_guarded(flow(t1, "_t1"), ("flow_tau_t1", "flow_epe_t1"), who, "scene-flow metrics on t >= 1"))
    s = scale if aligned else 1.0
    out.update(
        _guarded(
            lambda: {"point_epe_unaligned": epe(pred_pts * s, gt, mask=valid)},
            ("point_epe_unaligned",),
            who,
            "unaligned point EPE",
        )
    )
    out.update(
        _guarded(
            lambda: {"flow_epe_unaligned": epe(pred_flow * s, gt_flow, mask=flow_valid)},
            ("flow_epe_unaligned",),
            who,
            "unaligned flow EPE",
        )
    )
    return out


def _diagnostics(
    pred_flow: Tensor, pred_corr: Tensor | None, clip: dict[str, Any], restore: float, who: str
) -> dict[str, float]:
    """Alignment-free diagnostics (``uq4r.eval.diagnostics``) of one clip's frame-0 tracks (T, N, ...)."""
    gt = clip["trajectories"].double()
    valid = clip["track_valid"].bool()
    T = gt.shape[0]
    t1 = valid & valid[:1] & (torch.arange(T)[:, None] >= 1)
    dyn = dynamic_track_mask(gt, DYNAMIC_PATH_THRESHOLD_M, valid)[None].expand_as(valid) & t1
    gt_flow = gt - gt[:1]
    pred = pred_flow.double() * restore
    out: dict[str, float] = {}

    def flow_diag() -> dict[str, float]:
        if not bool(dyn.any()):
            raise ValueError("no dynamic track at t >= 1")
        err = (pred - gt_flow).norm(dim=-1)[dyn]
        p_cam, g_cam = flow_in_views(pred, clip["extrinsics"]), flow_in_views(gt_flow, clip["extrinsics"])
        return {
            "flow_cos_t1": flow_cos(pred, gt_flow, dyn),
            "flow_epe_t1_unaligned": float(err.mean()),
            "flow_cos_t1_lateral": flow_cos(p_cam[..., :2], g_cam[..., :2], dyn),
            # a correlation needs two tracks; one moving track leaves only this key NaN
            "flow_axial_r_t1": pearson(p_cam[..., 2][dyn], g_cam[..., 2][dyn]) if int(dyn.sum()) >= 2 else math.nan,
        }

    out.update(_guarded(flow_diag, FLOW_DIAGNOSTICS, who, "flow diagnostics"))
    if pred_corr is not None:
        H, W = clip["images"].shape[-2:]
        vis = clip.get("track_visible", valid).bool() & valid & (torch.arange(T)[:, None] >= 1)

        def corr_diag() -> dict[str, float]:
            if not bool(vis.any()):
                raise ValueError("no visible track at t >= 1")
            gt_uv = gt_track_uv(gt, clip["extrinsics"], clip["intrinsics"], H, W)
            return {"corr_px_median": float(corr_px_errors(pred_corr, gt_uv, vis, H, W).median())}

        out.update(_guarded(corr_diag, ("corr_px_median",), who, "correspondence diagnostics"))
    return out


def gt_trajectory_kind(gt_w2c: Tensor, scale: float = 1.0, rtol: float = 1e-5) -> str:
    """Classify GT camera centres of world-to-camera extrinsics (T, 4, 4): "static", "collinear" or "general".

    Float32 poses of a fixed or straight-line camera carry ~1e-7 noise, which passes an
    exact rank test and would make Umeyama fit noise; so the spread (max distance to the
    mean centre) is compared with ``rtol * scale`` and the second singular value of the
    centred centres with ``rtol`` times the first.
    """
    if gt_w2c.ndim != 3 or gt_w2c.shape[-2:] != (4, 4):
        raise ValueError(f"gt_w2c must be (T, 4, 4), got {tuple(gt_w2c.shape)}")
    c = invert_extrinsics(gt_w2c.double())[:, :3, 3]
    x = c - c.mean(dim=0)
    if float(x.norm(dim=-1).max()) <= rtol * float(scale):
        return "static"
    sv = torch.linalg.svdvals(x)
    return "collinear" if float(sv[1]) <= rtol * float(sv[0]) else "general"


def _camera_metrics(pred_w2c: Tensor, gt_w2c: Tensor, scale: float, who: str) -> dict[str, float]:
    """AUC, ATE, RPE of one clip from world-to-camera extrinsics (T, 4, 4); undefined parts NaN with a warning.

    A static GT camera has no translation direction (AUC) and no Sim(3) (ATE/RPE); a
    collinear one leaves the Sim(3) rotation about its line free (ATE/RPE): those are NaN.
    """
    P, G = pred_w2c.double(), gt_w2c.double()
    if not bool(torch.isfinite(P).all()):
        warnings.warn(
            f"{who}: the model predicted non-finite cameras; camera metrics reported as NaN",
            RuntimeWarning,
            stacklevel=2,
        )
        return _nan_dict(CAMERA_KEYS)
    kind = gt_trajectory_kind(G, scale) if G.shape[0] >= 2 else "static"
    if kind == "static":
        warnings.warn(
            f"{who}: the ground-truth camera does not move; camera AUC / ATE / RPE reported as NaN",
            RuntimeWarning,
            stacklevel=2,
        )
        return _nan_dict(CAMERA_KEYS)
    out = _guarded(lambda: camera_auc(P, G, (5, 30)), ("auc@5", "auc@30"), who, "camera AUC")
    if kind == "collinear":
        warnings.warn(
            f"{who}: ground-truth camera centres are collinear, Sim(3) alignment is degenerate; "
            "ATE / RPE reported as NaN",
            RuntimeWarning,
            stacklevel=2,
        )
        out.update(_nan_dict(("ate", "rpe_trans", "rpe_rot")))
        return out
    Pc, Gc = invert_extrinsics(P), invert_extrinsics(G)
    align = "sim3"
    if gt_trajectory_kind(P, scale) == "static":
        Pc, align = static_sim3_limit(Pc, Gc), "none"
    out.update(_guarded(lambda: {"ate": ate(Pc, Gc, align)}, ("ate",), who, "ATE (Sim(3))"))

    def rel() -> dict[str, float]:
        r = rpe(Pc, Gc, delta=1, align=align)
        return {"rpe_trans": r["trans"], "rpe_rot": r["rot_deg"]}

    out.update(_guarded(rel, ("rpe_trans", "rpe_rot"), who, "RPE (Sim(3))"))
    return out


def _camera_baseline(predictor: str, clip: dict[str, Any], who: str) -> dict[str, float]:
    """Camera numbers of a camera-only row (``CAMERA_PREDICTORS``) on one clip; {} where it has no cameras."""
    if not bool(clip.get("has_cameras", True)):
        return {}
    T = int(clip["images"].shape[0])
    if T < 2:
        return _nan_dict(CAMERA_KEYS)
    G = clip["extrinsics"].double()
    if predictor == "static_camera":
        P = cb.static_camera(T)
    elif predictor == "constant_velocity":
        step = clip.get("constant_velocity_step")
        if step is None:
            warnings.warn(
                f"{who}: constant_velocity needs the mean step of other clips (evaluate() sets it from >= 2 clips); "
                "reported as NaN",
                RuntimeWarning,
                stacklevel=2,
            )
            return _nan_dict(CAMERA_KEYS)
        P = cb.constant_velocity(T, step)
    else:
        if "trajectories" not in clip or "depth" not in clip:
            return {}
        P = cb.pose_from_gt(clip)
    return _camera_metrics(P, G, float(clip.get("scale", 1.0)), who)


def _check_eval_args(predictor: str, camera_estimator: str, max_targets: int, depth_stride: int) -> None:
    """ValueError naming the first option of ``evaluate_clip`` out of its range."""
    if predictor not in PREDICTORS:
        raise ValueError(f"predictor must be one of {PREDICTORS}, got {predictor!r}")
    if camera_estimator not in CAMERA_ESTIMATOR_CHOICES:
        raise ValueError(f"camera_estimator must be one of {CAMERA_ESTIMATOR_CHOICES}, got {camera_estimator!r}")
    if int(max_targets) < 1:
        raise ValueError(f"max_targets must be >= 1, got {max_targets}")
    if int(depth_stride) < 1:
        raise ValueError(f"depth_stride must be >= 1, got {depth_stride}")


def _zero_motion(clip: dict[str, Any], who: str) -> dict[str, float]:
    """Track numbers of every point staying where it is in frame 0 ({} for a clip without tracks)."""
    if "trajectories" not in clip:
        return {}
    T, _, H, W = clip["images"].shape
    gt = clip["trajectories"].double()
    pred = gt[:1].expand_as(gt)
    out = _track_metrics(pred, torch.zeros_like(gt), clip, aligned=False, who=who)
    # its correspondence is the source pixel in every view (no 2D motion): the score a corr
    # head must beat to have learned any motion
    uv0 = gt_track_uv(gt[:1], clip["extrinsics"][:1], clip["intrinsics"][:1], H, W).expand(T, -1, -1)
    return {**out, **_diagnostics(torch.zeros_like(gt), uv0, clip, 1.0, who)}


def _constant_depth(clip: dict[str, Any], depth_stride: int, who: str) -> dict[str, float]:
    """Depth numbers of one constant depth per clip ({} for a clip without depth)."""
    if "depth" not in clip:
        return {}
    gt_d = clip["depth"][:, ::depth_stride, ::depth_stride]
    m = clip["depth_valid"][:, ::depth_stride, ::depth_stride]
    const = torch.ones_like(gt_d, dtype=torch.float64)  # median alignment turns it into the clip's median depth

    def const_depth() -> dict[str, float]:
        r = depth_metrics(const, gt_d, m, align="median")
        return {"depth_abs_rel": r["abs_rel"], "depth_delta1": r["delta1"], "depth_pearson": 0.0}

    # stacklevel: the warning names evaluate_clip's caller
    return _guarded(const_depth, DEPTH_KEYS, who, "depth metrics", stacklevel=4)


def _model_track_metrics(
    model: UniQuery4R, enc: Any, clip: dict[str, Any], chunk_size: int | None, who: str
) -> dict[str, float]:
    """Track, flow, diagnostic and plugin-metric numbers of the model's frame-0 track queries."""
    T = int(clip["images"].shape[0])
    device = next(model.parameters()).device
    uv, s, t = frame0_track_queries(clip["query_uv"][None].to(device=device, dtype=torch.float32), T)
    q = model.query(enc, uv, s, t, chunk_size)
    pts = tracks_from_queries(q.require("point"), T)[0].double().cpu()
    flw = tracks_from_queries(q.require("flow"), T)[0].double().cpu()
    out = _track_metrics(pts, flw, clip, aligned=True, who=who)
    crr = tracks_from_queries(q.corr, T)[0].double().cpu() if q.corr is not None else None
    out.update(_diagnostics(flw, crr, clip, float(clip.get("scale", 1.0)), who))
    out.update(registered_metrics(q, clip, T, who))  # METRICS entries a plugin head's output feeds
    return out


def _model_camera_metrics(
    model: UniQuery4R, enc: Any, clip: dict[str, Any], chunk_size: int | None, camera_estimator: str, who: str
) -> dict[str, float]:
    """Camera numbers of the model's cameras (head or a solver, ``camera_estimator``); {} for a clip without poses."""
    T = int(clip["images"].shape[0])
    # a folder clip without poses has no camera numbers at all: keys omitted, not NaN
    has_cameras = bool(clip.get("has_cameras", True))
    if has_cameras and enc.cameras and T >= 2:
        if camera_estimator == "head":
            w2c0 = enc.camera_matrices()[0][0].cpu()
        else:
            w2c0 = CAMERA_ESTIMATORS[camera_estimator](model, enc, chunk_size=chunk_size)
        return _camera_metrics(w2c0, clip["extrinsics"], float(clip.get("scale", 1.0)), who)
    if has_cameras and T < 2:
        warnings.warn(
            f"{who}: a single view has no camera pairs; camera metrics reported as NaN",
            RuntimeWarning,
            stacklevel=4,  # evaluate_clip's caller
        )
        return _nan_dict(CAMERA_KEYS)
    return {}


def _model_metrics(
    model: UniQuery4R, clip: dict[str, Any], chunk_size: int | None, depth_stride: int, camera_estimator: str, who: str
) -> dict[str, float]:
    """Every number of the model on one clip: one encoding, then tracks, cameras and depth as the GT allows."""
    device = next(model.parameters()).device
    out: dict[str, float] = {}
    with torch.inference_mode():
        enc = model.encode(clip["images"][None].to(device=device, dtype=torch.float32))
        if "trajectories" in clip:
            out.update(_model_track_metrics(model, enc, clip, chunk_size, who))
        out.update(_model_camera_metrics(model, enc, clip, chunk_size, camera_estimator, who))
        if "depth" in clip:
            pred_d = dense_source_depth(model, enc, depth_stride, chunk_size)[0].double().cpu()
            gt_d = clip["depth"][:, ::depth_stride, ::depth_stride]
            m = clip["depth_valid"][:, ::depth_stride, ::depth_stride]

            def depth() -> dict[str, float]:
                r = depth_metrics(pred_d, gt_d, m, align="median")
                return {
                    "depth_abs_rel": r["abs_rel"],
                    "depth_delta1": r["delta1"],
                    "depth_pearson": depth_pearson(pred_d, gt_d.double(), m),
                }

            # stacklevel: the warning names evaluate_clip's caller
            out.update(_guarded(depth, DEPTH_KEYS, who, "depth metrics", stacklevel=4))
    return out


def evaluate_clip(
    model: torch.nn.Module | None,
    clip: dict[str, Any],
    predictor: str = "model",
    max_targets: int = 64,
    chunk_size: int | None = None,
    depth_stride: int = 1,
    index: int = 0,
    camera_estimator: str = "head",
) -> dict[str, float]:
    """All protocol numbers of one evaluation clip -> {metric: float} (keys by predictor and available GT).

    ``camera_estimator`` picks where the model's cameras come from: its camera head,
    ``pose_from_queries`` (each view solved from the model's own point and depth queries) or
    ``pose_from_correspondence`` (PnP on its view-0 depth and correspondences).
    """
    _check_eval_args(predictor, camera_estimator, max_targets, depth_stride)
    validate_eval_clip(clip, index)
    who = clip_name(clip, index)
    clip = first_frames(clip, int(max_targets))
    if predictor in CAMERA_PREDICTORS:
        return _camera_baseline(predictor, clip, who)
    if predictor == "zero_motion":
        return _zero_motion(clip, who)
    if predictor == "constant_depth":
        return _constant_depth(clip, int(depth_stride), who)
    if model is None:
        raise ValueError("predictor 'model' needs a model")
    # duck-typed: any module with UniQuery4R's encode/query interface
    return _model_metrics(cast("UniQuery4R", model), clip, chunk_size, int(depth_stride), camera_estimator, who)


def dense_source_depth(model: UniQuery4R, enc: Any, stride: int = 1, chunk_size: int | None = None) -> Tensor:
    """Source depth of every view on a pixel grid every ``stride`` px -> (B, T, ceil(H/s), ceil(W/s)).

    One call with mixed (s = t = view) queries: chunked inside, no loop over views; depth
    reads q_s only, so the cross-attention decoder is skipped.
    """
    H, W = enc.image_size
    B, T = enc.batch_size, enc.num_views
    device = enc.targets.device
    grid = pixel_grid(H, W, int(stride), device=device)
    views = torch.arange(T, device=device).repeat_interleave(grid.shape[0])[None].expand(B, -1)
    uv = grid.repeat(T, 1)[None].expand(B, -1, -1)
    d = model.query(enc, uv, views, views, chunk_size, heads=["depth"]).require("depth")
    return d.reshape(B, T, math.ceil(H / stride), math.ceil(W / stride))
