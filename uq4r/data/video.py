"""Reading a video file or an image folder into frames, and model-friendly resizing.

``read_frames`` returns ``(T, 3, H, W)`` float RGB in [0, 1]. ``resize_frames`` keeps the aspect
ratio: the longer side becomes ``max_side`` (never upscaled unless asked) and each side is then
rounded to the nearest multiple of ``multiple`` (14 = ViT patch), which changes the aspect by
at most half a patch per side. Normalized uv are invariant to such a resize (align_corners=False).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "IMAGE_EXTENSIONS",
    "target_size",
    "resize_frames",
    "read_image",
    "list_images",
    "check_frame_count",
    "read_frames",
]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def target_size(
    height: int, width: int, max_side: int | None = 504, multiple: int = 14, upscale: bool = False
) -> tuple[int, int]:
    """(h, w) keeping aspect: longer side -> max_side (None: keep), sides rounded to multiples (>= 1 each)."""
    if height < 1 or width < 1:
        raise ValueError(f"image size must be positive, got {height}x{width}")
    if multiple < 1:
        raise ValueError(f"multiple must be >= 1, got {multiple}")
    scale = 1.0
    if max_side is not None:
        scale = max_side / max(height, width)
        if not upscale:
            scale = min(scale, 1.0)
    h = max(multiple, int(round(height * scale / multiple)) * multiple)
    w = max(multiple, int(round(width * scale / multiple)) * multiple)
    if max_side is not None and max(h, w) > max(max_side, multiple):
        # rounding up overshot the cap: round the offending side down instead
        h = min(h, max(multiple, max_side // multiple * multiple))
        w = min(w, max(multiple, max_side // multiple * multiple))
    return h, w


def resize_frames(frames: Tensor, max_side: int | None = 504, multiple: int = 14, upscale: bool = False) -> Tensor:
    """Resize frames (T,3,H,W) (see target_size): bilinear, antialiased, clamped to [0,1]."""
    if frames.ndim != 4 or frames.shape[1] != 3:
        raise ValueError(f"frames must be (T,3,H,W), got {tuple(frames.shape)}")
    h, w = target_size(frames.shape[-2], frames.shape[-1], max_side, multiple, upscale)
    if (h, w) == tuple(frames.shape[-2:]):
        return frames
    return F.interpolate(frames, size=(h, w), mode="bilinear", align_corners=False, antialias=True).clamp(0, 1)


def read_image(path: str | Path) -> Tensor:
    """One image file -> (3,H,W) float RGB in [0,1] (8- or 16-bit files)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise OSError(f"cannot read image {path}")
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    elif img.shape[-1] == 4:
        img = img[..., :3]
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return torch.from_numpy(np.ascontiguousarray(img).astype(np.float32) / scale).permute(2, 0, 1).contiguous()


def list_images(folder: str | Path) -> list[Path]:
    """Image files of a folder, sorted naturally (``2.png`` before ``10.png``)."""
    import re

    def key(p: Path):
        return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", p.name)]

    return sorted((p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS), key=key)


def check_frame_count(path: str | Path, container_count: float, decoded: int) -> bool:
    """Warn (RuntimeWarning) when a video's container frame count differs from the frames decoded -> True if they agree.

    A truncated or damaged file often decodes fewer frames than its header promises; the
    frames that did decode are still used, but the user should know the clip is shorter.
    """
    import warnings

    expected = int(round(container_count)) if container_count and container_count > 0 else 0
    if expected <= 0 or expected == decoded:  # 0: the container does not say (some streams)
        return True
    warnings.warn(
        f"video {path}: the container says {expected} frames but {decoded} decoded "
        "(truncated or damaged file?); using the decoded frames",
        RuntimeWarning,
        stacklevel=2,
    )
    return False


def read_frames(
    path: str | Path, max_frames: int | None = None, stride: int = 1, max_side: int | None = None, multiple: int = 14
) -> Tensor:
    """Frames (T,3,H,W) in [0,1] of a video file or an image folder; resized when max_side is given."""
    path = Path(path)
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    frames: list[Tensor] = []
    if path.is_dir():
        files = list_images(path)[::stride]
        if max_frames is not None:
            files = files[:max_frames]
        if not files:
            raise ValueError(f"no images ({', '.join(IMAGE_EXTENSIONS)}) in folder {path}")
        frames = [read_image(f) for f in files]
    else:
        if not path.exists():
            raise OSError(f"no such video or folder: {path}")
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise OSError(f"cannot open video {path}")
        k = 0
        complete = True
        while max_frames is None or len(frames) < max_frames:
            ok, img = cap.read()
            if not ok:
                break
            if k % stride == 0:
                rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
                frames.append(torch.from_numpy(rgb).permute(2, 0, 1).float() / 255.0)
            k += 1
        else:
            complete = False  # stopped at max_frames: the rest was never decoded
        if complete:
            check_frame_count(path, cap.get(cv2.CAP_PROP_FRAME_COUNT), k)
        cap.release()
        if not frames:
            raise ValueError(f"video {path} has no readable frames")
    shapes = {tuple(f.shape) for f in frames}
    if len(shapes) > 1:
        raise ValueError(f"frames of {path} differ in size: {sorted(shapes)}")
    out = torch.stack(frames)
    return resize_frames(out, max_side, multiple) if max_side is not None else out
