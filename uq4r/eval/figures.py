"""Prediction-vs-ground-truth figure of one held-out clip: depth, motion, 2D tracks and cameras.

Written by ``uq4r quickstart`` (``comparison.png``) so a person sees at a glance what the
model learned: each row pairs a prediction with its ground truth at a readable size.

- depth of every view (ground truth | prediction, one colour scale per view; the
  prediction is median-scaled to the truth, as the depth metric does);
- motion of frame 0 -> last frame: |scene flow| per pixel (truth from the generator's
  scene when given, prediction from dense queries), on one colour scale;
- 2D tracks of the clip's frame-0 queries on the last frame: truth vs prediction, joined by
  a line per track (dynamic tracks first);
- camera centres top-down (x-z), truth vs prediction after Sim(3) alignment.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import torch

from uq4r.eval.diagnostics import gt_track_uv
from uq4r.eval.scoring import dense_source_depth
from uq4r.geometry import invert_extrinsics, normalized_to_pixel, pixel_grid
from uq4r.geometry.align import align_trajectory
from uq4r.geometry.motion import DYNAMIC_PATH_THRESHOLD_M, dynamic_track_mask, frame0_track_queries, tracks_from_queries

if TYPE_CHECKING:
    from uq4r.model import UniQuery4R

__all__ = ["comparison_figure"]


def _img(x: torch.Tensor) -> np.ndarray:
    return x.permute(1, 2, 0).clamp(0, 1).cpu().numpy()


def _depth_maps(
    model: UniQuery4R, enc: Any, clip: dict[str, Any], stride: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(true depth, predicted depth median-scaled to it, valid mask), each (T, H / stride, W / stride)."""
    pred_d = dense_source_depth(model, enc, stride)[0].cpu()
    gt_d = clip["depth"][:, ::stride, ::stride]
    valid = clip["depth_valid"][:, ::stride, ::stride]
    scale = (gt_d[valid].median() / pred_d[valid].median()).item() if bool(valid.any()) else 1.0
    return gt_d, pred_d * scale, valid


