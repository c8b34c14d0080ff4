"""Estimated vs true camera trajectories of held-out clips, with the rows a camera head must beat.

Written by ``uq4r quickstart`` as ``cameras.png``: one panel per clip (its camera motion in the
title), camera centres seen from above (x-z of view 0's frame): the truth, the camera head, the
pose solver on the model's own queries, the static camera and the constant-velocity camera, each
Sim(3)-aligned to the truth as ATE aligns it (a trajectory with one centre is drawn at the
truth's centroid, the alignment's limit).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from uq4r.geometry import invert_extrinsics
from uq4r.geometry.align import align_trajectory

__all__ = ["camera_trajectories", "camera_trajectories_figure"]


def _aligned_centres(pred_w2c: Tensor, gt_w2c: Tensor) -> np.ndarray:
    """(T, 3) predicted camera centres Sim(3)-aligned to the truth (the centroid where alignment is undefined)."""
    P, G = invert_extrinsics(pred_w2c.double()), invert_extrinsics(gt_w2c.double())
    try:
        A, _ = align_trajectory(P, G, "sim3")
        return A[:, :3, 3].numpy()
    except ValueError:
        return G[:, :3, 3].mean(0, keepdim=True).expand(P.shape[0], 3).numpy()


@torch.no_grad()
def camera_trajectories(model: Any, clips: Sequence[dict[str, Any]]) -> list[dict[str, np.ndarray]]:
    """Per clip {row: (T, 3) aligned camera centres} for truth, head, pose_from_queries, static, constant velocity."""
    from uq4r.eval import camera_baselines as cb
    from uq4r.eval.evaluation import with_leave_one_out_steps

    out = []
    device = next(model.parameters()).device
    for c in with_leave_one_out_steps(clips):  # a loop over clips: each is one encode
        G = c["extrinsics"].double()
        T = G.shape[0]
        enc = model.encode(c["images"][None].to(device=device, dtype=torch.float32))
        rows = {"truth": invert_extrinsics(G)[:, :3, 3].numpy()}
        if enc.cameras:
            rows["camera head"] = _aligned_centres(enc.camera_matrices()[0][0].cpu(), G)
            rows["pose from queries"] = _aligned_centres(cb.pose_from_queries(model, enc), G)
        rows["static camera"] = _aligned_centres(cb.static_camera(T), G)
        if c.get("constant_velocity_step") is not None:
            rows["constant velocity"] = _aligned_centres(cb.constant_velocity(T, c["constant_velocity_step"]), G)
        out.append(rows)
    return out


_STYLE = {
    "truth": ("k", "o", 2.0),
    "camera head": ("tab:red", "^", 1.5),
    "pose from queries": ("tab:blue", "s", 1.2),
    "static camera": ("tab:gray", "x", 1.0),
    "constant velocity": ("tab:green", "+", 1.0),
}


def camera_trajectories_figure(
    model: Any, clips: Sequence[dict[str, Any]], path: str | os.PathLike, max_clips: int = 4
) -> None:
    """Draw ``camera_trajectories`` of up to ``max_clips`` clips (one panel each) into a PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    clips = list(clips)[: int(max_clips)]
    if not clips:
        raise ValueError("no clips to draw")
    trajs = camera_trajectories(model, clips)
    fig, axes = plt.subplots(1, len(clips), figsize=(4.0 * len(clips), 4.0), squeeze=False)
    for ax, c, rows in zip(axes[0], clips, trajs):
        for name, xyz in rows.items():
            colour, marker, lw = _STYLE[name]
            ax.plot(xyz[:, 0], xyz[:, 2], color=colour, marker=marker, lw=lw, ms=5, label=name)
        ax.set_title(f"{c.get('camera_motion', 'clip')} (seed {c.get('seed', '-')})")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("z (m)")
        ax.set_aspect("equal", adjustable="datalim")
    axes[0][0].legend(fontsize=7, loc="best")
    fig.suptitle("Camera centres from above, Sim(3)-aligned to the truth")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
