"""Long inputs: overlapping windows, each predicted on its own, chained into frame 0's coordinates.

Every window is a separate clip for the model, so its outputs live in *its* first frame's
camera and at *its* scale. Window k is mapped into the frame (and scale) of the first
window by the Sim(3) ``X_0 = s R X_k + t`` fitted with Umeyama (``uq4r.eval.align.umeyama``)
on the overlapping frames' dense world points: the same pixel of the same frame is one
correspondence, so no matching is needed. Points with low depth confidence (below the
``conf_percentile`` of either window) are left out of the fit.

How each product is merged (a frame belongs to the earliest window that holds it):

- cameras, depth, depth confidence, images: from the owning window, after the Sim(3)
  (``R_c' = R_c R^T``, ``t_c' = s t_c - R_c R^T t``; depth times ``s``);
- scene flow of pair (n, n+1): from the earliest window holding both frames, rotated and
  scaled (``s R dP``); the clip's last frame uses the last window's reverse pair; motion
  masks are recomputed from the merged flow;
- tracks: window k re-seeds the tracks at the last frame it shares with window k-1 (the
  hand-off frame), from their 2D positions there; 3D positions go through the Sim(3).

Limits: windows must overlap by at least one frame (>= 3 recommended: the fit uses the
overlap's points, and a single frame's points can be nearly planar); errors of the fit
accumulate along the chain (no global optimisation, no loop closure); a track occluded at a
hand-off frame is marked invisible from there on (its 2D position there is a guess);
points that leave the view are not re-found later; the track source frame must lie in
the first window.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from uq4r.eval.align import umeyama
from uq4r.eval.motion import motion_masks_from_flow
from uq4r.export import world_points

__all__ = ["window_ranges", "sim3_matrix", "transform_prediction", "fit_overlap_sim3", "predict_windows"]

_PER_FRAME = ("images", "extrinsics_w2c", "intrinsics", "depth", "depth_conf")
_TRACK = ("tracks_3d", "tracks_2d", "track_visibility", "track_vis_prob", "track_conf")


def window_ranges(n_frames: int, window: int, overlap: int) -> list[tuple[int, int]]:
    """[start, end) frame ranges of length ``window`` covering n_frames, consecutive ones sharing >= ``overlap`` frames."""
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    if window < 2 or not 1 <= overlap < window:
        raise ValueError(f"need window >= 2 and 1 <= overlap < window, got window={window}, overlap={overlap}")
    if n_frames <= window:
        return [(0, n_frames)]
    step = window - overlap
    out = [(0, window)]
    while out[-1][1] < n_frames:
        # the last window is pulled back to full length (it then overlaps more than asked)
        s = min(out[-1][0] + step, n_frames - window)
        out.append((s, s + window))
    return out


def sim3_matrix(s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(scale, R (3, 3), t (3,)) -> 4x4 matrix [[s R, t], [0, 1]] mapping X_k to X_0."""
    M = np.eye(4)
    M[:3, :3] = float(s) * np.asarray(R, dtype=np.float64)
    M[:3, 3] = np.asarray(t, dtype=np.float64)
    return M


