"""Evaluation protocols (WorldTrack points / scene flow, camera pose, video depth) and ``uq4r eval``.

An *evaluation clip* is a dict in metric units (metres), world = view-0 camera:

==================  ===============  =========================================================
key                 shape / dtype    meaning
==================  ===============  =========================================================
images              (T,3,H,W) f32    RGB in [0, 1]
extrinsics          (T,4,4)          world-to-camera, view 0 = identity (camera metrics)
intrinsics          (T,3,3)          OpenCV K (pixel centres at integers)
depth, depth_valid  (T,H,W)          optional: video-depth metrics
query_uv            (N,2)            optional (with the next three): frame-0 track queries
trajectories        (T,N,3)          GT positions of the queried points at every frame
track_valid         (T,N) bool       GT exists (occluded points stay valid: WorldTrack
                                     scores all frames, occluded included)
track_visible       (T,N) bool       in view and unoccluded (informative only)
scale               () f32           metres per normalized unit (``uq4r.data.sample.clip_scale``)
dataset             str              dataset name (per-dataset means, macro average)
==================  ===============  =========================================================

Protocol choices (the paper's WorldTrack protocol where it says something; written here
where it is silent):

- Source = frame 0; the first ``max_targets`` (64) frames are kept, encoded once, and every
  kept frame is a target of one ``model.query`` call.
- Points: per-sequence global median scale over all pooled (frame, query) points, APD
  (0.1/0.3/0.5/1.0 m) and EPE over all frames; the dynamic subset (GT path length > 0.01 m)
  re-fits its own scale. Flow ``P(t) - P(0)`` gets its own median scale (points and flow
  are aligned separately); ``_t1`` numbers use targets t >= 1 only (the self-pair t = 0 has
  zero flow by definition) with the scale re-fitted on them. ``flow_epe_unaligned`` /
  ``point_epe_unaligned`` restore metres with the clip's recorded ``scale`` instead.
- ``zero_motion`` predicts the GT frame-0 point for every t and zero flow. It is metric
  already, so it is scored *without* scale alignment (a zero flow has no median to align),
  and has no camera or depth numbers (those keys are omitted). ``constant_depth`` predicts
  one depth everywhere (median-aligned: the clip's median depth) and has depth keys only.
- Diagnostics (``uq4r.eval.diagnostics``, alignment-free): ``depth_pearson``,
  ``corr_px_median``, ``flow_cos_t1``, ``flow_epe_t1_unaligned``.
- Camera: AUC@5/@30 over all view pairs, ATE / RPE (delta 1 frame) after Sim(3) Umeyama
  alignment of the camera centres (camera-to-world). Video depth: median-aligned AbsRel and
  delta1 from dense source-depth queries ``(u, v, s=t=view)`` pooled over the clip's frames.
- Means over sequences per dataset; top-level keys are the unweighted macro average over
  datasets (equal to the dataset mean for one dataset); ``"<dataset>/<key>"`` keys hold the
  per-dataset means.

Bad input policy: malformed ground truth (missing keys, mismatched lengths, non-finite poses
or points, queries not valid at frame 0) raises ``KeyError`` / ``ValueError`` naming the clip
and the problem. A number that is undefined for a *valid* clip -- a degenerate camera
trajectory (fewer than 3 poses, or static / collinear camera centres, for Sim(3)), no dynamic
point, a zero median flow, non-finite predictions -- is reported as NaN with a
``RuntimeWarning`` naming the clip, and left out of the means over sequences.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import torch
from torch import Tensor

from uq4r.data.sample import clip_scale
from uq4r.eval.metrics import (
    ate,
    camera_auc,
    depth_metrics,
    epe,
    flow_tau,
    apd,
    rpe,
    scene_flow_metrics,
    worldtrack_points,
)
from uq4r.eval.diagnostics import DIAGNOSTIC_KEYS, corr_px_errors, depth_pearson, flow_cos, gt_track_uv
from uq4r.eval.motion import DYNAMIC_PATH_THRESHOLD_M, dynamic_track_mask, frame0_track_queries, tracks_from_queries
from uq4r.geometry import invert_extrinsics, pixel_grid

__all__ = [
    "EVAL_SEED",
    "PREDICTORS",
    "TRACK_KEYS",
    "CAMERA_KEYS",
    "DEPTH_KEYS",
    "synthetic_eval_clips",
    "load_folder_clips",
    "validate_eval_clip",
    "gt_trajectory_kind",
    "evaluate_clip",
    "dense_source_depth",
    "aggregate",
    "evaluate",
    "write_report",
    "main",
]

EVAL_SEED = 1_000_000
PREDICTORS = ("model", "zero_motion", "constant_depth")
TRACK_KEYS = (
    "dyn_point_apd", "dyn_point_epe", "point_apd", "point_epe", "point_epe_unaligned",
    "flow_tau", "flow_epe", "flow_epe_unaligned", "flow_tau_t1", "flow_epe_t1",
)
CAMERA_KEYS = ("auc@5", "auc@30", "ate", "rpe_trans", "rpe_rot")
DEPTH_KEYS = ("depth_abs_rel", "depth_delta1", "depth_pearson")
_TRACK_FIELDS = ("query_uv", "trajectories", "track_valid")


# ----------------------------------------------------------------------------- clips
def synthetic_eval_clips(
    num_clips: int = 8,
    num_views: int = 8,
    height: int = 112,
    width: int = 112,
    num_tracks: int = 256,
    seed: int = EVAL_SEED,
    dynamic_fraction: float = 0.75,
    **scene_kwargs: Any,
) -> list[dict[str, Any]]:
    """Held-out WorldTrack-style clips in metres from ``SyntheticScene(seed + i)``: see the module table.

    Queries are ``num_tracks`` sub-pixel points of frame 0 (so visible and valid there), a
    ``dynamic_fraction`` share on moving objects when frame 0 shows any (0.75 by default:
    with T frames the pooled flows are static for ``(1 - f) + f / T`` of the samples, and
    the median flow scale needs that below one half). Seeds start at 1e6 because training
    clips use seeds from 0 upward. Each clip also carries its ``seed``.
    """
    from uq4r.data.synthetic import SyntheticScene

    if num_clips < 1 or num_views < 1 or num_tracks < 1:
        raise ValueError(f"need num_clips, num_views, num_tracks >= 1, got {num_clips}, {num_views}, {num_tracks}")
    if not 0.0 <= dynamic_fraction <= 1.0:
        raise ValueError(f"dynamic_fraction must be in [0, 1], got {dynamic_fraction}")
    clips = []
    for i in range(int(num_clips)):  # one scene per clip; the work inside is vectorized
        scene = SyntheticScene(int(seed) + i, int(num_views), int(height), int(width), **scene_kwargs)
        c = scene.render()
        T, N = scene.T, int(num_tracks)
        g = torch.Generator().manual_seed(int(seed) + i + 7_919)
        uv, _, _ = scene.sample_queries(N, torch.zeros(1, 2, dtype=torch.long), dynamic_fraction, subpixel=True, generator=g)
        gt = scene.query(uv.repeat(T, 1), torch.zeros(T * N, dtype=torch.long), torch.arange(T).repeat_interleave(N))
        clips.append({
            "images": c.images, "depth": c.depth, "depth_valid": c.depth_valid,
            "intrinsics": c.intrinsics, "extrinsics": c.extrinsics,
            "query_uv": uv,
            "trajectories": gt["target_point"].reshape(T, N, 3),
            "track_valid": gt["query_valid"].reshape(T, N),
            "track_visible": gt["target_visible"].reshape(T, N),
            "scale": clip_scale(c.depth, c.depth_valid, c.intrinsics, c.extrinsics),
            "dataset": "synthetic",
            "seed": int(seed) + i,
        })
    return clips


def _resize_to(images: Tensor, depth: Tensor | None, valid: Tensor | None, K: Tensor, size: tuple[int, int]
               ) -> tuple[Tensor, Tensor | None, Tensor | None, Tensor]:
    """Resize images (T,3,H,W) (antialiased bilinear), depth/valid (T,H,W) (nearest: no mixing with invalid) and K."""
    import torch.nn.functional as F

    H, W = images.shape[-2:]
    h, w = int(size[0]), int(size[1])
    if h < 1 or w < 1:
        raise ValueError(f"size must be positive (H, W), got {size}")
    if (h, w) == (H, W):
        return images, depth, valid, K
    img = F.interpolate(images, size=(h, w), mode="bilinear", align_corners=False, antialias=True).clamp(0.0, 1.0)
    if depth is not None:
        depth = F.interpolate(depth[:, None], size=(h, w), mode="nearest-exact")[:, 0]
        valid = F.interpolate(valid[:, None].float(), size=(h, w), mode="nearest-exact")[:, 0] > 0.5
    sx, sy = w / W, h / H
    K = K.clone()
    # OpenCV pixel centres: x' + 0.5 = (x + 0.5) * sx.
    K[:, 0, 0] *= sx
    K[:, 1, 1] *= sy
    K[:, 0, 2] = (K[:, 0, 2] + 0.5) * sx - 0.5
    K[:, 1, 2] = (K[:, 1, 2] + 0.5) * sy - 0.5
    return img, depth, valid, K


def _check_condition_files(root: Path) -> None:
    """ValueError naming the file when a scene's condition.npz is not a readable .npz archive."""
    for f in [root / "condition.npz", *sorted(root.glob("*/condition.npz"))]:
        if not f.is_file():
            continue
        try:
            with np.load(f, allow_pickle=False) as d:
                if not hasattr(d, "files"):
                    raise ValueError("holds a single array, not named arrays")
                for key in d.files:
                    d[key]  # noqa: B018  (reads and checks every array)
        except Exception as err:  # numpy reports a corrupt archive as many types, none naming the file
            raise ValueError(f"cannot read {f}: not a valid .npz archive of arrays ({' '.join(str(err).split())[:160]})") from None


