"""Dynamic Replica reader (dataset ``dynamic_replica``).

``frame_annotations_<split>.jgz`` is a gzipped JSON list of per-frame records (CO3D style):
``sequence_name``, ``frame_number``, ``image.path``/``image.size`` (H, W), ``depth.path`` (a
16-bit PNG holding float16 bits), ``trajectories.path`` (a torch file with ``traj_3d_world``
(N,3), optional ``verts_inds_vis`` visible indices) and a PyTorch3D ``viewpoint`` (``R``,
``T`` with ``X_cam = X_world R + T``, camera axes +x left / +y up, ``focal_length`` and
``principal_point`` in NDC; ``intrinsics_format`` "ndc_isotropic" (scale min(H,W)/2) or
"ndc_norm_image_bounds" (scale W/2, H/2)). Conversion to our OpenCV convention:
``R_cv = diag(-1,-1,1) R^T``, ``t_cv = diag(-1,-1,1) T``, ``f_px = f_ndc * scale``, and the
principal point ``c = size/2 - p_ndc * scale - 0.5`` (PyTorch3D screen coordinates put pixel
corners at integers; ours put pixel centres there). Only the ``left`` camera is read.
"""

from __future__ import annotations

import gzip
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor

from uq4r.data.formats import P3D_FLIP, resolve_root, scan_sequences
from uq4r.data.sampler import ClipDataset, RawClip
from uq4r.data.video import read_image
from uq4r.registry import DATASETS

__all__ = ["DynamicReplicaDataset", "pytorch3d_to_opencv", "read_float16_png"]


def read_float16_png(path: Path) -> Tensor:
    """A 16-bit PNG storing float16 bits -> (H,W) float32 (CO3D / Dynamic Replica depth)."""
    d = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH)
    if d is None:
        raise OSError(f"cannot read depth {path}")
    return torch.from_numpy(d.astype(np.uint16).view(np.float16).astype(np.float32))


def pytorch3d_to_opencv(viewpoint: dict[str, Any], height: int, width: int) -> tuple[Tensor, Tensor]:
    """A PyTorch3D NDC viewpoint record -> (world-to-camera (4,4), K (3,3)) in OpenCV conventions."""
    for k in ("R", "T", "focal_length", "principal_point"):
        if k not in viewpoint:
            raise KeyError(f"viewpoint is missing '{k}'")
    R = torch.tensor(viewpoint["R"], dtype=torch.float64)
    T = torch.tensor(viewpoint["T"], dtype=torch.float64)
    if R.shape != (3, 3) or T.shape != (3,):
        raise ValueError(f"viewpoint R must be 3x3 and T 3, got {tuple(R.shape)}, {tuple(T.shape)}")
    fmt = viewpoint.get("intrinsics_format", "ndc_isotropic").lower()
    half = torch.tensor([width / 2.0, height / 2.0], dtype=torch.float64)
    if fmt == "ndc_isotropic":
        scale = half.min().expand(2)
    elif fmt == "ndc_norm_image_bounds":
        scale = half
    else:
        raise ValueError(f"unknown intrinsics_format '{fmt}'")
    f = torch.tensor(viewpoint["focal_length"], dtype=torch.float64).reshape(-1).expand(2) * scale
    c = half - torch.tensor(viewpoint["principal_point"], dtype=torch.float64) * scale - 0.5
    E = torch.eye(4, dtype=torch.float64)
    flip = P3D_FLIP.double()
    E[:3, :3] = flip @ R.T
    E[:3, 3] = flip @ T
    K = torch.tensor([[f[0], 0.0, c[0]], [0.0, f[1], c[1]], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return E.float(), K.float()


@DATASETS.register("dynamic_replica", test_config={"root": "synthetic", "num_views": 3, "num_queries": 32})
class DynamicReplicaDataset(ClipDataset):
    """Dynamic Replica sequences of ``root`` (the folder holding frame_annotations_<split>.jgz)."""

    dataset_name = "dynamic_replica"

    def __init__(
        self, root: str, split: str = "train", camera: str = "left", strict: bool = False, **kwargs: Any
    ) -> None:
        super().__init__(**kwargs)
        self.root = resolve_root(root, "dynamic_replica")
        ann_path = self.root / f"frame_annotations_{split}.jgz"
        if not ann_path.exists():
            raise ValueError(f"dynamic_replica: {ann_path} not found")
        try:
            with gzip.open(ann_path, "rt") as fh:
                records = json.load(fh)
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"dynamic_replica: cannot parse {ann_path}: {e}") from e
        by_seq: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for r in records:
            if r.get("camera_name", camera) == camera and "sequence_name" in r:
                by_seq[r["sequence_name"]].append(r)

        def read(name: str) -> tuple[str, list[dict[str, Any]]]:
            frames = sorted(by_seq[name], key=lambda r: r.get("frame_number", 0))
            try:
                for r in frames:
                    for k in ("image", "viewpoint"):
                        if k not in r:
                            raise KeyError(f"frame {r.get('frame_number')} has no '{k}'")
                    pytorch3d_to_opencv(r["viewpoint"], *r["image"]["size"])
            except (KeyError, ValueError, TypeError) as e:
                # one error type whatever broke, naming the sequence (a KeyError would quote the message)
                raise ValueError(f"sequence {name}: {e}") from e
            return name, frames

        self.sequences.extend(
            scan_sequences(
                "dynamic_replica",
                sorted(by_seq),
                read,
                strict,
                f"no readable Dynamic Replica sequences in {ann_path}",
                errors=(ValueError,),
            )
        )

    def sequence_length(self, i: int) -> int:
        """Number of frames of sequence i."""
        return len(self.sequences[i][1])

    def load_frames(self, i: int, frames: Tensor) -> RawClip:
        """Views ``frames`` of sequence i (tracks where every chosen frame has a trajectory file)."""
        name, recs = self.sequences[i]
        recs = [recs[int(k)] for k in frames]
        images = torch.stack([read_image(self.root / r["image"]["path"]) for r in recs])
        H, W = images.shape[-2:]
        cams = [pytorch3d_to_opencv(r["viewpoint"], H, W) for r in recs]
        E = torch.stack([c[0] for c in cams])
        K = torch.stack([c[1] for c in cams])
        depth = None
        if all(r.get("depth") and r["depth"].get("path") for r in recs):
            depth = torch.stack(
                [
                    read_float16_png(self.root / r["depth"]["path"]) * float(r["depth"].get("scale_adjustment") or 1.0)
                    for r in recs
                ]
            )
        t3 = vis = None
        if all(r.get("trajectories") and r["trajectories"].get("path") for r in recs):
            trajs = [torch.load(self.root / r["trajectories"]["path"], weights_only=True) for r in recs]
            t3 = torch.stack([torch.as_tensor(t["traj_3d_world"], dtype=torch.float32) for t in trajs])
            vis = torch.zeros(t3.shape[:2], dtype=torch.bool)
            for j, t in enumerate(trajs):  # a loop over views, not over points
                if "verts_inds_vis" in t:
                    vis[j, torch.as_tensor(t["verts_inds_vis"]).long()] = True
                else:
                    vis[j] = True
        return RawClip(
            images=images, intrinsics=K, extrinsics=E, depth=depth, tracks_3d=t3, track_visible=vis, name=name
        )
