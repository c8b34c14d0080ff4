"""Output of ``uq4r predict``: predictions.npz, PLY point clouds and pictures (docs/predict.md lists them).

``PredictionWriter`` writes them chunk by chunk (``uq4r.predict.windows.WindowStream`` hands out chunks
of final frames), so a long video never holds more than a window in memory: every per-frame
array of predictions.npz is appended to its own ``.npy`` file and the files are stored into the
(uncompressed) ``.npz`` at the end; per-frame pictures and dynamic clouds are written as their
frames arrive; the static cloud is appended per chunk. ``write_outputs`` is the one-chunk case.

What streaming changes against one pass over all frames (identical for a single window):
the confidence cut of the point clouds is the ``conf_percentile`` of each chunk's valid points,
the static cloud keeps at most ``max_fused_points * n / T`` random points of a chunk of n
frames, and the depth pictures share the colour range of the first chunk (later windows are
moved to its scale, so colours still compare).
"""

from __future__ import annotations

import os
import shutil
import zipfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, BinaryIO

import cv2
import numpy as np

from uq4r.io import export
from uq4r.predict import viz
from uq4r.predict.options import PredictOptions
from uq4r.predict.windows import STATIC_KEYS

__all__ = ["write_outputs", "PredictionWriter", "EXTRA_KEY_PREFIXES"]

ProgressFn = Callable[[str, int, int], None]

# predictions.npz keys beyond export.NPZ_KEYS: other heads' outputs (uq4r.predict.predictor)
EXTRA_KEY_PREFIXES = ("heads.", "dense.")
# written once, from the first chunk (or the end): not per frame
_STATIC_KEYS = (*STATIC_KEYS, "windows", "window_sim3")
_PLY_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("confidence", "<f4")]
)