def load_folder_clips(
    path: str | Path,
    num_views: int | None = None,
    size: tuple[int, int] | None = None,
    max_side: int = 224,
    multiple: int = 14,
    name: str | None = None,
) -> list[dict[str, Any]]:
    """Scene folder(s) read by ``uq4r.data.folder`` (images + condition.npz) -> evaluation clips, one per scene.

    The first ``num_views`` frames (all by default) of each scene, resized to ``size`` (H, W)
    or else to ``max_side`` keeping the aspect (sides multiples of ``multiple``); the world
    becomes view 0. Folders have no tracks, so only camera metrics (when condition.npz has
    poses or extrinsics) and depth metrics (when it has depths) apply; a scene with neither
    is an error. The dataset name is ``name`` or the folder's name.
    """
    from uq4r.data.folder import FolderDataset
    from uq4r.data.sampler import resize_clip

    root = Path(path)
    _check_condition_files(root)
    ds = FolderDataset(str(root), strict=True, max_side=max_side, multiple=multiple)
    clips = []
    for i, (scene, files, cond) in enumerate(ds.sequences):  # one scene at a time (file IO)
        n = len(files) if num_views is None else int(num_views)
        if not 1 <= n <= len(files):
            raise ValueError(f"num_views must be in 1..{len(files)} for {scene}, got {num_views}")
        has_cameras = cond["extrinsics"] is not None and cond["intrinsics"] is not None
        if not has_cameras and cond["depth"] is None:
            raise ValueError(f"{scene}: condition.npz has neither cameras (poses/extrinsics + intrinsics) nor depths: "
                             "nothing to evaluate")
        raw = ds.load_frames(i, torch.arange(n))
        if size is None:
            raw = resize_clip(raw, max_side, multiple)
            images, depth, valid, K = raw.images, raw.depth, raw.depth_valid, raw.intrinsics
        else:
            images, depth, valid, K = _resize_to(raw.images, raw.depth, raw.depth_valid, raw.intrinsics, size)
        E = raw.extrinsics.double()
        # World -> view-0 camera: E_i <- E_i inv(E_0).
        w2c = (E @ invert_extrinsics(E[:1])).float()
        clip: dict[str, Any] = {
            "images": images.contiguous(), "intrinsics": K.float(), "extrinsics": w2c,
            "dataset": name or root.name, "has_cameras": has_cameras, "scene": scene.name,
        }
        if depth is not None:
            clip.update(depth=depth, depth_valid=valid, scale=clip_scale(depth, valid, clip["intrinsics"], w2c))
        else:
            clip["scale"] = torch.tensor(1.0)
        clips.append(clip)
    return clips


