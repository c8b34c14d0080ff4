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
- ``zero_motion`` predicts the GT frame-0 point for every t, zero flow and, as its
  correspondence, the source pixel in every view (no 2D motion). It is metric
  already, so it is scored *without* scale alignment (a zero flow has no median to align),
  and has no camera or depth numbers (those keys are omitted). ``constant_depth`` predicts
  one depth everywhere (median-aligned: the clip's median depth) and has depth keys only.
- Diagnostics (``uq4r.eval.diagnostics``, alignment-free): ``depth_pearson``,
  ``corr_px_median``, ``flow_cos_t1``, ``flow_epe_t1_unaligned``, and the flow split in view
  t's camera frame: ``flow_cos_t1_lateral`` (image-plane part), ``flow_axial_r_t1`` (optical axis).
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

# The protocol is implemented by concern; this module is its documentation and keeps every name
# it has always exported importable from here.
from uq4r.eval.aggregation import aggregate
from uq4r.eval.cli import _build_model, main
from uq4r.eval.clips import EVAL_SEED, load_folder_clips, synthetic_eval_clips
from uq4r.eval.evaluation import evaluate, write_report
from uq4r.eval.scoring import (
    CAMERA_KEYS,
    DEPTH_KEYS,
    PREDICTORS,
    TRACK_KEYS,
    dense_source_depth,
    evaluate_clip,
    gt_trajectory_kind,
)
from uq4r.eval.validation import validate_eval_clip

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

_ = _build_model  # re-exported for callers of the former private name (tests)
