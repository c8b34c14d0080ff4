"""PointOdyssey reader (dataset ``pointodyssey``).

Layout per sequence: ``rgbs/rgb_%05d.jpg|png``, ``depths/depth_%05d.png`` (uint16, metres =
value / 65535 * 1000), ``anno.npz`` with ``trajs_2d`` (T,N,2) pixels, ``trajs_3d`` (T,N,3)
world, ``valids`` and ``visibs`` (T,N), ``intrinsics`` (T,3,3), ``extrinsics`` (T,4,4)
world-to-camera. Some released sequences hold NaN trajectories: those tracks become invalid
(warning); a sequence with a missing key or wrong shapes is skipped with a warning (or raises
with ``strict=True``).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor

from uq4r.data.formats import resolve_root, scan_sequences
from uq4r.data.sampler import ClipDataset, RawClip
from uq4r.data.video import read_image
from uq4r.registry import DATASETS

__all__ = ["PointOdysseyDataset", "read_pointodyssey_anno", "read_depth_png_u16"]

_KEYS = ("trajs_2d", "trajs_3d", "valids", "visibs", "intrinsics", "extrinsics")


def read_depth_png_u16(path: Path, max_depth_m: float = 1000.0) -> Tensor:
    """uint16 depth PNG -> (H,W) metres (value / 65535 * max_depth_m)."""
    d = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH)
    if d is None:
        raise OSError(f"cannot read depth {path}")
    return torch.from_numpy(d.astype(np.float32) / 65535.0 * max_depth_m)


def read_pointodyssey_anno(path: Path) -> dict[str, np.ndarray]:
    """Load and check anno.npz: the six keys with consistent (T,N) shapes; NaN tracks are kept (caller masks)."""
    with np.load(path, allow_pickle=False) as d:
        missing = [k for k in _KEYS if k not in d.files]
        if missing:
            raise KeyError(f"{path}: missing key(s) {missing} (has {sorted(d.files)})")
        a = {k: np.asarray(d[k]) for k in _KEYS}
    T, N = a["trajs_3d"].shape[:2] if a["trajs_3d"].ndim == 3 else (-1, -1)
    want = {
        "trajs_2d": (T, N, 2),
        "trajs_3d": (T, N, 3),
        "valids": (T, N),
        "visibs": (T, N),
        "intrinsics": (T, 3, 3),
        "extrinsics": (T, 4, 4),
    }
    for k, shape in want.items():
        if a[k].shape != shape:
            raise ValueError(f"{path}: '{k}' must have shape {shape} (T={T}, N={N}), got {a[k].shape}")
    return a


@DATASETS.register("pointodyssey", test_config={"root": "synthetic", "num_views": 3, "num_queries": 32})
class PointOdysseyDataset(ClipDataset):
    """PointOdyssey sequences under ``root`` (a sequence folder or a folder of them)."""

    dataset_name = "pointodyssey"

    def __init__(self, root: str, strict: bool = False, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        root_p = resolve_root(root, "pointodyssey")
        seqs = [root_p] if (root_p / "anno.npz").exists() else sorted(p.parent for p in root_p.glob("*/anno.npz"))

        def read(seq: Path) -> tuple[Path, list[Path], dict]:
            anno = read_pointodyssey_anno(seq / "anno.npz")
            rgbs = sorted((seq / "rgbs").glob("rgb_*.*"))
            T = anno["trajs_3d"].shape[0]
            if len(rgbs) != T:
                raise ValueError(f"{seq}: {len(rgbs)} images in rgbs/ but annotations for {T} frames")
            bad = ~np.isfinite(anno["trajs_3d"]).all(-1)
            if bad.any():
                warnings.warn(
                    f"{seq}: {int(bad.any(0).sum())} trajectories contain NaN/inf; masked as invalid", stacklevel=4
                )
            if bad.all():
                raise ValueError(f"{seq}: every trajectory is NaN")
            return seq, rgbs, anno

        self.sequences.extend(
            scan_sequences("pointodyssey", seqs, read, strict, f"no readable PointOdyssey sequences under {root_p}")
        )

    def sequence_length(self, i: int) -> int:
        """Number of frames of sequence i."""
        return len(self.sequences[i][1])

    def load_frames(self, i: int, frames: Tensor) -> RawClip:
        """Views ``frames`` of sequence i (tracks in PointOdyssey's world frame)."""
        seq, rgbs, a = self.sequences[i]
        f = frames.numpy()
        images = torch.stack([read_image(rgbs[k]) for k in f])
        dpaths = [seq / "depths" / f"depth_{k:05d}.png" for k in f]
        depth = torch.stack([read_depth_png_u16(p) for p in dpaths]) if all(p.exists() for p in dpaths) else None
        return RawClip(
            images=images,
            intrinsics=torch.from_numpy(a["intrinsics"][f]).float(),
            extrinsics=torch.from_numpy(a["extrinsics"][f]).float(),
            depth=depth,
            tracks_3d=torch.from_numpy(a["trajs_3d"][f]).float(),
            tracks_2d=torch.from_numpy(a["trajs_2d"][f]).float(),
            track_visible=torch.from_numpy(a["visibs"][f]).bool(),
            track_valid=torch.from_numpy(a["valids"][f]).bool(),
            name=seq.name,
        )
