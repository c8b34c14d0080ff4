"""Input of ``uq4r predict``: a video file or an image folder -> resized frames, the ``--frames`` slice, ``--intrinsics``.

``open_frames`` reads lazily (``FrameSource``): a video is counted once (``grab``, no colour
conversion) and then decoded in order, window by window, holding only the frames a window needs;
``read_input_frames`` is ``open_frames(...).read(0, len)``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from uq4r.data.video import IMAGE_EXTENSIONS, check_frame_count, list_images, read_image, resize_frames, target_size

__all__ = [
    "parse_frame_slice",
    "read_input_frames",
    "open_frames",
    "FrameSource",
    "parse_intrinsics",
    "scale_intrinsics",
]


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


class FrameSource:
    """Selected frames of a video file or image folder, read on demand and resized to multiples of the patch.

    ``len(src)`` frames (after ``--frames``), ``indices`` (T,) their input indices, ``original_size``
    (H, W) before and ``image_size`` (h, w) after resizing; ``read(a, b)`` -> (b - a, 3, h, w) in [0, 1].
    A video is read forward only: ``a`` may not go below the start of the previous ``read``
    (windows move forward); frames before that are dropped from the buffer.
    """

    def __init__(
        self, path: str | os.PathLike, max_side: int | None = 504, frames: slice = slice(None), multiple: int = 14
    ) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"input not found: {self.path} (expected a video file or a folder of images)")
        self.max_side, self.multiple = max_side, multiple
        start, stop, step = frames.start or 0, frames.stop, frames.step or 1
        self._files: list[Path] = []
        self._cap: cv2.VideoCapture | None = None
        self._next = 0  # next input frame index the capture will decode
        self._buffer: dict[int, Tensor] = {}  # selection index -> resized frame
        if self.path.is_dir():
            files = list_images(self.path)
            if not files:
                raise ValueError(f"no images ({', '.join(IMAGE_EXTENSIONS)}) in folder {self.path}")
            keep = list(range(len(files)))[frames]
            if not keep:
                raise ValueError(
                    f"--frames {start}:{stop}:{step} selects none of the {len(files)} images in {self.path}"
                )
            self._files = files
            self.indices = np.asarray(keep, dtype=np.int64)
            first = self._image(int(self.indices[0]))
        else:
            n = self._count_video(frames)
            keep = list(range(n))[frames]
            if not keep:
                raise ValueError(f"--frames {start}:{stop}:{step} selects none of the {n} frames of video {self.path}")
            self.indices = np.asarray(keep, dtype=np.int64)
            first = None
        if first is None:
            first = self._video_frames([int(self.indices[0])])[0]
            self._reset_capture()
        self._first_name = self._name(int(self.indices[0]))
        self.original_size = (int(first.shape[-2]), int(first.shape[-1]))
        h, w = target_size(*self.original_size, max_side, multiple)
        if h % multiple or w % multiple:  # a frame smaller than one patch still needs one patch per side
            h, w = target_size(*self.original_size, None, multiple)
        self.image_size = (h, w)

    def __len__(self) -> int:
        return int(self.indices.shape[0])

    def set_max_side(self, max_side: int | None) -> None:
        """Resize to another longer side from now on (before the first ``read``: the buffer is dropped)."""
        self.max_side = max_side
        self._buffer.clear()
        h, w = target_size(*self.original_size, max_side, self.multiple)
        if h % self.multiple or w % self.multiple:
            h, w = target_size(*self.original_size, None, self.multiple)
        self.image_size = (h, w)

    def _name(self, i: int) -> str:
        return self._files[i].name if self._files else f"frame {i}"

    def _count_video(self, frames: slice) -> int:
        """Frames of the video up to the selection's stop (a ``grab`` pass); warns if the container says otherwise."""
        cap = cv2.VideoCapture(str(self.path))
        try:
            if not cap.isOpened():
                raise ValueError(f"cannot open video {self.path} (corrupt file or unsupported format)")
            k = 0
            while (frames.stop is None or k < frames.stop) and cap.grab():
                k += 1
            if k == 0:
                raise ValueError(
                    f"could not decode any frame from video {self.path} (corrupt file or unsupported codec)"
                )
            if frames.stop is None:
                check_frame_count(self.path, cap.get(cv2.CAP_PROP_FRAME_COUNT), k)
        finally:
            cap.release()
        return k

    def _reset_capture(self) -> None:
        if self._cap is not None:
            self._cap.release()
        self._cap, self._next = None, 0

    def close(self) -> None:
        """Release the video capture (reads reopen it)."""
        self._reset_capture()
        self._buffer.clear()

    def _image(self, i: int) -> Tensor:
        try:
            return read_image(self._files[i])
        except OSError as err:
            raise ValueError(f"cannot read image {self._files[i]} (corrupt or not an image)") from err

    def _video_frames(self, wanted: list[int]) -> list[Tensor]:
        """Decode the input frames ``wanted`` (ascending, not before the capture's position) -> (3, H, W) each."""
        if self._cap is None:
            self._cap = cv2.VideoCapture(str(self.path))
            self._next = 0
        out: list[Tensor] = []
        for i in wanted:
            while self._next < i:  # frames the selection skips: demux only
                if not self._cap.grab():
                    raise ValueError(f"video {self.path} ended at frame {self._next}, before frame {i}")
                self._next += 1
            ok, bgr = self._cap.read()
            if not ok:
                raise ValueError(f"video {self.path} ended at frame {self._next}, before frame {i}")
            self._next += 1
            out.append(torch.from_numpy(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)).permute(2, 0, 1).float() / 255.0)
        return out

    def _resize(self, x: Tensor) -> Tensor:
        x = resize_frames(x, self.max_side, self.multiple)  # never upscales
        if x.shape[-2] % self.multiple or x.shape[-1] % self.multiple:
            x = resize_frames(x, None, self.multiple)
        return x

    def read(self, a: int, b: int) -> Tensor:
        """Selected frames [a, b) -> (b - a, 3, h, w) float in [0, 1], resized."""
        T = len(self)
        if not 0 <= a < b <= T:
            raise ValueError(f"frame range [{a}, {b}) outside the {T} selected frames")
        for j in [j for j in self._buffer if j < a]:
            del self._buffer[j]
        missing = [j for j in range(a, b) if j not in self._buffer]
        if missing:
            idx = [int(self.indices[j]) for j in missing]
            if self._files:
                raw = [self._image(i) for i in idx]
            else:
                if self._next > idx[0]:  # asked to go back: reopen (only the Python API does this)
                    self._reset_capture()
                raw = self._video_frames(idx)
            for j, im in zip(missing, raw):
                if tuple(im.shape[-2:]) != self.original_size:
                    raise ValueError(
                        f"images of {self.path} differ in size: {self._first_name} is {self.original_size[1]}x"
                        f"{self.original_size[0]} (WxH) but {self._name(int(self.indices[j]))} is "
                        f"{im.shape[-1]}x{im.shape[-2]}; resize them to one size first"
                    )
            resized = self._resize(torch.stack(raw))
            for j, im in zip(missing, resized):
                self._buffer[j] = im
        return torch.stack([self._buffer[j] for j in range(a, b)])