def _clip_name(clip: dict[str, Any], index: int) -> str:
    seed = f", seed {clip['seed']}" if "seed" in clip else ""
    return f"clip {index} ({clip.get('dataset', '?')}{seed})"


def validate_eval_clip(clip: dict[str, Any], index: int = 0) -> None:
    """Raise KeyError/ValueError naming the problem unless ``clip`` follows the evaluation-clip table."""
    who = _clip_name(clip, index) if isinstance(clip, dict) else f"clip {index}"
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
    present = [k for k in _TRACK_FIELDS if k in clip]
    if not present:
        return
    if len(present) != len(_TRACK_FIELDS):
        raise KeyError(f"{who}: track fields come together: has {present}, lacks {sorted(set(_TRACK_FIELDS) - set(present))}")
    uv, tr, v = clip["query_uv"], clip["trajectories"], clip["track_valid"]
    if uv.ndim != 2 or uv.shape[-1] != 2 or uv.shape[0] < 1:
        raise ValueError(f"{who}: query_uv must be (N, 2) with N >= 1, got {tuple(uv.shape)}")
    N = uv.shape[0]
    if tuple(tr.shape) != (T, N, 3):
        raise ValueError(f"{who}: trajectories must be (T, N, 3) = {(T, N, 3)} (T views, N queries), got {tuple(tr.shape)}")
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


