"""CoTracker3-Kubric export reader (dataset ``kubric``).

Per sequence ``<seq>/frames/*.png`` and ``<seq>/<seq>.npy`` (a pickled dict) with CoTracker's
``coords`` (N,T,2) pixels and ``visibility`` (N,T) (True = visible; pass
``visibility_is_occlusion=True`` for exports storing occlusion flags), plus the 4-D keys
``tracks_3d`` (T,N,3) world, ``intrinsics`` (T,3,3), ``extrinsics`` (T,4,4) world-to-camera
and optional ``depths`` (T,H,W) metres. Without ``tracks_3d`` a track's 3-D position is lifted
from the depth map at its (rounded) 2-D position where it is visible, and is invalid elsewhere.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from uq4r.data.formats import resolve_root, scan_sequences
from uq4r.data.sampler import ClipDataset, RawClip, unproject_pixels
from uq4r.data.video import list_images, read_image
from uq4r.geometry import invert_extrinsics, transform_points
from uq4r.registry import DATASETS

__all__ = ["KubricDataset", "read_kubric_annotation"]


def read_kubric_annotation(path: Path) -> dict[str, np.ndarray]:
    """Load a CoTracker-Kubric ``.npy`` dict and check its keys and shapes."""
    ann = np.load(path, allow_pickle=True)
    ann = ann.item() if ann.dtype == object and ann.shape == () else ann
    if not isinstance(ann, dict):
        raise ValueError(f"{path}: expected a pickled dict, got {type(ann).__name__}")
    missing = [k for k in ("coords", "visibility", "intrinsics", "extrinsics") if k not in ann]
    if missing:
        raise KeyError(f"{path}: missing key(s) {missing} (has {sorted(ann)})")
    if "tracks_3d" not in ann and "depths" not in ann:
        raise KeyError(f"{path}: needs 'tracks_3d' or 'depths' for 3-D supervision")
    N, T = np.asarray(ann["coords"]).shape[:2]
    want = {
        "coords": (N, T, 2),
        "visibility": (N, T),
        "intrinsics": (T, 3, 3),
        "extrinsics": (T, 4, 4),
        "tracks_3d": (T, N, 3),
    }
    for k, shape in want.items():
        if k in ann and np.asarray(ann[k]).shape != shape:
            raise ValueError(f"{path}: '{k}' must have shape {shape}, got {np.asarray(ann[k]).shape}")
    return ann


@DATASETS.register("kubric", test_config={"root": "synthetic", "num_views": 3, "num_queries": 32})
class KubricDataset(ClipDataset):
    """CoTracker3-Kubric style sequences under ``root``."""

    dataset_name = "kubric"

    def __init__(self, root: str, visibility_is_occlusion: bool = False, strict: bool = False, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        root_p = resolve_root(root, "kubric")
        self.visibility_is_occlusion = bool(visibility_is_occlusion)
        seqs = (
            [root_p]
            if (root_p / f"{root_p.name}.npy").exists()
            else sorted(p for p in root_p.iterdir() if p.is_dir() and (p / f"{p.name}.npy").exists())
        )

        def read(seq: Path) -> tuple[Path, list[Path], dict]:
            ann = read_kubric_annotation(seq / f"{seq.name}.npy")
            frames = list_images(seq / "frames")
            if len(frames) != ann["coords"].shape[1]:
                raise ValueError(f"{seq}: {len(frames)} frames but tracks for {ann['coords'].shape[1]}")
            return seq, frames, ann

        self.sequences.extend(
            scan_sequences("kubric", seqs, read, strict, f"no readable Kubric sequences under {root_p}")
        )

    def sequence_length(self, i: int) -> int:
        """Number of frames of sequence i."""
        return len(self.sequences[i][1])

    def load_frames(self, i: int, frames: Tensor) -> RawClip:
        """Views ``frames`` of sequence i."""
        seq, files, a = self.sequences[i]
        f = frames.numpy()
        images = torch.stack([read_image(files[k]) for k in f])
        K = torch.from_numpy(np.asarray(a["intrinsics"], dtype=np.float32)[f])
        E = torch.from_numpy(np.asarray(a["extrinsics"], dtype=np.float32)[f])
        t2 = torch.from_numpy(np.asarray(a["coords"], dtype=np.float32)[:, f]).transpose(0, 1).contiguous()
        vis = torch.from_numpy(np.asarray(a["visibility"]).astype(bool)[:, f]).T.contiguous()
        if self.visibility_is_occlusion:
            vis = ~vis
        depth = torch.from_numpy(np.asarray(a["depths"], dtype=np.float32)[f]) if "depths" in a else None
        if "tracks_3d" in a:
            t3 = torch.from_numpy(np.asarray(a["tracks_3d"], dtype=np.float32)[f])
            valid = torch.isfinite(t3).all(-1)
        else:
            if depth is None:  # 3-D tracks come from unprojecting the 2-D ones through the depth maps
                raise ValueError(f"{seq}: the annotation has neither 'tracks_3d' nor 'depths'")
            L, N = t2.shape[:2]
            H, W = images.shape[-2:]
            px = t2.round().long()
            inside = (px[..., 0] >= 0) & (px[..., 0] < W) & (px[..., 1] >= 0) & (px[..., 1] < H)
            px = torch.stack([px[..., 0].clamp(0, W - 1), px[..., 1].clamp(0, H - 1)], -1)
            view = torch.arange(L)[:, None].expand(L, N)
            z = depth[view, px[..., 1], px[..., 0]]
            valid = vis & inside & (z > 0)
            cam = unproject_pixels(t2.reshape(-1, 2), z.reshape(-1), K[view.reshape(-1)]).reshape(L, N, 3)
            t3 = transform_points(invert_extrinsics(E), cam)
        return RawClip(
            images=images,
            intrinsics=K,
            extrinsics=E,
            depth=depth,
            tracks_3d=t3,
            tracks_2d=t2,
            track_visible=vis,
            track_valid=valid,
            name=seq.name,
        )