def _flow_maps(
    model: UniQuery4R, enc: Any, clip: dict[str, Any], scene: Any | None, stride: int
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """|scene flow| frame 0 -> last in metres (H / stride, W / stride): (predicted, true from ``scene`` or None)."""
    T, _, H, W = clip["images"].shape
    device = next(model.parameters()).device
    flow = model.query_dense(enc, s=0, t=T - 1, stride=stride, heads=["flow"]).require("flow")[0].norm(
        dim=-1
    ).cpu() * float(clip["scale"])
    if scene is None:
        return flow, None
    grid = pixel_grid(H, W, stride, device=device)
    hs, ws = -(-H // stride), -(-W // stride)
    g = scene.query(grid.cpu(), torch.zeros(grid.shape[0], dtype=torch.long), torch.full((grid.shape[0],), T - 1))
    return flow, (g["flow"].norm(dim=-1) * (g["query_valid"].float())).reshape(hs, ws)


def _draw_depth(axes: Any, gt_d: torch.Tensor, pred_d: torch.Tensor, valid: torch.Tensor) -> None:
    """Rows 0 and 1: true and predicted depth of every view, one colour scale per view."""
    for v in range(gt_d.shape[0]):
        lo, hi = np.percentile(gt_d[v][valid[v]].numpy(), [2, 98]) if bool(valid[v].any()) else (0.0, 1.0)
        axes[0, v].imshow(gt_d[v].numpy(), cmap="turbo_r", vmin=lo, vmax=hi)
        axes[0, v].set_title(f"view {v}: true depth", fontsize=10)
        axes[1, v].imshow(pred_d[v].numpy(), cmap="turbo_r", vmin=lo, vmax=hi)
        axes[1, v].set_title(f"view {v}: predicted depth", fontsize=10)


def _draw_motion(fig: Any, axes: Any, images: torch.Tensor, flow: torch.Tensor, gt_flow: torch.Tensor | None) -> None:
    """Row 2: the first and last frame, true and predicted |flow| on one colour scale."""
    T = images.shape[0]
    vmax = float(max(flow.max(), gt_flow.max() if gt_flow is not None else 0.0, 1e-6))
    axes[2, 0].imshow(_img(images[0]))
    axes[2, 0].set_title("frame 0", fontsize=10)
    axes[2, 1].imshow(_img(images[-1]))
    axes[2, 1].set_title(f"frame {T - 1}", fontsize=10)
    if gt_flow is not None:
        axes[2, 2].imshow(gt_flow.numpy(), cmap="magma", vmin=0, vmax=vmax)
        axes[2, 2].set_title(f"true |flow| 0->{T - 1} (m)", fontsize=10)
    im = axes[2, 3].imshow(flow.numpy(), cmap="magma", vmin=0, vmax=vmax)
    axes[2, 3].set_title(f"predicted |flow| 0->{T - 1} (m)", fontsize=10)
    fig.colorbar(im, ax=axes[2, 3], fraction=0.046, pad=0.02)


def _draw_tracks(ax: Any, model: UniQuery4R, enc: Any, clip: dict[str, Any], max_tracks: int) -> None:
    """True vs predicted 2D tracks of the frame-0 queries on the last frame, dynamic tracks first."""
    images = clip["images"]
    T, _, H, W = images.shape
    uv, s, t = frame0_track_queries(clip["query_uv"][None].to(next(model.parameters()).device), T)
    corr = tracks_from_queries(model.query(enc, uv, s, t, heads=["corr"]).require("corr"), T)[0].cpu()
    gt_uv = gt_track_uv(clip["trajectories"], clip["extrinsics"], clip["intrinsics"], H, W)
    dyn = dynamic_track_mask(clip["trajectories"].double(), DYNAMIC_PATH_THRESHOLD_M, clip["track_valid"].bool())
    order = torch.argsort(dyn.float(), descending=True, stable=True)[:max_tracks]
    p = normalized_to_pixel(corr[-1, order].double(), H, W).numpy()
    q = normalized_to_pixel(gt_uv[-1, order], H, W).numpy()
    ax.imshow(_img(images[-1]))
    for a, b in zip(p, q):
        ax.plot([a[0], b[0]], [a[1], b[1]], color="yellow", lw=0.8)
    ax.scatter(q[:, 0], q[:, 1], s=14, facecolors="none", edgecolors="lime", label="true")
    ax.scatter(p[:, 0], p[:, 1], s=14, marker="x", color="red", label="predicted")
    ax.set_xlim(0, W - 1), ax.set_ylim(H - 1, 0)
    ax.legend(loc="lower right", fontsize=7)
    ax.set_title(f"tracks from frame 0 on frame {T - 1}", fontsize=10)


def _draw_cameras(ax: Any, enc: Any, clip: dict[str, Any]) -> None:
    """True vs predicted camera centres top-down (x-z), the prediction Sim(3)-aligned when the path allows."""
    w2c, _ = enc.camera_matrices()
    pred_c2w = invert_extrinsics(w2c[0].double().cpu())
    gt_c2w = invert_extrinsics(clip["extrinsics"].double())
    try:
        aligned, _ = align_trajectory(pred_c2w, gt_c2w, "sim3")
    except ValueError:  # a static or degenerate camera path
        aligned = pred_c2w
    ax.axis("on")
    gc, pc = gt_c2w[:, :3, 3].numpy(), aligned[:, :3, 3].numpy()
    ax.plot(gc[:, 0], gc[:, 2], "o-", color="green", label="true")
    ax.plot(pc[:, 0], pc[:, 2], "x--", color="red", label="predicted (Sim3)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)", fontsize=8), ax.set_ylabel("z (m)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=7)
    ax.set_title("camera centres, top-down", fontsize=10)


@torch.no_grad()
def comparison_figure(
    model: torch.nn.Module,
    clip: dict[str, Any],
    path: str | os.PathLike,
    scene: Any | None = None,
    max_tracks: int = 48,
) -> Path:
    """Draw the figure for an evaluation clip (see ``uq4r.eval.protocols``) -> the PNG path."""
    # imported on first use: uq4r.eval imports every module, so matplotlib at the top would load with `import uq4r`
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    images = clip["images"]
    T = images.shape[0]
    model = cast("UniQuery4R", model)  # duck-typed: any module with UniQuery4R's encode/query interface
    device = next(model.parameters()).device
    model.eval()
    enc = model.encode(images[None].to(device))
    stride = 2
    gt_d, pred_d, valid = _depth_maps(model, enc, clip, stride)
    flow, gt_flow = _flow_maps(model, enc, clip, scene, stride)

    cols = max(T, 4)
    fig, axes = plt.subplots(4, cols, figsize=(3.0 * cols, 12.4), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    _draw_depth(axes, gt_d, pred_d, valid)
    _draw_motion(fig, axes, images, flow, gt_flow)
    if "trajectories" in clip:
        _draw_tracks(axes[3, 0], model, enc, clip, max_tracks)
    if enc.cameras and T >= 3:
        _draw_cameras(axes[3, 1], enc, clip)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path
