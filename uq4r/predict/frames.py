"""Input of ``uq4r predict``: a video file or an image folder -> resized frames, and the ``--frames`` slice."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

__all__ = ["parse_frame_slice", "read_input_frames"]


def parse_frame_slice(spec: str | None) -> slice:
    """``"a:b:step"`` (any part empty, Python slice semantics, non-negative) -> slice; None/"" -> all frames."""
    if not spec:
        return slice(None)
    parts = spec.split(":")
    if len(parts) > 3:
        raise ValueError(f"--frames must look like a:b:step, got '{spec}'")
    try:
        vals = [int(p) if p.strip() else None for p in parts] + [None] * (3 - len(parts))
    except ValueError as err:
        raise ValueError(f"--frames must look like a:b:step with integers, got '{spec}'") from err
    if len(parts) == 1:  # "5" alone is ambiguous (frame 5? five frames?): ask for the slice form
        raise ValueError(f"--frames must look like a:b:step (e.g. 0:16 or ::2), got '{spec}'")
    if any(v is not None and v < 0 for v in vals):
        raise ValueError(f"--frames takes non-negative start/stop/step, got '{spec}'")
    if vals[2] == 0:
        raise ValueError("--frames step must be >= 1")
    return slice(*vals)


def read_input_frames(
    path: str | os.PathLike, max_side: int | None = 504, frames: slice = slice(None), multiple: int = 14
) -> tuple[Tensor, np.ndarray, tuple[int, int]]:
    """A video file or image folder -> (frames (T, 3, h, w) in [0, 1] resized to multiples of ``multiple``,
    original frame indices (T,), original (H, W)). Errors name the offending file."""
    from uq4r.data.video import IMAGE_EXTENSIONS, list_images, read_image, resize_frames

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"input not found: {path} (expected a video file or a folder of images)")
    start, stop, step = frames.start or 0, frames.stop, frames.step or 1
    imgs: list[Tensor] = []
    idx: list[int] = []
    if path.is_dir():
        files = list_images(path)
        if not files:
            raise ValueError(f"no images ({', '.join(IMAGE_EXTENSIONS)}) in folder {path}")
        keep = list(range(len(files)))[frames]
        if not keep:
            raise ValueError(f"--frames {start}:{stop}:{step} selects none of the {len(files)} images in {path}")
        first = None
        for i in keep:
            try:
                im = read_image(files[i])
            except OSError as err:
                raise ValueError(f"cannot read image {files[i]} (corrupt or not an image)") from err
            if first is None:
                first = (files[i], tuple(im.shape[-2:]))
            elif tuple(im.shape[-2:]) != first[1]:
                raise ValueError(
                    f"images of {path} differ in size: {first[0].name} is {first[1][1]}x{first[1][0]} (WxH) but "
                    f"{files[i].name} is {im.shape[-1]}x{im.shape[-2]}; resize them to one size first"
                )
            imgs.append(im)
            idx.append(i)
    else:
        cap = cv2.VideoCapture(str(path))
        try:
            if not cap.isOpened():
                raise ValueError(f"cannot open video {path} (corrupt file or unsupported format)")
            k = 0
            while stop is None or k < stop:
                ok, bgr = cap.read()
                if not ok:
                    break
                if k >= start and (k - start) % step == 0:
                    imgs.append(torch.from_numpy(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)).permute(2, 0, 1).float() / 255.0)
                    idx.append(k)
                k += 1
            if stop is None:
                from uq4r.data.video import check_frame_count

                check_frame_count(path, cap.get(cv2.CAP_PROP_FRAME_COUNT), k)
        finally:
            cap.release()
        if not imgs:
            if k == 0:
                raise ValueError(f"could not decode any frame from video {path} (corrupt file or unsupported codec)")
            raise ValueError(f"--frames {start}:{stop}:{step} selects none of the {k} frames of video {path}")
    x = torch.stack(imgs)
    orig = (int(x.shape[-2]), int(x.shape[-1]))
    # resize_frames never upscales; a frame smaller than one patch still needs one patch per side
    x = resize_frames(x, max_side, multiple)
    if x.shape[-2] % multiple or x.shape[-1] % multiple:
        x = resize_frames(x, None, multiple)
    return x, np.asarray(idx, dtype=np.int64), orig