def _first_frames(clip: dict[str, Any], T: int) -> dict[str, Any]:
    """The clip restricted to its first T frames (scale recomputed from the kept depth)."""
    if clip["images"].shape[0] <= T:
        return clip
    out = dict(clip)
    for key in ("images", "extrinsics", "intrinsics", "depth", "depth_valid", "trajectories", "track_valid", "track_visible"):
        if key in clip:
            out[key] = clip[key][:T]
    if "depth" in clip:
        out["scale"] = clip_scale(out["depth"], out["depth_valid"], out["intrinsics"].float(), out["extrinsics"].float())
    return out


# ----------------------------------------------------------------------------- per clip
def _nan_dict(keys: Iterable[str]) -> dict[str, float]:
    return {k: math.nan for k in keys}


def _guarded(fn: Callable[[], dict[str, float]], keys: Sequence[str], who: str, what: str) -> dict[str, float]:
    """Run a metric block; a ValueError (undefined for this clip) becomes NaN with a warning."""
    try:
        return fn()
    except ValueError as err:
        warnings.warn(f"{who}: {what} undefined ({err}); reported as NaN", RuntimeWarning, stacklevel=3)
        return _nan_dict(keys)


def _track_metrics(pred_pts: Tensor, pred_flow: Tensor, clip: dict[str, Any], aligned: bool, who: str) -> dict[str, float]:
    """WorldTrack points/flow of one clip from predictions (T, N, 3) in the clip's metric frame (aligned=False) or up to scale."""
    gt = clip["trajectories"].double()
    valid = clip["track_valid"].bool()
    T = gt.shape[0]
    gt_flow = gt - gt[:1]
    flow_valid = valid & valid[:1]
    t1 = flow_valid & (torch.arange(T)[:, None] >= 1)
    dyn = dynamic_track_mask(gt, DYNAMIC_PATH_THRESHOLD_M, valid)[None].expand_as(valid)
    scale = float(clip.get("scale", 1.0))
    out: dict[str, float] = {}

    if aligned:
        def points() -> dict[str, float]:
            r = worldtrack_points(pred_pts, gt, valid)
            return {"point_apd": r["apd"], "point_epe": r["epe"]}

        def dyn_points() -> dict[str, float]:
            r = worldtrack_points(pred_pts, gt, valid, dyn)
            return {"dyn_point_apd": r["apd_dynamic"], "dyn_point_epe": r["epe_dynamic"]}

        def flow(mask: Tensor, suffix: str) -> Callable[[], dict[str, float]]:
            def run() -> dict[str, float]:
                if not bool(mask.any()):
                    raise ValueError("no target frame t >= 1 (a single-frame clip)")
                r = scene_flow_metrics(pred_flow, gt_flow, mask)
                if r["scale"] == 0.0:
                    # More than half the pooled GT flows are zero: the aligned flow collapses to 0.
                    warnings.warn(f"{who}: median GT flow magnitude{suffix} is 0, the median-aligned flow is all zero",
                                  RuntimeWarning, stacklevel=4)
                return {f"flow_tau{suffix}": r["tau"], f"flow_epe{suffix}": r["epe"]}
            return run
    else:
        def points() -> dict[str, float]:
            return {"point_apd": apd(pred_pts, gt, mask=valid), "point_epe": epe(pred_pts, gt, mask=valid)}

        def dyn_points() -> dict[str, float]:
            if not bool((dyn & valid).any()):
                raise ValueError("the dynamic subset is empty (all points static or invalid)")
            m = dyn & valid
            return {"dyn_point_apd": apd(pred_pts, gt, mask=m), "dyn_point_epe": epe(pred_pts, gt, mask=m)}

        def flow(mask: Tensor, suffix: str) -> Callable[[], dict[str, float]]:
            def run() -> dict[str, float]:
                if not bool(mask.any()):
                    raise ValueError("no target frame t >= 1 (a single-frame clip)")
                return {f"flow_tau{suffix}": flow_tau(pred_flow, gt_flow, mask=mask), f"flow_epe{suffix}": epe(pred_flow, gt_flow, mask=mask)}
            return run

    out.update(_guarded(points, ("point_apd", "point_epe"), who, "point metrics"))
    out.update(_guarded(dyn_points, ("dyn_point_apd", "dyn_point_epe"), who, "dynamic-point metrics"))
    out.update(_guarded(flow(flow_valid, ""), ("flow_tau", "flow_epe"), who, "scene-flow metrics"))
    out.update(_guarded(flow(t1, "_t1"), ("flow_tau_t1", "flow_epe_t1"), who, "scene-flow metrics on t >= 1"))
    s = scale if aligned else 1.0
    out.update(_guarded(lambda: {"point_epe_unaligned": epe(pred_pts * s, gt, mask=valid)}, ("point_epe_unaligned",), who,
                        "unaligned point EPE"))
    out.update(_guarded(lambda: {"flow_epe_unaligned": epe(pred_flow * s, gt_flow, mask=flow_valid)}, ("flow_epe_unaligned",),
                        who, "unaligned flow EPE"))
    return out


