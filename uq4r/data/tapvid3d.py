"""TAPVid-3D reader (dataset ``tapvid3d``), including the WorldTrack variant.

One ``.npz`` per clip: ``images_jpeg_bytes`` (T,) JPEG bytes, ``tracks_XYZ`` (T,N,3) in each
frame's camera frame, ``visibility`` (T,N), ``queries_xyt`` (N,3), ``fx_fy_cx_cy`` (4,);
optional ``extrinsics_w2c`` (T,4,4) and (WorldTrack) ``depth_map`` (T,H,W) metres. Without
extrinsics the camera is taken as static (identity), so "flow" then also contains camera
motion -- the only reading the file allows. The principal point is taken as given (OpenCV,
pixel centres).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor

from uq4r.data.formats import resolve_root, scan_sequences
from uq4r.data.sampler import ClipDataset, RawClip
from uq4r.geometry import invert_extrinsics, transform_points
from uq4r.registry import DATASETS

__all__ = ["TapVid3DDataset", "read_tapvid3d"]

_REQUIRED = ("images_jpeg_bytes", "tracks_XYZ", "visibility", "queries_xyt", "fx_fy_cx_cy")


def _decode(buf: Any) -> Tensor:
    img = cv2.imdecode(np.frombuffer(bytes(buf), dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("undecodable JPEG frame")
    return torch.from_numpy(cv2.cvtColor(img, cv2.COLOR_BGR2RGB)).permute(2, 0, 1).float() / 255.0


def read_tapvid3d(path: Path, frames: Tensor | None = None, name: str | None = None) -> RawClip:
    """Read a TAPVid-3D npz (all frames, or ``frames`` (L,)) as a RawClip in the world of extrinsics_w2c."""
    with np.load(path, allow_pickle=True) as d:
        missing = [k for k in _REQUIRED if k not in d.files]
        if missing:
            raise KeyError(f"{path}: missing key(s) {missing} (has {sorted(d.files)})")
        a = {k: d[k] for k in d.files}
    xyz, vis = a["tracks_XYZ"], a["visibility"]
    T = len(a["images_jpeg_bytes"])
    if xyz.ndim != 3 or xyz.shape[0] != T or xyz.shape[2] != 3:
        raise ValueError(f"{path}: 'tracks_XYZ' must be (T={T},N,3), got {xyz.shape}")
    if vis.shape != xyz.shape[:2]:
        raise ValueError(f"{path}: 'visibility' must be {xyz.shape[:2]}, got {vis.shape}")
    if np.asarray(a["fx_fy_cx_cy"]).shape != (4,):
        raise ValueError(f"{path}: 'fx_fy_cx_cy' must have 4 numbers, got shape {np.asarray(a['fx_fy_cx_cy']).shape}")
    f = np.arange(T) if frames is None else frames.numpy()
    images = torch.stack([_decode(a["images_jpeg_bytes"][k]) for k in f])
    fx, fy, cx, cy = (float(v) for v in a["fx_fy_cx_cy"])
    K = torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]).expand(len(f), 3, 3).clone()
    if "extrinsics_w2c" in a:
        E = torch.from_numpy(np.asarray(a["extrinsics_w2c"], dtype=np.float32))
        if E.shape != (T, 4, 4):
            raise ValueError(f"{path}: 'extrinsics_w2c' must be ({T},4,4), got {tuple(E.shape)}")
        E = E[f]
    else:
        E = torch.eye(4).repeat(len(f), 1, 1)
    cam = torch.from_numpy(np.asarray(xyz[f], dtype=np.float32))
    world = transform_points(invert_extrinsics(E), torch.nan_to_num(cam))
    finite = torch.from_numpy(np.isfinite(xyz[f]).all(-1))
    world = torch.where(finite[..., None], world, torch.full_like(world, float("nan")))
    depth = None
    if "depth_map" in a:
        depth = torch.from_numpy(np.asarray(a["depth_map"], dtype=np.float32))
        if depth.shape != (T, *images.shape[-2:]):
            raise ValueError(f"{path}: 'depth_map' must be ({T},H,W) matching the frames, got {tuple(depth.shape)}")
        depth = depth[f]
    vis_t = torch.from_numpy(np.asarray(vis[f]).astype(bool))
    return RawClip(
        images=images,
        intrinsics=K,
        extrinsics=E,
        depth=depth,
        tracks_3d=world,
        track_visible=vis_t,
        track_valid=finite,
        name=name or path.stem,
    )


@DATASETS.register("tapvid3d", test_config={"root": "synthetic", "num_views": 3, "num_queries": 32})
class TapVid3DDataset(ClipDataset):
    """TAPVid-3D / WorldTrack npz files under ``root`` (a file or a folder, searched recursively)."""

    dataset_name = "tapvid3d"

    def __init__(self, root: str, strict: bool = False, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        root_p = resolve_root(root, "tapvid3d")
        files = [root_p] if root_p.is_file() else sorted(root_p.rglob("*.npz"))

        def read(p: Path) -> tuple[Path, int]:
            with np.load(p, allow_pickle=True) as d:
                missing = [k for k in _REQUIRED if k not in d.files]
                if missing:
                    raise KeyError(f"{p}: missing key(s) {missing}")
                return p, len(d["images_jpeg_bytes"])

        self.sequences.extend(
            scan_sequences("tapvid3d", files, read, strict, f"no readable TAPVid-3D npz files under {root_p}")
        )

    def sequence_length(self, i: int) -> int:
        """Number of frames of clip i."""
        return self.sequences[i][1]

    def load_frames(self, i: int, frames: Tensor) -> RawClip:
        """Views ``frames`` of clip i."""
        return read_tapvid3d(self.sequences[i][0], frames)
