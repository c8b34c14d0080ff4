"""WorldTrack numbers of one sequence and their means, under the ``official`` or the ``strict`` protocol.

``official`` follows St4RTrack (HavenFeng/St4RTrack, read from the mirror
zhaoliangzhang/St4RTrack) ``dust3r/track_eval_util.py::compute_average_pts_within_thresh``
(``scaling="global"``) and the aggregation at the end of ``dust3r/track_eval.py::eval_tapvid3d``:

- all T x M (frame, query) points enter, occluded ones and t = 0 included;
- scale ``median(max(||gt||, eps)) / max(median(max(||pred||, eps)), eps)``, eps = 1e-12, fitted
  on all points; the dynamic subset (GT path length > 0.01 m) refits its own;
- APD: the mean over 0.1 / 0.3 / 0.5 / 1.0 m of the share of points with distance **<=** the
  threshold (reported here in percent); EPE: the mean of the distances ``< inf``, ``inf`` when none;
- so one non-finite prediction makes the median NaN: the sequence scores APD 0, EPE inf;
- means over sequences: APDs over sequences where they are not NaN; EPEs (all points and
  dynamic) summed over those not NaN, divided by the number of sequences whose all-point EPE
  is not NaN: a sequence without a moving point adds 0 to the dynamic EPE's mean.

``strict`` changes only the quirks: the scale is fitted on finite predictions, a non-finite
prediction is a miss at every threshold and stays out of the EPE (``nonfinite_pct`` counts
them), and every mean skips the sequences where the number is undefined (NaN).

Scene flow has no public evaluator. ``flow_tau`` / ``flow_epe`` follow the paper's caption
(source = frame 0, all queries x targets with t = 0, one median scale on the flow vectors,
tau@0.1 m with ``<=``); on a mostly static clip more than half the GT flows are 0, the scale
is 0 and any prediction scores as zero motion. The ``flow_moving_*`` numbers cannot
collapse: only (query, t >= 1) pairs whose GT flow exceeds 0.02 m (the paper's moving
threshold), the scale fitted on them; ``flow_static_*`` are the other t >= 1 pairs, their
predicted flow scaled by the sequence's point scale (a zero GT flow fixes no scale; the model
gives points and flow in one scale), so a static point's predicted motion is its error.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from uq4r.geometry.motion import DYNAMIC_PATH_THRESHOLD_M, MOVING_THRESHOLD_M

__all__ = [
    "PROTOCOLS",
    "APD_THRESHOLDS_M",
    "FLOW_TAU_M",
    "SEQUENCE_KEYS",
    "median_scale",
    "apd_epe",
    "dynamic_mask",
    "score_sequence",
    "aggregate_sequences",
]

PROTOCOLS = ("official", "strict")
APD_THRESHOLDS_M = (0.1, 0.3, 0.5, 1.0)
FLOW_TAU_M = 0.1
EPS = 1e-12
SEQUENCE_KEYS = (
    "point_apd",
    "point_epe",
    "dyn_point_apd",
    "dyn_point_epe",
    "flow_tau",
    "flow_epe",
    "flow_moving_tau",
    "flow_moving_epe",
    "flow_static_tau",
    "flow_static_epe",
    "nonfinite_pct",
)
# official means whose denominator is the count of sequences with a non-NaN all-point EPE
_EPE_DENOMINATOR_KEYS = ("point_epe", "dyn_point_epe")


def _check(protocol: str) -> None:
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")


def median_scale(pred: np.ndarray, gt: np.ndarray, protocol: str = "official") -> float:
    """Median-norm scale of points (..., 3): eps-guarded as the official code; ``strict`` uses finite preds only."""
    _check(protocol)
    g = np.maximum(np.linalg.norm(gt.reshape(-1, 3), axis=-1), EPS)
    p = np.maximum(np.linalg.norm(pred.reshape(-1, 3), axis=-1), EPS)
    if protocol == "strict":
        ok = np.isfinite(p)
        if not ok.any():
            return math.nan
        p = p[ok]
    den = float(np.median(p))
    # Python's max(den, eps) of the official code keeps a NaN median (NaN < eps is False)
    den = EPS if den < EPS else den
    return float(np.median(g)) / den


def apd_epe(
    pred: np.ndarray, gt: np.ndarray, scale: float, thresholds: Sequence[float] = APD_THRESHOLDS_M
) -> tuple[float, float]:
    """(APD in %, EPE) of ``scale * pred`` vs gt, points (..., 3): ``<=`` thresholds; EPE over distances < inf."""
    d = np.linalg.norm(scale * pred.reshape(-1, 3) - gt.reshape(-1, 3), axis=-1)
    if d.size == 0:
        return math.nan, math.nan
    share = [(d <= float(t)).sum() / float(d.size) for t in thresholds]
    finite = d[d < np.inf]
    return float(np.mean(share)) * 100.0, float(finite.mean()) if finite.size else math.inf


def dynamic_mask(gt: np.ndarray) -> np.ndarray:
    """WorldTrack's dynamic queries (M,) of GT tracks (T, M, 3): path length over all frames > 0.01 m."""
    steps = np.linalg.norm(gt[1:] - gt[:-1], axis=-1)
    return steps.sum(axis=0) > DYNAMIC_PATH_THRESHOLD_M