def _diagnostics(pred_flow: Tensor, pred_corr: Tensor | None, clip: dict[str, Any], restore: float, who: str) -> dict[str, float]:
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
        return {"flow_cos_t1": flow_cos(pred, gt_flow, dyn), "flow_epe_t1_unaligned": float(err.mean())}

    out.update(_guarded(flow_diag, ("flow_cos_t1", "flow_epe_t1_unaligned"), who, "flow diagnostics"))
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
        warnings.warn(f"{who}: the model predicted non-finite cameras; camera metrics reported as NaN", RuntimeWarning, stacklevel=2)
        return _nan_dict(CAMERA_KEYS)
    kind = gt_trajectory_kind(G, scale) if G.shape[0] >= 2 else "static"
    if kind == "static":
        warnings.warn(f"{who}: the ground-truth camera does not move; camera AUC / ATE / RPE reported as NaN",
                      RuntimeWarning, stacklevel=2)
        return _nan_dict(CAMERA_KEYS)
    out = _guarded(lambda: camera_auc(P, G, (5, 30)), ("auc@5", "auc@30"), who, "camera AUC")
    if kind == "collinear":
        warnings.warn(f"{who}: ground-truth camera centres are collinear, Sim(3) alignment is degenerate; "
                      "ATE / RPE reported as NaN", RuntimeWarning, stacklevel=2)
        out.update(_nan_dict(("ate", "rpe_trans", "rpe_rot")))
        return out
    Pc, Gc = invert_extrinsics(P), invert_extrinsics(G)
    out.update(_guarded(lambda: {"ate": ate(Pc, Gc, "sim3")}, ("ate",), who, "ATE (Sim(3))"))

    def rel() -> dict[str, float]:
        r = rpe(Pc, Gc, delta=1, align="sim3")
        return {"rpe_trans": r["trans"], "rpe_rot": r["rot_deg"]}

    out.update(_guarded(rel, ("rpe_trans", "rpe_rot"), who, "RPE (Sim(3))"))
    return out


