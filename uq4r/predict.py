"""Inference for users: ``Predictor`` (encode a clip once, answer every product from it) and ``uq4r predict``.

Products (all in the frame of camera 0, OpenCV axes, model units; see docs/predict.md):

- cameras: ``extrinsics_w2c`` (T, 4, 4) world-to-camera and ``intrinsics`` (T, 3, 3) OpenCV K;
- dense depth per view: self-pair queries ``(s = t = v)`` on every pixel centre;
- tracks: a grid (or given pixels) of the source frame queried against every frame
  (``point`` -> 3D, ``corr`` -> 2D, visibility logit -> visibility);
- scene flow and motion masks: dense queries on the pairs (0,1), ..., (T-2,T-1) and the
  reverse (T-1,T-2) (``uq4r.eval.motion``), thresholded at ``motion_threshold_m`` after
  multiplying by ``metres_per_unit``.

Memory: queries are decoded in chunks whose size follows from ``memory_budget_mb``: the
budget minus the kept encoding, divided by an upper estimate of the working bytes per
query (``bytes_per_query``), capped by the model's ``chunk_size``. Chunk results move to the
CPU at once, so device memory after encoding is bounded by the budget. The backbone's own
peak during ``encode`` is not covered (use windows, ``uq4r.windows``, for long clips).

Options come from ``PredictOptions`` defaults, then the config's ``predict:`` section
(if any), then keyword arguments / command-line flags.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import cv2
import numpy as np
import torch
from torch import Tensor

from uq4r import geometry, safety
from uq4r.errors import UserError, run_cli
from uq4r.inputs import to_unit_range
from uq4r.eval.motion import MOVING_THRESHOLD_M, motion_mask_pairs, motion_masks_from_flow

__all__ = ["PredictOptions", "Predictor", "read_input_frames", "parse_frame_slice", "write_outputs", "main"]

ProgressFn = Callable[[str, int, int], None]


@dataclass
class PredictOptions:
    """Prediction settings (config section ``predict:``; every field is also a keyword of Predictor)."""

    track_grid: int = 16  # N: an N x N grid of tracked points
    track_source: int = 0  # source frame of the tracks
    flow_stride: int = 1  # pixel stride of the dense flow / motion-mask grid
    memory_budget_mb: float = 4096.0  # decoding memory (kept encoding + one chunk's working set)
    metres_per_unit: float = 1.0  # assumed metres per model unit for the motion threshold
    motion_threshold_m: float = MOVING_THRESHOLD_M
    visibility_threshold: float = 0.5  # on sigmoid(visibility logit)
    window: int = 32  # frames per window; longer inputs run in overlapping windows
    window_overlap: int = 8
    conf_percentile: float = 30.0  # point clouds drop this lowest percentile of depth confidence
    max_fused_points: int = 2_000_000
    fps: float = 10.0  # of the track video

    def __post_init__(self) -> None:
        if self.track_grid < 1:
            raise ValueError(f"track_grid must be >= 1, got {self.track_grid}")
        if self.flow_stride < 1:
            raise ValueError(f"flow_stride must be >= 1, got {self.flow_stride}")
        if not self.memory_budget_mb > 0:
            raise ValueError(f"memory_budget_mb must be positive, got {self.memory_budget_mb}")
        if not self.metres_per_unit > 0 or not self.motion_threshold_m > 0:
            raise ValueError("metres_per_unit and motion_threshold_m must be positive")
        if self.window < 2:
            raise ValueError(f"window must be >= 2 frames, got {self.window}")
        if not 1 <= self.window_overlap < self.window:
            raise ValueError(f"window_overlap must lie in [1, window={self.window}), got {self.window_overlap}")
        if not 0 <= self.conf_percentile < 100:
            raise ValueError(f"conf_percentile must lie in [0, 100), got {self.conf_percentile}")

    @classmethod
    def merged(cls, *sources: Mapping[str, Any] | None) -> "PredictOptions":
        """Defaults updated by each mapping in turn; unknown keys raise KeyError naming the valid ones."""
        valid = {f.name for f in fields(cls)}
        kw: dict[str, Any] = {}
        for src in sources:
            for k, v in dict(src or {}).items():
                if k not in valid:
                    raise KeyError(f"unknown predict option '{k}'; valid options: {sorted(valid)}")
                if v is not None:
                    kw[k] = v
        return cls(**kw)


def _is_checkpoint_path(x: Any) -> bool:
    if not isinstance(x, (str, os.PathLike)):
        return False
    p = Path(x)
    return p.suffix.lower() in (".pt", ".pth", ".ckpt", ".bin") or (p.is_file() and p.suffix.lower() not in (".yaml", ".yml"))


class Predictor:
    """Encode a clip once, answer cameras, depth, tracks, flow and motion masks from that encoding.

    ``Predictor("uq4r_tiny")`` builds randomly initialized weights from a config (smoke runs);
    ``Predictor("run/last.pt")`` / ``Predictor.from_checkpoint(path)`` loads a checkpoint;
    ``Predictor(model)`` wraps an existing ``UniQuery4R``. Keyword options: ``PredictOptions``.
    """

    def __init__(self, config_or_checkpoint: Any = "uq4r_tiny", device: str | torch.device | None = None, **options: Any) -> None:
        from uq4r.model import UniQuery4R

        if isinstance(config_or_checkpoint, UniQuery4R):
            model = config_or_checkpoint
        elif _is_checkpoint_path(config_or_checkpoint):
            model = _load_checkpoint_model(config_or_checkpoint)
        else:
            from uq4r.config import create_model

            model = create_model(config_or_checkpoint)
        cfg = getattr(model, "config", None)
        section = cfg.get("predict") if cfg is not None and hasattr(cfg, "get") else None
        if section is not None and not isinstance(section, Mapping):
            from omegaconf import OmegaConf

            section = OmegaConf.to_container(section, resolve=True)
        self.options = PredictOptions.merged(section, options)
        self.device = torch.device(device) if device is not None else torch.device("cuda" if torch.cuda.is_available() else "cpu")
        self.model = model.to(self.device).eval()
        self.patch_size = int(getattr(model.backbone, "patch_size", 14))

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, config: Any = None, device: str | torch.device | None = None, **options: Any) -> "Predictor":
        """Rebuild the model from a checkpoint's config (or ``config`` when given) and load its weights strictly."""
        return cls(_load_checkpoint_model(path, config), device=device, **options)

    # -- memory -----------------------------------------------------------------------------
    def bytes_per_query(self, image_size: tuple[int, int]) -> int:
        """Upper estimate of the decoding working bytes of one query for frames of ``image_size`` (H, W)."""
        m = self.model
        D = int(m.dim)
        blocks = list(getattr(m.decoder, "blocks", []))
        heads = max([int(getattr(b, "num_heads", 8)) for b in blocks] or [8])
        mlp = max([b.ffn.fc1.out_features / D for b in blocks if hasattr(b, "ffn")] or [4.0])
        levels = len(getattr(m.pyramid, "out_dims", (D,) * 4))
        H, W = image_size
        n_tokens = math.ceil(H / self.patch_size) * math.ceil(W / self.patch_size)
        # live per query at the worst moment: sampled levels and fusion (3 per level), residual
        # stream + norms + q/kv/proj (~12), the FFN hidden (x2: pre/post activation), heads (~8),
        # and the attention logits + softmax over the target tokens when SDPA takes the math path.
        floats = D * (3 * levels + 12 + 2 * mlp + 8) + 2 * heads * n_tokens + 64
        return int(4 * floats * 1.25)  # 25 % slack for allocator rounding

    def chunk_size(self, image_size: tuple[int, int], encoded_bytes: int = 0) -> int:
        """Queries per decoding chunk so that encoded_bytes + chunk * bytes_per_query <= memory budget."""
        budget = int(self.options.memory_budget_mb * 2**20) - int(encoded_bytes)
        per = self.bytes_per_query(image_size)
        if budget < per:
            raise ValueError(
                f"memory budget of {self.options.memory_budget_mb:.0f} MB is too small: the encoded clip takes "
                f"{encoded_bytes / 2**20:.1f} MB and one query needs {per} bytes; raise predict.memory_budget_mb "
                "or use shorter windows"
            )
        return int(max(1, min(budget // per, self.model.chunk_size)))

    # -- prediction -------------------------------------------------------------------------
    def _as_frames(self, frames: Any) -> Tensor:
        x = torch.as_tensor(frames) if not isinstance(frames, Tensor) else frames
        if x.ndim == 5:
            if x.shape[0] != 1:
                raise ValueError(f"predict takes one clip; got a batch of {x.shape[0]}")
            x = x[0]
        if x.ndim == 4 and x.shape[-1] == 3 and x.shape[1] != 3:
            x = x.permute(0, 3, 1, 2)  # (T, H, W, 3) arrays as read by OpenCV / PIL
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"frames must be (T, 3, H, W) or (T, H, W, 3), got shape {tuple(x.shape)}")
        x = to_unit_range(x, torch.float32, "frames")  # the API's one rule (uq4r/inputs.py)
        H, W = x.shape[-2:]
        if H % self.patch_size or W % self.patch_size:
            raise ValueError(
                f"frame size {H}x{W} is not a multiple of the patch size {self.patch_size}; "
                "resize first (uq4r.data.video.resize_frames or read_input_frames)"
            )
        return x.clamp(0, 1)  # only the tolerated resampling overshoot is left to clip

    def _decode(self, enc, uv: Tensor, s: Tensor, t: Tensor, keep: Callable[[Any], dict[str, Tensor]], chunk: int,
                stage: str, progress: ProgressFn | None) -> dict[str, Tensor]:
        """Decode flat queries uv (Q, 2), s, t (Q,) in chunks; ``keep`` picks the fields to move to the CPU."""
        Q = uv.shape[0]
        parts: dict[str, list[Tensor]] = {}
        n = max(1, math.ceil(Q / chunk))
        for k, i in enumerate(range(0, Q, chunk)):
            out = self.model.query(enc, uv[None, i : i + chunk], s[None, i : i + chunk], t[None, i : i + chunk], chunk_size=chunk)
            for name, v in keep(out).items():
                parts.setdefault(name, []).append(v[0].float().cpu())
            if progress is not None:
                progress(stage, k + 1, n)
        return {k: torch.cat(v, dim=0) for k, v in parts.items()}

    @torch.no_grad()
    def predict(
        self,
        frames: Any,
        track_points: Any | None = None,
        track_source: int | None = None,
        progress: ProgressFn | None = None,
    ) -> dict[str, np.ndarray]:
        """Frames (T, 3, H, W) float in [0, 1] (or uint8 (T, H, W, 3)) -> predictions dict (docs/predict.md keys).

        ``track_points`` (Q, 2) pixel (x, y) in the source frame replace the N x N grid;
        ``track_source`` overrides the option. One encoding serves every product.
        """
        x = self._as_frames(frames)
        T, _, H, W = x.shape
        opt = self.options
        src = opt.track_source if track_source is None else int(track_source)
        if not 0 <= src < T:
            raise ValueError(f"track_source must lie in [0, {T}) for a clip of {T} frames, got {src}")
        dev = self.device
        enc = self.model.encode(x[None].to(dev))
        if progress is not None:
            progress("encode", 1, 1)
        enc_bytes = sum(p.numel() * p.element_size() for p in enc.pyramid) + enc.targets.numel() * enc.targets.element_size()
        chunk = self.chunk_size((H, W), enc_bytes)
        out: dict[str, np.ndarray] = {}

        w2c, K = enc.camera_matrices()
        out["extrinsics_w2c"] = w2c[0].float().cpu().numpy()
        out["intrinsics"] = K[0].float().cpu().numpy()

        # dense depth: one self-pair query per pixel centre of every view, view-major
        grid = geometry.pixel_grid(H, W, 1, device=dev)
        views = torch.arange(T, device=dev).repeat_interleave(grid.shape[0])
        d = self._decode(enc, grid.repeat(T, 1), views, views, lambda o: {"depth": o.depth, "depth_conf": o.depth_conf},
                         chunk, "depth", progress)
        out["depth"] = d["depth"].reshape(T, H, W).numpy()
        out["depth_conf"] = d["depth_conf"].reshape(T, H, W).numpy()

        # tracks: the source points queried against every frame, target-frame major
        if track_points is None:
            n = opt.track_grid
            # cell centres of an n x n partition of the image, in pixel coordinates
            xs = (torch.arange(n, dtype=torch.float32) + 0.5) * W / n - 0.5
            ys = (torch.arange(n, dtype=torch.float32) + 0.5) * H / n - 0.5
            gy, gx = torch.meshgrid(ys, xs, indexing="ij")
            pts = torch.stack([gx, gy], dim=-1).reshape(-1, 2)
        else:
            pts = torch.as_tensor(np.asarray(track_points, dtype=np.float32))
            if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 1:
                raise ValueError(f"track_points must be (Q, 2) pixel coordinates with Q >= 1, got shape {tuple(pts.shape)}")
            if not bool(torch.isfinite(pts).all()):
                raise ValueError("track_points contain NaN or inf")
        Q = pts.shape[0]
        uv = geometry.pixel_to_normalized(pts, H, W).to(dev)
        tgt = torch.arange(T, device=dev).repeat_interleave(Q)
        tr = self._decode(
            enc, uv.repeat(T, 1), torch.full_like(tgt, src), tgt,
            lambda o: {"point": o.point, "corr": o.corr, "vis": o.corr_conf[..., 0], "conf": o.point_conf},
            chunk, "tracks", progress,
        )
        vis_prob = torch.sigmoid(tr["vis"]).reshape(T, Q)
        out["tracks_3d"] = tr["point"].reshape(T, Q, 3).numpy()
        out["tracks_2d"] = geometry.normalized_to_pixel(tr["corr"], H, W).reshape(T, Q, 2).numpy()
        out["track_vis_prob"] = vis_prob.numpy()
        out["track_visibility"] = (vis_prob > opt.visibility_threshold).numpy()
        out["track_conf"] = tr["conf"].reshape(T, Q).numpy()
        out["track_queries"] = pts.numpy().astype(np.float32)
        out["track_source"] = np.asarray(src, dtype=np.int64)

        # scene flow + motion masks on consecutive pairs (and the closing reverse pair)
        st = opt.flow_stride
        hf, wf = math.ceil(H / st), math.ceil(W / st)
        if T >= 2:
            ps, pt = motion_mask_pairs(T, device=dev)
            fgrid = geometry.pixel_grid(H, W, st, device=dev)
            G = fgrid.shape[0]
            fl = self._decode(enc, fgrid.repeat(T, 1), ps.repeat_interleave(G), pt.repeat_interleave(G),
                              lambda o: {"flow": o.flow}, chunk, "flow", progress)
            flow = fl["flow"].reshape(T, hf, wf, 3)
            pairs = torch.stack([ps, pt], dim=-1).cpu()
        else:  # a single frame has no pair: no motion
            flow = torch.zeros(T, hf, wf, 3)
            pairs = torch.zeros(T, 2, dtype=torch.long)
        out["flow"] = flow.numpy()
        out["flow_pairs"] = pairs.numpy().astype(np.int64)
        out["flow_stride"] = np.asarray(st, dtype=np.int64)
        out["motion_mask"] = motion_masks_from_flow(flow, scale=opt.metres_per_unit, threshold=opt.motion_threshold_m).numpy()
        out["metres_per_unit"] = np.asarray(opt.metres_per_unit, dtype=np.float64)
        out["motion_threshold_m"] = np.asarray(opt.motion_threshold_m, dtype=np.float64)

        out["images"] = (x.permute(0, 2, 3, 1).numpy() * 255.0).round().astype(np.uint8)
        out["image_size"] = np.asarray([H, W], dtype=np.int64)
        out["original_size"] = np.asarray([H, W], dtype=np.int64)
        out["frame_indices"] = np.arange(T, dtype=np.int64)
        return out

    def predict_video(self, frames: Any, progress: ProgressFn | None = None) -> dict[str, np.ndarray]:
        """Like ``predict`` but splits clips longer than ``options.window`` into aligned overlapping windows."""
        from uq4r.windows import predict_windows

        x = self._as_frames(frames)
        return predict_windows(self, x, self.options.window, self.options.window_overlap, progress=progress)


def _load_checkpoint_model(path: str | os.PathLike, config: Any = None):
    """Checkpoint -> UniQuery4R built from its own config (or ``config``), weights loaded strictly."""
    from uq4r.state_dict import check_state_dict
    from uq4r.checkpoint import checkpoint_config, model_state_dict, read_checkpoint
    from uq4r.config import create_model, load_config

    ckpt = read_checkpoint(path)
    cfg = checkpoint_config(ckpt) if config is None else load_config(config)
    model = create_model(cfg)
    sd = model_state_dict(ckpt)
    src = f"checkpoint {path}" + (f" (loaded into config {config!r})" if config is not None else "")
    check_state_dict(model, sd, src)
    model.load_state_dict(sd, strict=True)
    return model


# -- input ---------------------------------------------------------------------------------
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


def read_input_frames(path: str | os.PathLike, max_side: int | None = 504, frames: slice = slice(None),
                      multiple: int = 14) -> tuple[Tensor, np.ndarray, tuple[int, int]]:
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


# -- output --------------------------------------------------------------------------------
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


def write_outputs(pred: Mapping[str, np.ndarray], out_dir: str | os.PathLike, options: PredictOptions,
                  progress: ProgressFn | None = None) -> dict[str, Any]:
    """Write predictions.npz, PLY clouds and pictures into ``out_dir`` (must exist) -> summary of written files."""
    from uq4r import export, viz

    out = Path(out_dir)
    export.save_predictions(out / "predictions.npz", pred)
    images, depth, conf = pred["images"], pred["depth"], pred["depth_conf"]
    T, H, W = depth.shape
    stride = int(pred["flow_stride"])
    dyn = _frame_mask_full(pred["motion_mask"], stride, H, W)
    pts = export.world_points(depth, pred["intrinsics"], pred["extrinsics_w2c"])
    good = np.isfinite(pts).all(-1) & np.isfinite(conf) & (depth > 0)
    if good.any():
        good &= conf >= np.percentile(conf[good], options.conf_percentile)
    # static points fused across all views; dynamic points only make sense per frame
    (out / "points").mkdir()
    static = good & ~dyn
    sel = np.flatnonzero(static.reshape(-1))
    if sel.size > options.max_fused_points:
        sel = np.sort(np.random.default_rng(0).choice(sel, options.max_fused_points, replace=False))
    export.write_ply(out / "points" / "static_fused.ply", pts.reshape(-1, 3)[sel], images.reshape(-1, 3)[sel],
                     conf.reshape(-1)[sel])
    for t in range(T):
        m = good[t] & dyn[t]
        export.write_ply(out / "points" / f"dynamic_{t:04d}.ply", pts[t][m], images[t][m], conf[t][m])
    if progress is not None:
        progress("write", 1, 4)

    for sub in ("tracks", "depth", "motion"):
        (out / sub).mkdir()
    colours = viz.track_colors(pred["tracks_2d"].shape[1])
    track_frames = []
    for t in range(T):
        img = viz.draw_tracks(images[t], pred["tracks_2d"], pred["track_visibility"], t, colours)
        viz.write_png(out / "tracks" / f"tracks_{t:04d}.png", img)
        track_frames.append(img)
    viz.write_video(out / "tracks.mp4", track_frames, fps=options.fps)
    if progress is not None:
        progress("write", 2, 4)
    valid = np.isfinite(depth) & (depth > 0)
    lo = float(np.percentile(depth[valid], 2)) if valid.any() else None
    hi = float(np.percentile(depth[valid], 98)) if valid.any() else None
    depth_imgs = []
    for t in range(T):  # one shared range so colours compare across frames
        dimg = viz.colorize_depth(depth[t], vmin=lo, vmax=hi)
        viz.write_png(out / "depth" / f"depth_{t:04d}.png", dimg)
        depth_imgs.append(dimg)
        viz.write_png(out / "motion" / f"motion_{t:04d}.png", viz.overlay_mask(images[t], pred["motion_mask"][t]))
    if progress is not None:
        progress("write", 3, 4)
    traj = viz.plot_trajectory_topdown(pred["extrinsics_w2c"], out / "trajectory.png")
    mid = T // 2
    panels = [
        (f"frame {int(pred['frame_indices'][mid])}", images[mid]),
        ("depth", depth_imgs[mid]),
        ("tracks", track_frames[mid]),
        ("motion mask", viz.overlay_mask(images[mid], pred["motion_mask"][mid])),
        ("cameras (top-down)", _letterbox(traj, H, W)),
    ]
    viz.write_png(out / "overview.png", viz.overview(panels, columns=min(5, len(panels))))
    if progress is not None:
        progress("write", 4, 4)
    return {"frames": T, "image_size": [H, W], "tracks": int(pred["tracks_2d"].shape[1]),
            "static_points": int(sel.size), "dynamic_points": int((good & dyn).sum())}


def _tqdm_progress(enabled: bool) -> tuple[ProgressFn, Callable[[], None]]:
    """A progress callback drawing one tqdm bar per stage on a terminal, plain lines otherwise; and a closer."""
    if enabled and not sys.stderr.isatty():
        return _plain_progress()
    from tqdm import tqdm

    bars: dict[str, Any] = {}

    def update(stage: str, done: int, total: int) -> None:
        bar = bars.get(stage)
        if bar is None or bar.total != total:
            if bar is not None:
                bar.close()
            bar = bars[stage] = tqdm(total=total, desc=f"uq4r predict: {stage}", unit="chunk", leave=False,
                                     disable=not enabled, file=sys.stderr)
        bar.n = done
        bar.refresh()

    def close() -> None:
        for b in bars.values():
            b.close()

    return update, close


def _plain_progress(every_s: float = 5.0) -> tuple[ProgressFn, Callable[[], None]]:
    """Progress as plain stderr lines (redirected logs): each stage's end, and at most one line per ``every_s``."""
    last = [0.0]

    def update(stage: str, done: int, total: int) -> None:
        now = time.perf_counter()
        if done == total or now - last[0] >= every_s:
            last[0] = now
            print(f"uq4r predict: {stage} {done}/{total}", file=sys.stderr, flush=True)

    return update, lambda: None


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="uq4r predict", description="Predict cameras, depth, 3D/2D tracks, scene flow and "
                                "motion masks for a video file or an image folder (see docs/predict.md).")
    p.add_argument("input", help="video file (anything OpenCV decodes) or folder of images")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="uq4r checkpoint (.pt/.ckpt) with state_dict + config_yaml")
    src.add_argument("--config", help="config name or YAML: randomly initialized weights (smoke runs)")
    p.add_argument("--out", required=True, help="output folder (written atomically: temp folder, renamed at the end)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out folder (only one uq4r wrote)")
    p.add_argument("--track-grid", type=int, default=None, help="N: track an N x N grid of the source frame")
    p.add_argument("--track-source", type=int, default=None, help="source frame of the tracks (index after --frames)")
    p.add_argument("--max-side", type=int, default=504, help="resize so the longer side is at most this (>= 14; multiple of 14)")
    p.add_argument("--frames", default=None, help="a:b:step selection of input frames (Python slice, default all)")
    p.add_argument("--window", type=int, default=None, help="frames per window for long inputs")
    p.add_argument("--window-overlap", type=int, default=None, help="frames shared by consecutive windows")
    p.add_argument("--flow-stride", type=int, default=None, help="pixel stride of the flow / motion-mask grid")
    p.add_argument("--memory-budget-mb", type=float, default=None, help="decoding memory budget in MB")
    p.add_argument("--metres-per-unit", type=float, default=None, help="metres per model unit (motion threshold)")
    p.add_argument("--device", default=None, help="torch device (default cuda if available)")
    p.add_argument("--seed", type=int, default=0, help="seed for --config (random weights)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def _check_args(a: argparse.Namespace) -> None:
    """UserError for option values no run could use (before anything is loaded)."""
    if a.max_side is not None and a.max_side < 14:
        raise UserError(f"--max-side must be >= 14 (one 14-pixel patch), got {a.max_side}")
    for flag, v, lo in (("--track-grid", a.track_grid, 1), ("--track-source", a.track_source, 0), ("--window", a.window, 2),
                        ("--window-overlap", a.window_overlap, 1), ("--flow-stride", a.flow_stride, 1)):
        if v is not None and v < lo:
            raise UserError(f"{flag} must be >= {lo}, got {v}")
    for flag, v in (("--memory-budget-mb", a.memory_budget_mb), ("--metres-per-unit", a.metres_per_unit)):
        if v is not None and not (math.isfinite(v) and v > 0):
            raise UserError(f"{flag} must be a number > 0, got {v}")


def main(argv: Sequence[str] | None = None) -> int:
    """``uq4r predict INPUT (--checkpoint CKPT | --config NAME) --out DIR [...]``; returns the exit code."""
    a = _build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    return run_cli("uq4r predict", lambda: _run(a))


def _run(a: argparse.Namespace) -> int:
    _check_args(a)
    frame_sel = parse_frame_slice(a.frames)
    if not Path(a.input).exists():
        raise FileNotFoundError(f"input not found: {a.input} (expected a video file or a folder of images)")
    opts = {"track_grid": a.track_grid, "track_source": a.track_source, "window": a.window,
            "window_overlap": a.window_overlap, "flow_stride": a.flow_stride, "memory_budget_mb": a.memory_budget_mb,
            "metres_per_unit": a.metres_per_unit}
    update, close = _tqdm_progress(not a.no_progress)
    output = safety.AtomicOutput(a.out, "predict", a.overwrite, inputs=[a.input, a.checkpoint])
    # SIGTERM unwinds like an error: the temp folder goes, the lock is released, nothing half-written stays
    with safety.sigterm_as_exit(), output as tmp:
        try:
            torch.manual_seed(a.seed)
            t0 = time.perf_counter()
            if a.checkpoint:
                predictor = Predictor.from_checkpoint(a.checkpoint, device=a.device, **opts)
            else:
                predictor = Predictor(a.config, device=a.device, **opts)
            if predictor.device.type == "cpu":
                from uq4r.malloc import tune_cpu_malloc

                tune_cpu_malloc()  # a whole process of decoding: reuse freed memory (UQ4R_MALLOC=default: off)
            frames, indices, orig = read_input_frames(a.input, a.max_side, frame_sel, predictor.patch_size)
            t1 = time.perf_counter()
            pred = predictor.predict_video(frames, progress=update)
            pred["frame_indices"] = indices
            pred["original_size"] = np.asarray(orig, dtype=np.int64)
            t2 = time.perf_counter()
            summary = write_outputs(pred, tmp, predictor.options, progress=update)
        finally:
            close()
        meta = {
            "input": str(Path(a.input).resolve()),
            "checkpoint": str(Path(a.checkpoint).resolve()) if a.checkpoint else None,
            "config": a.config if a.config else None,
            "options": asdict(predictor.options),
            "device": str(predictor.device),
            "seconds": {"load": round(t1 - t0, 3), "predict": round(t2 - t1, 3), "write": round(time.perf_counter() - t2, 3)},
            **summary,
        }
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"uq4r predict: wrote {output.out} ({summary['frames']} frames {summary['image_size'][1]}x{summary['image_size'][0]}, "
          f"{summary['tracks']} tracks, {summary['static_points']} fused static points) in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
