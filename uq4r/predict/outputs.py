"""Output of ``uq4r predict``: predictions.npz, PLY point clouds and pictures (docs/predict.md lists them)."""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from uq4r.predict.options import PredictOptions

__all__ = ["write_outputs"]

ProgressFn = Callable[[str, int, int], None]


def _frame_mask_full(mask: np.ndarray, stride: int, H: int, W: int) -> np.ndarray:
    """Flow-grid masks (T, hf, wf) -> per-pixel masks (T, H, W) by nearest grid point (pixel // stride)."""
    return mask[:, np.arange(H) // stride][:, :, np.arange(W) // stride]


def _letterbox(img: np.ndarray, H: int, W: int) -> np.ndarray:
    """Fit an RGB image (h, w, 3) into (H, W, 3) keeping its aspect, padded with white."""
    h, w = img.shape[:2]
    f = min(H / h, W / w)
    nh, nw = max(1, int(round(h * f))), max(1, int(round(w * f)))
    out = np.full((H, W, 3), 255, np.uint8)
    y, x = (H - nh) // 2, (W - nw) // 2
    out[y : y + nh, x : x + nw] = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
    return out


def write_outputs(
    pred: Mapping[str, np.ndarray],
    out_dir: str | os.PathLike,
    options: PredictOptions,
    progress: ProgressFn | None = None,
) -> dict[str, Any]:
    """Write predictions.npz, PLY clouds and pictures into ``out_dir`` (must exist) -> summary of written files."""
    from uq4r import export, viz

    out = Path(out_dir)
    export.save_predictions(out / "predictions.npz", pred)
    images, depth, conf = pred["images"], pred["depth"], pred["depth_conf"]
    T, H, W = depth.shape
    stride = int(pred["flow_stride"])
    dyn = _frame_mask_full(pred["motion_mask"], stride, H, W)
    pts = export.world_points(depth, pred["intrinsics"], pred["extrinsics_w2c"])
    good = np.isfinite(pts).all(-1) & np.isfinite(conf) & (depth > 0)
    if good.any():
        good &= conf >= np.percentile(conf[good], options.conf_percentile)
    # static points fused across all views; dynamic points only make sense per frame
    (out / "points").mkdir()
    static = good & ~dyn
    sel = np.flatnonzero(static.reshape(-1))
    if sel.size > options.max_fused_points:
        sel = np.sort(np.random.default_rng(0).choice(sel, options.max_fused_points, replace=False))
    export.write_ply(
        out / "points" / "static_fused.ply", pts.reshape(-1, 3)[sel], images.reshape(-1, 3)[sel], conf.reshape(-1)[sel]
    )
    for t in range(T):
        m = good[t] & dyn[t]
        export.write_ply(out / "points" / f"dynamic_{t:04d}.ply", pts[t][m], images[t][m], conf[t][m])
    if progress is not None:
        progress("write", 1, 4)

    for sub in ("tracks", "depth", "motion"):
        (out / sub).mkdir()
    colours = viz.track_colors(pred["tracks_2d"].shape[1])
    track_frames = []
    for t in range(T):
        img = viz.draw_tracks(images[t], pred["tracks_2d"], pred["track_visibility"], t, colours)
        viz.write_png(out / "tracks" / f"tracks_{t:04d}.png", img)
        track_frames.append(img)
    viz.write_video(out / "tracks.mp4", track_frames, fps=options.fps)
    if progress is not None:
        progress("write", 2, 4)
    valid = np.isfinite(depth) & (depth > 0)
    lo = float(np.percentile(depth[valid], 2)) if valid.any() else None
    hi = float(np.percentile(depth[valid], 98)) if valid.any() else None
    depth_imgs = []
    for t in range(T):  # one shared range so colours compare across frames
        dimg = viz.colorize_depth(depth[t], vmin=lo, vmax=hi)
        viz.write_png(out / "depth" / f"depth_{t:04d}.png", dimg)
        depth_imgs.append(dimg)
        viz.write_png(out / "motion" / f"motion_{t:04d}.png", viz.overlay_mask(images[t], pred["motion_mask"][t]))
    if progress is not None:
        progress("write", 3, 4)
    traj = viz.plot_trajectory_topdown(pred["extrinsics_w2c"], out / "trajectory.png")
    mid = T // 2
    panels = [
        (f"frame {int(pred['frame_indices'][mid])}", images[mid]),
        ("depth", depth_imgs[mid]),
        ("tracks", track_frames[mid]),
        ("motion mask", viz.overlay_mask(images[mid], pred["motion_mask"][mid])),
        ("cameras (top-down)", _letterbox(traj, H, W)),
    ]
    viz.write_png(out / "overview.png", viz.overview(panels, columns=min(5, len(panels))))
    if progress is not None:
        progress("write", 4, 4)
    return {
        "frames": T,
        "image_size": [H, W],
        "tracks": int(pred["tracks_2d"].shape[1]),
        "static_points": int(sel.size),
        "dynamic_points": int((good & dyn).sum()),
    }