def evaluate_clip(
    model: torch.nn.Module | None,
    clip: dict[str, Any],
    predictor: str = "model",
    max_targets: int = 64,
    chunk_size: int | None = None,
    depth_stride: int = 1,
    index: int = 0,
) -> dict[str, float]:
    """All protocol numbers of one evaluation clip -> {metric: float} (keys by predictor and available GT)."""
    if predictor not in PREDICTORS:
        raise ValueError(f"predictor must be one of {PREDICTORS}, got {predictor!r}")
    if int(max_targets) < 1:
        raise ValueError(f"max_targets must be >= 1, got {max_targets}")
    if int(depth_stride) < 1:
        raise ValueError(f"depth_stride must be >= 1, got {depth_stride}")
    validate_eval_clip(clip, index)
    who = _clip_name(clip, index)
    clip = _first_frames(clip, int(max_targets))
    has_tracks = "trajectories" in clip
    T, _, H, W = clip["images"].shape
    if predictor == "zero_motion":
        if not has_tracks:
            return {}
        gt = clip["trajectories"].double()
        pred = gt[:1].expand_as(gt)
        out = _track_metrics(pred, torch.zeros_like(gt), clip, aligned=False, who=who)
        return {**out, **_diagnostics(torch.zeros_like(gt), None, clip, 1.0, who)}
    if predictor == "constant_depth":
        if "depth" not in clip:
            return {}
        gt_d = clip["depth"][:, :: int(depth_stride), :: int(depth_stride)]
        m = clip["depth_valid"][:, :: int(depth_stride), :: int(depth_stride)]
        const = torch.ones_like(gt_d, dtype=torch.float64)  # median alignment turns it into the clip's median depth

        def const_depth() -> dict[str, float]:
            r = depth_metrics(const, gt_d, m, align="median")
            return {"depth_abs_rel": r["abs_rel"], "depth_delta1": r["delta1"], "depth_pearson": 0.0}

        return _guarded(const_depth, DEPTH_KEYS, who, "depth metrics")
    if model is None:
        raise ValueError("predictor 'model' needs a model")
    device = next(model.parameters()).device
    out: dict[str, float] = {}
    with torch.inference_mode():
        enc = model.encode(clip["images"][None].to(device=device, dtype=torch.float32))
        if has_tracks:
            uv, s, t = frame0_track_queries(clip["query_uv"][None].to(device=device, dtype=torch.float32), T)
            q = model.query(enc, uv, s, t, chunk_size)
            pts = tracks_from_queries(q.point, T)[0].double().cpu()
            flw = tracks_from_queries(q.flow, T)[0].double().cpu()
            out.update(_track_metrics(pts, flw, clip, aligned=True, who=who))
            crr = tracks_from_queries(q.corr, T)[0].double().cpu() if q.corr is not None else None
            out.update(_diagnostics(flw, crr, clip, float(clip.get("scale", 1.0)), who))
        if not clip.get("has_cameras", True):
            pass
        elif enc.cameras and T >= 2:
            w2c, _ = enc.camera_matrices()
            out.update(_camera_metrics(w2c[0].cpu(), clip["extrinsics"], float(clip.get("scale", 1.0)), who))
        elif T < 2:
            warnings.warn(f"{who}: a single view has no camera pairs; camera metrics reported as NaN", RuntimeWarning, stacklevel=2)
            out.update(_nan_dict(CAMERA_KEYS))
        if "depth" in clip:
            pred_d = dense_source_depth(model, enc, int(depth_stride), chunk_size)[0].double().cpu()
            gt_d = clip["depth"][:, ::depth_stride, ::depth_stride]
            m = clip["depth_valid"][:, ::depth_stride, ::depth_stride]

            def depth() -> dict[str, float]:
                r = depth_metrics(pred_d, gt_d, m, align="median")
                return {"depth_abs_rel": r["abs_rel"], "depth_delta1": r["delta1"], "depth_pearson": depth_pearson(pred_d, gt_d.double(), m)}

            out.update(_guarded(depth, DEPTH_KEYS, who, "depth metrics"))
    return out


def dense_source_depth(model: torch.nn.Module, enc: Any, stride: int = 1, chunk_size: int | None = None) -> Tensor:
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
    d = model.query(enc, uv, views, views, chunk_size, heads=["depth"]).depth
    return d.reshape(B, T, math.ceil(H / stride), math.ceil(W / stride))


# ----------------------------------------------------------------------------- aggregation
def aggregate(per_sequence: Sequence[tuple[str, dict[str, float]]]) -> dict[str, float]:
    """Per-sequence (dataset, metrics) -> per-dataset means ``"<ds>/<key>"`` + top-level unweighted macro average.

    NaN sequence values (already warned about) are left out of a mean; a key with no finite
    value stays NaN. The macro average of a key is over the datasets that report it.
    """
    by_ds: dict[str, list[dict[str, float]]] = {}
    for ds, m in per_sequence:
        by_ds.setdefault(ds, []).append(m)
    out: dict[str, float] = {}
    per_ds: dict[str, dict[str, float]] = {}
    for ds, rows in by_ds.items():
        keys = list(dict.fromkeys(k for r in rows for k in r))
        means = {}
        for k in keys:
            vals = np.array([r[k] for r in rows if k in r], dtype=np.float64)
            fin = vals[np.isfinite(vals)]
            means[k] = float(fin.mean()) if fin.size else math.nan
        means["num_sequences"] = float(len(rows))
        per_ds[ds] = means
        out.update({f"{ds}/{k}": v for k, v in means.items()})
    keys = list(dict.fromkeys(k for m in per_ds.values() for k in m if k != "num_sequences"))
    for k in keys:
        vals = np.array([m[k] for m in per_ds.values() if k in m], dtype=np.float64)
        fin = vals[np.isfinite(vals)]
        out[k] = float(fin.mean()) if fin.size else math.nan
    out["num_sequences"] = float(len(per_sequence))
    out["num_datasets"] = float(len(per_ds))
    return out