def _scaled_metrics(
    pred: np.ndarray, gt: np.ndarray, protocol: str, thresholds: Sequence[float]
) -> tuple[float, float, float]:
    """(APD %, EPE, scale) after the protocol's median scale of pred/gt (K, 3)."""
    s = median_scale(pred, gt, protocol)
    if protocol == "strict" and math.isnan(s):
        return 0.0, math.inf, s
    a, e = apd_epe(pred, gt, s, thresholds)
    return a, e, s


def score_sequence(
    pred_points: np.ndarray, pred_flow: np.ndarray, gt: np.ndarray, protocol: str = "official"
) -> dict[str, float]:
    """All WorldTrack numbers of one sequence: predictions and GT tracks (T, M, 3) in frame 0's camera.

    Returns SEQUENCE_KEYS plus ``num_queries`` and ``num_dynamic``; undefined numbers are NaN.
    """
    _check(protocol)
    if pred_points.shape != gt.shape or pred_flow.shape != gt.shape or gt.ndim != 3 or gt.shape[-1] != 3:
        raise ValueError(f"predictions {pred_points.shape} / {pred_flow.shape} and GT {gt.shape} must all be (T, M, 3)")
    out: dict[str, float] = {k: math.nan for k in SEQUENCE_KEYS}
    out["point_apd"], out["point_epe"], point_scale = _scaled_metrics(pred_points, gt, protocol, APD_THRESHOLDS_M)
    dyn = dynamic_mask(gt)
    if dyn.any():
        a, e, _ = _scaled_metrics(pred_points[:, dyn], gt[:, dyn], protocol, APD_THRESHOLDS_M)
        out["dyn_point_apd"], out["dyn_point_epe"] = a, e
    gt_flow = gt - gt[:1]
    out["flow_tau"], out["flow_epe"], _ = _scaled_metrics(pred_flow, gt_flow, protocol, (FLOW_TAU_M,))
    later = np.arange(gt.shape[0])[:, None] >= 1
    moving = later & (np.linalg.norm(gt_flow, axis=-1) > MOVING_THRESHOLD_M)
    static = later & ~moving
    if moving.any():
        tau, e, _ = _scaled_metrics(pred_flow[moving], gt_flow[moving], protocol, (FLOW_TAU_M,))
        out["flow_moving_tau"], out["flow_moving_epe"] = tau, e
    if static.any():
        # a zero GT flow fixes no scale; the points' scale is the model's own metric scale (one for all outputs)
        out["flow_static_tau"], out["flow_static_epe"] = apd_epe(
            pred_flow[static], gt_flow[static], point_scale, (FLOW_TAU_M,)
        )
    bad = ~(np.isfinite(pred_points).all(-1) & np.isfinite(pred_flow).all(-1))
    out["nonfinite_pct"] = float(bad.mean()) * 100.0 if bad.size else math.nan
    out["num_queries"] = float(gt.shape[1])
    out["num_dynamic"] = float(dyn.sum())
    return out


def _mean_not_nan(values: np.ndarray) -> float:
    ok = ~np.isnan(values)
    return float(values[ok].mean()) if ok.any() else math.nan


def aggregate_sequences(per_seq: list[dict[str, Any]], protocol: str = "official") -> dict[str, float]:
    """Means over a subset's sequences (the protocol's denominators) -> {key: value, num_sequences, ...}."""
    _check(protocol)
    out: dict[str, float] = {}
    n = len(per_seq)
    col = {k: np.array([float(r.get(k, math.nan)) for r in per_seq], dtype=np.float64) for k in SEQUENCE_KEYS}
    cnt_epe = int((~np.isnan(col["point_epe"])).sum()) if n else 0
    for k in SEQUENCE_KEYS:
        v = col[k]
        if protocol == "official" and k in _EPE_DENOMINATOR_KEYS:
            ok = ~np.isnan(v)
            out[k] = float(v[ok].sum()) / cnt_epe if cnt_epe > 0 else math.nan
        else:
            out[k] = _mean_not_nan(v) if n else math.nan
    out["num_sequences"] = float(n)
    out["num_dynamic_sequences"] = float(sum(1 for r in per_seq if float(r.get("num_dynamic", 0)) > 0))
    return out