def _frame_mask_full(mask: np.ndarray, stride: int, H: int, W: int) -> np.ndarray:
    """Flow-grid masks (T, hf, wf) -> per-pixel masks (T, H, W) by nearest grid point (pixel // stride)."""
    return mask[:, np.arange(H) // stride][:, :, np.arange(W) // stride]


def _letterbox(img: np.ndarray, H: int, W: int) -> np.ndarray:
    """Fit an RGB image (h, w, 3) into (H, W, 3) keeping its aspect, padded with white."""
    h, w = img.shape[:2]
    f = min(H / h, W / w)
    nh, nw = max(1, int(round(h * f))), max(1, int(round(w * f)))
    out = np.full((H, W, 3), 255, np.uint8)
    y, x = (H - nh) // 2, (W - nw) // 2
    out[y : y + nh, x : x + nw] = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
    return out


def _ply_records(points: np.ndarray, colors: np.ndarray, conf: np.ndarray) -> bytes:
    """Points (N, 3), colours (N, 3) uint8, confidence (N,) -> binary PLY vertex records (export.write_ply's layout)."""
    rec = np.empty(points.shape[0], dtype=_PLY_DTYPE)
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    rec["red"], rec["green"], rec["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    rec["confidence"] = conf
    return rec.tobytes()


def _ply_header(n: int) -> bytes:
    """The header export.write_ply writes for n vertices with colour and confidence."""
    lines = ["ply", "format binary_little_endian 1.0", "comment written by uq4r", f"element vertex {n}"]
    lines += ["property float x", "property float y", "property float z"]
    lines += ["property uchar red", "property uchar green", "property uchar blue", "property float confidence"]
    return ("\n".join(lines + ["end_header"]) + "\n").encode("ascii")


class PredictionWriter:
    """Write a prediction chunk by chunk into ``out_dir`` (must exist): ``add(chunk)`` per chunk, then ``close()``.

    A chunk is a dict with ``start`` (its first frame) and, for its n frames, the per-frame keys
    of docs/predict.md (``images``, ``depth``, ``tracks_2d``, ``flow``, ``motion_mask``, ...);
    ``static`` (given to ``close``) holds the frame-independent keys. ``T`` is the number of
    frames the chunks will cover in all.
    """

    def __init__(self, out_dir: str | os.PathLike, T: int, options: PredictOptions) -> None:
        self.out = Path(out_dir)
        self.T, self.options = int(T), options
        self.done = 0
        self._parts = self.out / ".npz-parts"
        self._parts.mkdir()
        self._files: dict[str, BinaryIO] = {}
        self._shapes: dict[str, tuple[tuple[int, ...], np.dtype]] = {}
        self._static_body = open(self._parts / "static.ply.body", "wb")  # noqa: SIM115 (closed in close)
        self._static_n = 0
        self._dynamic_n = 0
        self._rng = np.random.default_rng(0)
        self._depth_range: tuple[float | None, float | None] | None = None
        self._tracks_2d: list[np.ndarray] = []
        self._track_offset = 0  # frame of self._tracks_2d[0][0]
        self._track_vis: list[np.ndarray] = []
        self._extrinsics: list[np.ndarray] = []
        self._video: cv2.VideoWriter | None = None
        self._mid: list[tuple[str, np.ndarray]] | None = None
        self._colours: np.ndarray | None = None
        for sub in ("points", "tracks", "depth", "motion"):
            (self.out / sub).mkdir()

    # -- predictions.npz: one .npy file per per-frame key, appended chunk by chunk ----------------
    def _append(self, key: str, a: np.ndarray) -> None:
        a = np.ascontiguousarray(a)
        f = self._files.get(key)
        if f is None:
            f = open(self._parts / f"{key}.npy", "wb")  # noqa: SIM115 (closed in close)
            header = {
                "descr": np.lib.format.dtype_to_descr(a.dtype),
                "fortran_order": False,
                "shape": (self.T, *a.shape[1:]),
            }
            np.lib.format.write_array_header_1_0(f, header)
            self._files[key] = f
            self._shapes[key] = (tuple(a.shape[1:]), a.dtype)
        elif (tuple(a.shape[1:]), a.dtype) != self._shapes[key]:
            raise ValueError(
                f"predictions['{key}']: chunk of shape {a.shape} {a.dtype} after chunks of (n, {self._shapes[key][0]}) "
                f"{self._shapes[key][1]}"
            )
        f.write(a.tobytes())

    def add(self, chunk: Mapping[str, Any], progress: ProgressFn | None = None) -> None:
        """Write the n frames of ``chunk`` (the next ones: ``chunk['start']`` must equal the frames written so far).

        Frame-independent keys in the chunk (``flow_stride``, ...) are read, not written (``close`` does).
        """
        start = int(chunk["start"])
        if start != self.done:
            raise ValueError(f"chunks must come in order: expected frames from {self.done}, got a chunk at {start}")
        n, H, W = chunk["depth"].shape
        if self.done + n > self.T:
            raise ValueError(f"chunks cover more than the {self.T} frames announced")
        if "frame_indices" not in chunk:
            chunk = {**chunk, "frame_indices": np.arange(start, start + n, dtype=np.int64)}
        for key, v in chunk.items():
            if key != "start" and key not in _STATIC_KEYS:
                self._append(key, np.asarray(v))
        self._write_clouds(chunk, start)
        if progress is not None:
            progress("write", 1, 4)
        self._write_pictures(chunk, start)
        self.done += n
        self._image_size = (H, W)
        if progress is not None:
            progress("write", 2, 4)

    def _write_clouds(self, chunk: Mapping[str, Any], start: int) -> None:
        """Append the chunk's confident static points to the fused cloud; one PLY of its moving points per frame."""
        images, depth, conf = chunk["images"], chunk["depth"], chunk["depth_conf"]
        n, H, W = depth.shape
        opt = self.options
        dyn = _frame_mask_full(chunk["motion_mask"], self._flow_stride(H, W, chunk), H, W)
        pts = export.world_points(depth, chunk["intrinsics"], chunk["extrinsics_w2c"])
        good = np.isfinite(pts).all(-1) & np.isfinite(conf) & (depth > 0)
        if good.any():
            good &= conf >= np.percentile(conf[good], opt.conf_percentile)
        static = good & ~dyn
        sel = np.flatnonzero(static.reshape(-1))
        quota = opt.max_fused_points if n == self.T else int(np.ceil(opt.max_fused_points * n / self.T))
        if sel.size > quota:
            sel = np.sort(self._rng.choice(sel, quota, replace=False))
        self._static_body.write(
            _ply_records(pts.reshape(-1, 3)[sel], images.reshape(-1, 3)[sel], conf.reshape(-1)[sel].astype(np.float32))
        )
        self._static_n += int(sel.size)
        for i in range(n):
            t = start + i
            m = good[i] & dyn[i]
            export.write_ply(self.out / "points" / f"dynamic_{t:04d}.ply", pts[i][m], images[i][m], conf[i][m])
            self._dynamic_n += int(m.sum())

    def _track_history(self, chunk: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
        """Add the chunk's tracks and cameras to the kept history -> (tracks_2d, visibility) from frame ``_track_offset``."""
        if self._colours is None:
            self._colours = viz.track_colors(chunk["tracks_2d"].shape[1])
        self._tracks_2d.append(np.asarray(chunk["tracks_2d"]))
        self._track_vis.append(np.asarray(chunk["track_visibility"]))
        self._extrinsics.append(np.asarray(chunk["extrinsics_w2c"]))
        return np.concatenate(self._tracks_2d), np.concatenate(self._track_vis)

    def _open_video(self, H: int, W: int) -> cv2.VideoWriter:
        """The tracks video, opened at the first chunk; OSError when OpenCV has no MP4 writer."""
        if self._video is None:
            self._video = cv2.VideoWriter(
                str(self.out / "tracks.mp4"), cv2.VideoWriter.fourcc(*"mp4v"), float(self.options.fps), (W, H)
            )
            if not self._video.isOpened():
                raise OSError(f"OpenCV could not open an MP4 writer for {self.out / 'tracks.mp4'}")
        return self._video

    def _depth_colours(self, depth: np.ndarray) -> tuple[float | None, float | None]:
        """The depth pictures' colour range: the 2nd-98th percentile of the first chunk's valid depth (None: auto)."""
        if self._depth_range is None:  # one range for every frame (later windows are at window 0's scale)
            valid = np.isfinite(depth) & (depth > 0)
            self._depth_range = (
                (float(np.percentile(depth[valid], 2)), float(np.percentile(depth[valid], 98)))
                if valid.any()
                else (None, None)
            )
        return self._depth_range

    def _write_pictures(self, chunk: Mapping[str, Any], start: int) -> None:
        """Per frame: the tracks, depth and motion-mask pictures and a video frame; keeps the middle frame's panels."""
        images, depth = chunk["images"], chunk["depth"]
        n, H, W = depth.shape
        tr2d, vis = self._track_history(chunk)
        video = self._open_video(H, W)
        lo, hi = self._depth_colours(depth)
        mid = self.T // 2
        for i in range(n):
            t = start + i
            img = viz.draw_tracks(images[i], tr2d, vis, t - self._track_offset, self._colours)
            viz.write_png(self.out / "tracks" / f"tracks_{t:04d}.png", img)
            video.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            dimg = viz.colorize_depth(depth[i], vmin=lo, vmax=hi)
            viz.write_png(self.out / "depth" / f"depth_{t:04d}.png", dimg)
            motion = viz.overlay_mask(images[i], chunk["motion_mask"][i])
            viz.write_png(self.out / "motion" / f"motion_{t:04d}.png", motion)
            if t == mid:
                self._mid = [
                    (f"frame {int(chunk['frame_indices'][i])}", images[i]),
                    ("depth", dimg),
                    ("tracks", img),
                    ("motion mask", motion),
                ]
        # a track's tail reaches back 10 frames (viz.draw_tracks): keep only those for the next chunk
        tail = 10
        if tr2d.shape[0] > tail:
            self._tracks_2d, self._track_vis = [tr2d[-tail:]], [vis[-tail:]]
            self._track_offset = start + n - tail

    @staticmethod
    def _flow_stride(H: int, W: int, chunk: Mapping[str, Any]) -> int:
        """The flow grid's stride (``flow_stride`` of the chunk); KeyError when the chunk lacks it."""
        if "flow_stride" not in chunk:
            raise KeyError("a prediction chunk needs 'flow_stride' (the stream's static keys) to place the motion mask")
        return int(chunk["flow_stride"])

    def close(self, static: Mapping[str, Any]) -> dict[str, Any]:
        """Finish every file (``static``: the frame-independent keys) -> summary of written files."""
        if self.done != self.T:
            raise ValueError(f"the chunks covered {self.done} of the {self.T} frames announced")
        if self._video is not None:
            self._video.release()
        self._static_body.close()
        with (
            open(self.out / "points" / "static_fused.ply", "wb") as f,
            open(self._parts / "static.ply.body", "rb") as b,
        ):
            f.write(_ply_header(self._static_n))
            shutil.copyfileobj(b, f)
        for part in self._files.values():
            part.close()
        for key in _STATIC_KEYS:
            if key in static:
                np.save(self._parts / f"{key}.npy", np.asarray(static[key]), allow_pickle=False)
        names = sorted(p.stem for p in self._parts.glob("*.npy"))
        # the documented keys pass export's check (read without loading: a memmap reads only the header)
        arrays = {k: np.load(self._parts / f"{k}.npy", mmap_mode="r", allow_pickle=False) for k in names}
        extra = {k: v for k, v in arrays.items() if k.startswith(EXTRA_KEY_PREFIXES)}
        export.check_predictions({k: v for k, v in arrays.items() if k not in extra})
        for k, v in extra.items():
            if v.ndim < 1 or v.shape[0] != self.T:
                raise ValueError(f"predictions['{k}'] must have T={self.T} rows, got shape {v.shape}")
        del arrays, extra
        with zipfile.ZipFile(self.out / "predictions.npz", "w", zipfile.ZIP_STORED, allowZip64=True) as z:
            for k in names:  # np.savez's layout: one KEY.npy member per array, uncompressed
                z.write(self._parts / f"{k}.npy", arcname=f"{k}.npy")
        shutil.rmtree(self._parts)
        E = np.concatenate(self._extrinsics)
        H, W = self._image_size
        traj = viz.plot_trajectory_topdown(E, self.out / "trajectory.png")
        panels = [*(self._mid or []), ("cameras (top-down)", _letterbox(traj, H, W))]
        viz.write_png(self.out / "overview.png", viz.overview(panels, columns=min(5, len(panels))))
        return {
            "frames": self.T,
            "image_size": [H, W],
            "tracks": int(self._tracks_2d[0].shape[1]),
            "static_points": self._static_n,
            "dynamic_points": self._dynamic_n,
            "extra_outputs": sorted(k for k in names if k.startswith(EXTRA_KEY_PREFIXES)),
        }

    def abort(self) -> None:
        """Close open files after a failure (the caller removes the folder)."""
        for f in self._files.values():
            f.close()
        self._static_body.close()
        if self._video is not None:
            self._video.release()


def write_outputs(
    pred: Mapping[str, np.ndarray],
    out_dir: str | os.PathLike,
    options: PredictOptions,
    progress: ProgressFn | None = None,
) -> dict[str, Any]:
    """Write predictions.npz, PLY clouds and pictures of a whole prediction into ``out_dir`` (must exist) -> summary."""
    T = int(np.asarray(pred["depth"]).shape[0])
    writer = PredictionWriter(out_dir, T, options)
    try:
        writer.add({"start": 0, **pred}, progress)
        summary = writer.close({k: v for k, v in pred.items() if k in _STATIC_KEYS})
    except BaseException:
        writer.abort()
        raise
    if progress is not None:
        progress("write", 4, 4)
    return summary