def evaluate(
    model: torch.nn.Module | None,
    clips: Sequence[dict[str, Any]],
    predictor: str = "model",
    max_targets: int = 64,
    chunk_size: int | None = None,
    depth_stride: int = 1,
    per_sequence: list[dict[str, Any]] | None = None,
) -> dict[str, float]:
    """Evaluate ``predictor`` ("model", "zero_motion" or "constant_depth") on evaluation clips -> {metric: float} (see module docstring).

    Every clip is validated before any model call, so bad input fails fast. With
    ``per_sequence`` (a list) each clip's numbers are appended as {"dataset", "index", **metrics}.
    """
    if predictor not in PREDICTORS:
        raise ValueError(f"predictor must be one of {PREDICTORS}, got {predictor!r}")
    if len(clips) == 0:
        raise ValueError("no clips to evaluate")
    for i, c in enumerate(clips):
        validate_eval_clip(c, i)
    was_training = bool(model.training) if model is not None else False
    if model is not None:
        model.eval()
    rows: list[tuple[str, dict[str, float]]] = []
    try:
        for i, c in enumerate(clips):  # sequences are independent; each is vectorized inside
            m = evaluate_clip(model, c, predictor, max_targets, chunk_size, depth_stride, index=i)
            rows.append((c["dataset"], m))
            if per_sequence is not None:
                per_sequence.append({"dataset": c["dataset"], "index": i, **({"seed": c["seed"]} if "seed" in c else {}), **m})
    finally:
        if model is not None and was_training:
            model.train()
    return aggregate(rows)


def write_report(results: dict[str, dict[str, float]], out_dir: str | Path) -> str:
    """Write eval.md / eval.csv / eval.json for {method: evaluate() output} into out_dir; returns the markdown."""
    from uq4r.eval.report import write_report as _write

    return _write(results, out_dir)


# ----------------------------------------------------------------------------- CLI
def _build_model(config: str | None, checkpoint: str | None, overrides: list[str], device: str) -> tuple[torch.nn.Module, str]:
    from uq4r.config import create_model, load_config
    from uq4r.errors import UserError

    if checkpoint:
        from uq4r.checkpoint import checkpoint_config, model_state_dict, read_checkpoint

        ckpt = read_checkpoint(checkpoint)
        # overrides apply to the checkpoint's own config; one that changes its architecture cannot apply
        cfg = load_config(checkpoint_config(ckpt), overrides)
        from uq4r.weights import published_weights_skipped

        with published_weights_skipped():  # the checkpoint's weights replace any `weights:` file
            model = create_model(cfg)
        sd = model_state_dict(ckpt)
        own = model.state_dict()
        bad = [k for k in own if k not in sd or tuple(sd[k].shape) != tuple(own[k].shape)] + [k for k in sd if k not in own]
        if bad and overrides:
            raise UserError(f"--override {' '.join(overrides)} does not fit the weights of checkpoint {checkpoint} "
                            f"({len(bad)} tensors differ, e.g. {bad[0]}); drop it or evaluate a matching checkpoint")
        if bad:
            from uq4r.state_dict import check_state_dict

            check_state_dict(model, sd, f"checkpoint {checkpoint}")  # names the keys
        model.load_state_dict(sd, strict=True)
        model = model.to(device)
        if config:
            want = load_config(config, overrides).get("model")
            if want is not None and dict(want) != dict(model.config.get("model", {})):
                print(f"uq4r eval: note: the model is built from the checkpoint's config, not '{config}'", file=sys.stderr)
        return model, str(model.config.get("name", Path(checkpoint).stem))
    if not config:
        raise UserError("give a CONFIG, a --checkpoint, or both")
    cfg = load_config(config, overrides)
    return create_model(cfg).to(device), str(cfg.get("name", Path(config).stem))


