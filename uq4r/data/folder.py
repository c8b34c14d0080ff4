"""Plain folder reader (dataset ``folder``): images plus an optional ``condition.npz``.

A scene folder holds its images (directly or in ``rgb/``, natural sort order) and optionally
``condition.npz`` with any of: ``poses`` (T,4,4) **camera-to-world** OpenCV (as in the Pi3
examples, e.g. ``../shared/data/room``) or ``extrinsics`` (T,4,4 or T,3,4) world-to-camera;
``depths`` (T,H,W) metres (0 = invalid); ``intrinsics`` (T,3,3) or (3,3) OpenCV. Missing
cameras default to identity poses and a 60 degree horizontal FoV centred principal point.
``root`` is a scene folder or a folder of scene folders. Scenes are assumed static
(``static_scene=True``), so cross-view targets come from depth reprojection.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from uq4r.data.formats import resolve_root, scan_sequences
from uq4r.data.sampler import ClipDataset, RawClip
from uq4r.data.video import list_images, read_image
from uq4r.geometry import invert_extrinsics
from uq4r.registry import DATASETS

__all__ = ["FolderDataset", "read_condition", "default_intrinsics"]


def default_intrinsics(height: int, width: int, fov_h_deg: float = 60.0) -> Tensor:
    """OpenCV K (3,3) with the given horizontal FoV, square pixels, centred principal point."""
    f = (width / 2.0) / math.tan(math.radians(fov_h_deg) / 2.0)
    return torch.tensor([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def _as_4x4(array: np.ndarray, name: str, path: Path) -> Tensor:
    E = torch.as_tensor(np.asarray(array, dtype=np.float32))
    if E.ndim != 3 or E.shape[-2:] not in ((4, 4), (3, 4)):
        raise ValueError(f"{path}: '{name}' must be (T,4,4) or (T,3,4), got {tuple(E.shape)}")
    if E.shape[-2] == 3:
        E = torch.cat([E, torch.tensor([0.0, 0, 0, 1]).expand(E.shape[0], 1, 4)], dim=1)
    return E


def read_condition(path: Path, T: int, H: int, W: int) -> dict[str, Tensor | None]:
    """Parse a condition.npz: extrinsics (T,4,4) world-to-camera, intrinsics (T,3,3), depth (T,H,W) or None."""
    out: dict[str, Tensor | None] = {"extrinsics": None, "intrinsics": None, "depth": None}
    if not path.exists():
        return out
    with np.load(path) as d:
        if "extrinsics" in d.files:
            out["extrinsics"] = _as_4x4(d["extrinsics"], "extrinsics", path)
        elif "poses" in d.files:
            out["extrinsics"] = invert_extrinsics(_as_4x4(d["poses"], "poses", path))
        if "intrinsics" in d.files:
            K = torch.as_tensor(np.asarray(d["intrinsics"], dtype=np.float32))
            K = K.expand(T, 3, 3).clone() if K.shape == (3, 3) else K
            out["intrinsics"] = K
        if "depths" in d.files:
            out["depth"] = torch.as_tensor(np.asarray(d["depths"], dtype=np.float32))
    for key, shape in (("extrinsics", (T, 4, 4)), ("intrinsics", (T, 3, 3)), ("depth", (T, H, W))):
        v = out[key]
        if v is not None and tuple(v.shape) != shape:
            raise ValueError(f"{path}: '{key}' must have shape {shape} for {T} images of {H}x{W}, got {tuple(v.shape)}")
    return out


@DATASETS.register("folder", test_config={"root": "synthetic", "num_views": 3, "num_queries": 32})
class FolderDataset(ClipDataset):
    """Image folder(s) with optional condition.npz (poses c2w / extrinsics w2c, depths, intrinsics)."""

    dataset_name = "folder"

    def __init__(self, root: str, static_scene: bool = True, strict: bool = False, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        root_p = resolve_root(root, "folder")
        if not root_p.is_dir():
            raise ValueError(f"folder dataset root {root_p} is not a directory")
        self.static_scene = bool(static_scene)
        candidates = [root_p] if self._images_dir(root_p) else sorted(p for p in root_p.iterdir() if p.is_dir())

        def read(scene: Path) -> tuple[Path, list[Path], dict] | None:
            img_dir = self._images_dir(scene)
            if img_dir is None:
                return None  # not a scene folder: nothing to warn about
            files = list_images(img_dir)
            first = read_image(files[0])
            return scene, files, read_condition(scene / "condition.npz", len(files), first.shape[1], first.shape[2])

        self.sequences.extend(
            scan_sequences("folder dataset", candidates, read, strict, f"no readable image folders under {root_p}")
        )

    @staticmethod
    def _images_dir(p: Path) -> Path | None:
        if (p / "rgb").is_dir() and list_images(p / "rgb"):
            return p / "rgb"
        return p if list_images(p) else None

    def sequence_length(self, i: int) -> int:
        """Number of images of scene i."""
        return len(self.sequences[i][1])

    def load_frames(self, i: int, frames: Tensor) -> RawClip:
        """Views ``frames`` of scene i."""
        scene, files, cond = self.sequences[i]
        images = torch.stack([read_image(files[int(f)]) for f in frames])
        L, _, H, W = images.shape
        E = cond["extrinsics"][frames] if cond["extrinsics"] is not None else torch.eye(4).repeat(L, 1, 1)
        K = cond["intrinsics"][frames] if cond["intrinsics"] is not None else default_intrinsics(H, W).expand(L, 3, 3)
        depth = cond["depth"][frames] if cond["depth"] is not None else None
        return RawClip(
            images=images,
            intrinsics=K.clone(),
            extrinsics=E.clone(),
            depth=depth,
            static_scene=self.static_scene,
            name=scene.name,
        )