def open_frames(
    path: str | os.PathLike, max_side: int | None = 504, frames: slice = slice(None), multiple: int = 14
) -> FrameSource:
    """A video file or image folder -> FrameSource (lazy; errors name the offending file)."""
    return FrameSource(path, max_side, frames, multiple)


def read_input_frames(
    path: str | os.PathLike, max_side: int | None = 504, frames: slice = slice(None), multiple: int = 14
) -> tuple[Tensor, np.ndarray, tuple[int, int]]:
    """A video file or image folder -> (frames (T, 3, h, w) in [0, 1] resized to multiples of ``multiple``,
    original frame indices (T,), original (H, W)). Errors name the offending file."""
    src = open_frames(path, max_side, frames, multiple)
    try:
        x = src.read(0, len(src))
    finally:
        src.close()
    return x, src.indices, src.original_size


def parse_intrinsics(spec: str) -> np.ndarray:
    """``"fx,fy,cx,cy"`` or a file (.txt / .json: 4 numbers or a 3x3 matrix; .npy: 3x3) -> K (3, 3) float64.

    Values are pixels of the *input* frames (before resizing), OpenCV convention (pixel centres
    at integer coordinates); ``scale_intrinsics`` maps them onto the resized frames.
    """
    p = Path(spec)
    if p.suffix.lower() in (".txt", ".json", ".npy") or p.is_file():
        if not p.is_file():
            raise FileNotFoundError(f"--intrinsics file not found: {p}")
        try:
            if p.suffix.lower() == ".npy":
                vals = np.load(p, allow_pickle=False)
            elif p.suffix.lower() == ".json":
                obj = json.loads(p.read_text())
                if isinstance(obj, dict):
                    keys = ("fx", "fy", "cx", "cy")
                    if not all(k in obj for k in keys):
                        raise ValueError(
                            f"--intrinsics {p}: a JSON object needs keys fx, fy, cx, cy, got {sorted(obj)}"
                        )
                    obj = [obj[k] for k in keys]
                vals = np.asarray(obj, dtype=np.float64)
            else:
                vals = np.loadtxt(p, dtype=np.float64, delimiter=None if "," not in p.read_text() else ",")
        except (OSError, ValueError, TypeError) as err:
            raise ValueError(f"--intrinsics {p}: cannot read 4 numbers or a 3x3 matrix ({err})") from err
        vals = np.asarray(vals, dtype=np.float64)
        where = str(p)
    else:
        try:
            vals = np.asarray([float(v) for v in spec.split(",")], dtype=np.float64)
        except ValueError as err:
            raise ValueError(
                f"--intrinsics must be fx,fy,cx,cy (numbers) or a .txt/.json/.npy file, got '{spec}'"
            ) from err
        where = f"'{spec}'"
    if vals.shape == (3, 3):
        K = vals
        if not (np.allclose(K[2], [0, 0, 1]) and K[1, 0] == 0 and K[0, 1] == 0):
            raise ValueError(
                f"--intrinsics {where}: a 3x3 K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}"
            )
    elif vals.reshape(-1).shape == (4,):
        fx, fy, cx, cy = vals.reshape(-1)
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    else:
        raise ValueError(f"--intrinsics {where}: need fx,fy,cx,cy or a 3x3 matrix, got shape {vals.shape}")
    if not (np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"--intrinsics {where}: fx and fy must be finite and > 0, got {K[0, 0]}, {K[1, 1]}")
    return K


def scale_intrinsics(K: np.ndarray, original_size: tuple[int, int], image_size: tuple[int, int]) -> np.ndarray:
    """K (3, 3) in pixels of frames of ``original_size`` (H, W) -> K (3, 3) of the frames resized to ``image_size``.

    A resize by (sx, sy) maps pixel centre x to (x + 0.5) sx - 0.5 (centres at integer coordinates),
    so fx -> fx sx, cx -> (cx + 0.5) sx - 0.5, likewise in y.
    """
    K = np.asarray(K, dtype=np.float64)
    sy, sx = image_size[0] / original_size[0], image_size[1] / original_size[1]
    out = K.copy()
    out[0, 0], out[1, 1] = K[0, 0] * sx, K[1, 1] * sy
    out[0, 2], out[1, 2] = (K[0, 2] + 0.5) * sx - 0.5, (K[1, 2] + 0.5) * sy - 0.5
    return out