def main(argv: list[str] | None = None) -> int:
    """``uq4r eval [CONFIG] [--checkpoint CKPT] --data synthetic|FOLDER ...``: print the tables, write md/csv/json."""
    p = argparse.ArgumentParser(prog="uq4r eval", description="Evaluate a model: WorldTrack points/flow, camera pose, video depth.")
    p.add_argument("config", nargs="?", default=None, help="config name or YAML (optional with --checkpoint)")
    p.add_argument("--checkpoint", default=None, help="uq4r checkpoint (omitted: random init, for smoke runs)")
    p.add_argument("--data", default="synthetic", help="'synthetic' (held-out clips) or a folder rgb/*.png + condition.npz")
    p.add_argument("--out", default=None, help="output folder (default runs/eval/<model>-<data>)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out folder (only one uq4r wrote)")
    p.add_argument("--num-clips", type=int, default=8)
    p.add_argument("--views", type=int, default=None, help="frames per clip (synthetic default 8; folder default all)")
    p.add_argument("--size", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help="image size (synthetic default 112 112; folder default: --max-side)")
    p.add_argument("--max-side", type=int, default=224, help="folder data without --size: longer side (patch multiples)")
    p.add_argument("--num-tracks", type=int, default=256)
    p.add_argument("--seed", type=int, default=EVAL_SEED)
    p.add_argument("--max-targets", type=int, default=64)
    p.add_argument("--chunk-size", type=int, default=None)
    p.add_argument("--depth-stride", type=int, default=1, help="dense depth queries every N pixels")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--no-baseline", action="store_true", help="skip the zero-motion baseline row")
    p.add_argument("--override", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    a = p.parse_args(argv)
    from uq4r.errors import run_cli

    return run_cli("uq4r eval", lambda: _run_eval(a))


def _run_eval(a: argparse.Namespace) -> int:
    """The body of ``uq4r eval`` after parsing (user errors raise; ``main`` reports them)."""
    from uq4r import safety
    from uq4r.errors import UserError

    for flag, v, lo in (("--num-clips", a.num_clips, 1), ("--views", a.views, 1), ("--num-tracks", a.num_tracks, 1),
                        ("--max-targets", a.max_targets, 1), ("--depth-stride", a.depth_stride, 1),
                        ("--chunk-size", a.chunk_size, 1), ("--max-side", a.max_side, 14)):
        if v is not None and v < lo:
            raise UserError(f"{flag} must be >= {lo}, got {v}")
    if a.size is not None and min(a.size) < 14:
        raise UserError(f"--size must be at least 14 x 14 (one patch), got {a.size[0]} x {a.size[1]}")
    if a.data != "synthetic" and not Path(a.data).is_dir():
        raise UserError(f"--data must be 'synthetic' or a folder, got {a.data!r}")
    model, model_name = _build_model(a.config, a.checkpoint, a.override, a.device)
    patch = int(getattr(model.backbone, "patch_size", 14))
    if a.data == "synthetic":
        H, W = a.size or (112, 112)
        tag = "synthetic"
    else:
        tag = Path(a.data).name
    out_dir = Path(a.out) if a.out else Path("runs") / "eval" / f"{model_name}-{tag}"
    output = safety.AtomicOutput(out_dir, "eval", a.overwrite, inputs=[a.checkpoint, None if a.data == "synthetic" else a.data])
    with safety.sigterm_as_exit(), output as tmp:
        if a.data == "synthetic":
            clips = synthetic_eval_clips(a.num_clips, a.views or 8, H, W, a.num_tracks, a.seed)
        else:
            clips = load_folder_clips(Path(a.data), a.views, tuple(a.size) if a.size else None, a.max_side, patch)
        row = "trained" if a.checkpoint else "untrained"
        per_seq: list[dict[str, Any]] = []
        results = {row: evaluate(model, clips, "model", a.max_targets, a.chunk_size, a.depth_stride, per_sequence=per_seq)}
        if not a.no_baseline and any("trajectories" in c for c in clips):
            results["zero_motion"] = evaluate(None, clips, "zero_motion", a.max_targets)
        md = write_report(results, tmp)
        from uq4r.eval.report import jsonable

        (tmp / "per_sequence.json").write_text(json.dumps(jsonable(per_seq), indent=2))
    out_dir = output.out
    print(md)
    print(f"uq4r eval: wrote {out_dir / 'eval.md'}, eval.csv, eval.json, per_sequence.json")
    return 0