def transform_prediction(pred: dict[str, np.ndarray], s: float, R: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
    """Express a window's predictions (docs/predict.md keys) in another frame: X' = s R X + t -> new dict."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.shape != (3, 3) or t.shape != (3,) or not s > 0:
        raise ValueError(f"need R (3, 3), t (3,), s > 0; got {R.shape}, {t.shape}, {s}")
    out = dict(pred)
    E = np.asarray(pred["extrinsics_w2c"], dtype=np.float64)
    Rc, tc = E[:, :3, :3], E[:, :3, 3]
    E2 = np.zeros_like(E)
    E2[:, :3, :3] = Rc @ R.T
    E2[:, :3, 3] = s * tc - np.einsum("tij,j->ti", Rc @ R.T, t)
    E2[:, 3, 3] = 1.0
    out["extrinsics_w2c"] = E2.astype(np.float32)
    out["depth"] = (pred["depth"] * s).astype(np.float32)
    out["tracks_3d"] = (s * np.asarray(pred["tracks_3d"], dtype=np.float64) @ R.T + t).astype(np.float32)
    out["flow"] = (s * np.asarray(pred["flow"], dtype=np.float64) @ R.T).astype(np.float32)
    return out


def _select(conf_a: np.ndarray, conf_b: np.ndarray, ok: np.ndarray, percentile: float, max_points: int) -> np.ndarray:
    good = ok.copy()
    if good.sum() >= 3:
        good &= (conf_a >= np.percentile(conf_a[ok], percentile)) & (conf_b >= np.percentile(conf_b[ok], percentile))
    idx = np.flatnonzero(good.reshape(-1))
    if idx.size > max_points:  # an even subsample keeps the fit cheap and deterministic
        idx = idx[np.linspace(0, idx.size - 1, max_points).round().astype(np.int64)]
    return idx


def fit_overlap_sim3(
    ref: dict[str, np.ndarray],
    win: dict[str, np.ndarray],
    conf_percentile: float = 30.0,
    max_points: int = 50_000,
) -> tuple[float, np.ndarray, np.ndarray, float]:
    """Sim(3) X_ref = s R X_win + t from the same frames' depth (F, H, W), K (F, 3, 3), w2c (F, 4, 4), depth_conf
    in two prediction dicts -> (s, R (3, 3), t (3,), RMS residual in ref units)."""
    for k in ("depth", "intrinsics", "extrinsics_w2c", "depth_conf"):
        if np.shape(ref[k]) != np.shape(win[k]):
            raise ValueError(f"overlap '{k}' differs in shape: {np.shape(ref[k])} vs {np.shape(win[k])}")
    p_ref = world_points(ref["depth"], ref["intrinsics"], ref["extrinsics_w2c"]).astype(np.float64)
    p_win = world_points(win["depth"], win["intrinsics"], win["extrinsics_w2c"]).astype(np.float64)
    ok = (
        np.isfinite(p_ref).all(-1)
        & np.isfinite(p_win).all(-1)
        & (ref["depth"] > 0)
        & (win["depth"] > 0)
        & np.isfinite(ref["depth_conf"])
        & np.isfinite(win["depth_conf"])
    )
    idx = _select(ref["depth_conf"], win["depth_conf"], ok, conf_percentile, max_points)
    if idx.size < 3:
        raise ValueError(f"window alignment needs >= 3 valid overlapping points, found {idx.size}")
    src, dst = p_win.reshape(-1, 3)[idx], p_ref.reshape(-1, 3)[idx]
    R_t, t_t, s = umeyama(torch.from_numpy(src), torch.from_numpy(dst), with_scale=True)
    R, t = R_t.numpy(), t_t.numpy()
    resid = float(np.sqrt(np.mean(np.sum((s * src @ R.T + t - dst) ** 2, axis=-1))))
    return float(s), R, t, resid


def predict_windows(
    predictor: Any,
    frames: torch.Tensor,
    window: int,
    overlap: int,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, np.ndarray]:
    """Frames (T, 3, H, W) -> predictions (docs/predict.md keys) of all T frames in window 0's frame.

    ``predictor`` needs ``predict(frames, track_points=None, track_source=None, progress=None)``
    and ``options`` (``track_source``, ``conf_percentile``, ``metres_per_unit``,
    ``motion_threshold_m``). With T <= window this is one ``predict`` call plus the
    ``windows`` / ``window_sim3`` keys.
    """
    if frames.ndim != 4 or frames.shape[1] != 3:
        raise ValueError(f"frames must be (T, 3, H, W), got shape {tuple(frames.shape)}")
    T = frames.shape[0]
    ranges = window_ranges(T, window, overlap)
    opt = predictor.options
    src = int(opt.track_source)
    if not 0 <= src < ranges[0][1]:
        raise ValueError(f"track_source {src} must lie in the first window [0, {ranges[0][1]})")

    def stage(k: int):
        if progress is None or len(ranges) == 1:
            return progress
        return lambda name, done, total: progress(f"window {k + 1}/{len(ranges)} {name}", done, total)

    first = predictor.predict(frames[ranges[0][0] : ranges[0][1]], track_source=src, progress=stage(0))
    eye = np.eye(4)
    if len(ranges) == 1:
        first["windows"] = np.asarray(ranges, dtype=np.int64)
        first["window_sim3"] = eye[None].copy()
        return first

    merged: dict[str, np.ndarray] = {}
    for key in _PER_FRAME + _TRACK + ("flow",):
        a = first[key]
        merged[key] = np.zeros((T, *a.shape[1:]), dtype=a.dtype)
    for key in (
        "track_queries",
        "track_source",
        "flow_stride",
        "metres_per_unit",
        "motion_threshold_m",
        "image_size",
        "original_size",
    ):
        merged[key] = first[key]
    owned = np.zeros(T, dtype=bool)
    flow_done = np.zeros(T, dtype=bool)
    sims = []
    for k, (a, b) in enumerate(ranges):
        if k == 0:
            pred, sim = first, (1.0, np.eye(3), np.zeros(3))
        else:
            prev_end = ranges[k - 1][1]
            handoff = prev_end - 1  # last frame the merged result already holds
            pred = predictor.predict(
                frames[a:b], track_points=merged["tracks_2d"][handoff], track_source=handoff - a, progress=stage(k)
            )
            ov = slice(0, prev_end - a)
            ref = {key: merged[key][a:prev_end] for key in ("depth", "intrinsics", "extrinsics_w2c", "depth_conf")}
            winv = {key: pred[key][ov] for key in ref}
            s, R, t, _ = fit_overlap_sim3(ref, winv, float(opt.conf_percentile))
            pred = transform_prediction(pred, s, R, t)
            sim = (s, R, t)
            # a track hidden at the hand-off was re-seeded from a guessed position
            pred["track_visibility"] = pred["track_visibility"] & merged["track_visibility"][handoff][None]
        sims.append(sim3_matrix(*sim))
        mine = np.arange(a, b)[~owned[a:b]]
        for key in _PER_FRAME + _TRACK:
            merged[key][mine] = pred[key][mine - a]
        owned[a:b] = True
        # flow of pair (n, n+1) needs both frames in the window: local frames 0 .. len-2
        fmine = np.arange(a, b - 1)[~flow_done[a : b - 1]]
        merged["flow"][fmine] = pred["flow"][fmine - a]
        flow_done[fmine] = True
    merged["flow"][T - 1] = pred["flow"][-1]  # the closing reverse pair (T-1, T-2) of the last window
    n = np.arange(T)
    merged["flow_pairs"] = np.stack([n, np.where(n < T - 1, n + 1, T - 2)], axis=-1).astype(np.int64)
    merged["motion_mask"] = motion_masks_from_flow(
        merged["flow"], scale=float(opt.metres_per_unit), threshold=float(opt.motion_threshold_m)
    ).numpy()
    merged["frame_indices"] = np.arange(T, dtype=np.int64)
    merged["windows"] = np.asarray(ranges, dtype=np.int64)
    merged["window_sim3"] = np.stack(sims)
    return merged
