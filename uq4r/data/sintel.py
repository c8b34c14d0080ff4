"""MPI-Sintel reader (dataset ``sintel``): images, ``.dpt`` depth and ``.cam`` cameras.

Layout: ``<root>/training/<pass>/<scene>/frame_%04d.png``, ``training/depth/<scene>/*.dpt``
(float tag 202021.25, int32 width, int32 height, float32 depth row-major) and
``training/camdata_left/<scene>/*.cam`` (tag, 3x3 float64 intrinsics, 3x4 float64
world-to-camera). Sintel's intrinsics already put pixel centres at integers (cx = 511.5 for
1024 columns). No scene flow is read, so only self-pairs are supervised (dynamic scenes).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from uq4r.data.formats import SINTEL_TAG, resolve_root, scan_sequences
from uq4r.data.sampler import ClipDataset, RawClip
from uq4r.data.video import read_image
from uq4r.registry import DATASETS

__all__ = ["SintelDataset", "read_dpt", "read_cam"]


def read_dpt(path: Path) -> Tensor:
    """Sintel ``.dpt`` depth -> (H,W) float32 metres; bad tag or size raises ValueError."""
    raw = Path(path).read_bytes()
    if len(raw) < 12:
        raise ValueError(f"{path}: truncated .dpt header")
    tag = np.frombuffer(raw, "<f4", 1, 0)[0]
    if tag != np.float32(SINTEL_TAG):
        raise ValueError(f"{path}: wrong .dpt tag {tag} (expected {SINTEL_TAG})")
    w, h = np.frombuffer(raw, "<i4", 2, 4)
    if w <= 0 or h <= 0 or len(raw) != 12 + 4 * w * h:
        raise ValueError(f"{path}: .dpt of {w}x{h} does not match its {len(raw)} bytes")
    return torch.from_numpy(np.frombuffer(raw, "<f4", w * h, 12).reshape(h, w).copy())


def read_cam(path: Path) -> tuple[Tensor, Tensor]:
    """Sintel ``.cam`` -> (K (3,3), world-to-camera (4,4))."""
    raw = Path(path).read_bytes()
    if len(raw) != 4 + 8 * 21:
        raise ValueError(f"{path}: a .cam file has {4 + 8 * 21} bytes, got {len(raw)}")
    if np.frombuffer(raw, "<f4", 1, 0)[0] != np.float32(SINTEL_TAG):
        raise ValueError(f"{path}: wrong .cam tag")
    K = np.frombuffer(raw, "<f8", 9, 4).reshape(3, 3)
    E = np.eye(4)
    E[:3] = np.frombuffer(raw, "<f8", 12, 4 + 72).reshape(3, 4)
    return torch.from_numpy(K.copy()).float(), torch.from_numpy(E).float()


@DATASETS.register("sintel", test_config={"root": "synthetic", "num_views": 3, "num_queries": 32})
class SintelDataset(ClipDataset):
    """Sintel scenes under ``root`` (the folder holding ``training/``)."""

    dataset_name = "sintel"

    def __init__(self, root: str, pass_name: str = "final", strict: bool = False, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        tr = resolve_root(root, "sintel") / "training"
        img_root = tr / pass_name
        if not img_root.is_dir():
            raise ValueError(f"sintel: {img_root} not found")

        def read(scene: Path) -> tuple[str, list[Path], list[Path], list[Path]]:
            imgs = sorted(scene.glob("frame_*.png"))
            deps = [tr / "depth" / scene.name / f"{p.stem}.dpt" for p in imgs]
            cams = [tr / "camdata_left" / scene.name / f"{p.stem}.cam" for p in imgs]
            missing = [str(p) for p in deps + cams if not p.exists()]
            if not imgs or missing:
                raise ValueError(f"scene {scene.name}: " + ("no frames" if not imgs else f"missing {missing[:3]}"))
            return scene.name, imgs, deps, cams

        scenes = sorted(p for p in img_root.iterdir() if p.is_dir())
        self.sequences.extend(
            scan_sequences("sintel", scenes, read, strict, f"no readable Sintel scenes under {img_root}")
        )

    def sequence_length(self, i: int) -> int:
        """Number of frames of scene i."""
        return len(self.sequences[i][1])

    def load_frames(self, i: int, frames: Tensor) -> RawClip:
        """Views ``frames`` of scene i."""
        name, imgs, deps, cams = self.sequences[i]
        f = [int(k) for k in frames]
        images = torch.stack([read_image(imgs[k]) for k in f])
        depth = torch.stack([read_dpt(deps[k]) for k in f])
        kc = [read_cam(cams[k]) for k in f]
        return RawClip(
            images=images,
            intrinsics=torch.stack([c[0] for c in kc]),
            extrinsics=torch.stack([c[1] for c in kc]),
            depth=depth,
            name=name,
        )
