"""``Predictor``: encode a clip once, answer every product (cameras, depth, tracks, flow, motion masks) from it.

Products (all in the frame of camera 0, OpenCV axes, model units; see docs/predict.md):

- cameras: ``extrinsics_w2c`` (T, 4, 4) world-to-camera and ``intrinsics`` (T, 3, 3) OpenCV K;
- dense depth per view: self-pair queries ``(s = t = v)`` on a grid of stride
  ``options.depth_stride_for(H, W)`` (every pixel for frames up to ~50k pixels), decoded by the
  heads that give depth only (a depth head on ``q_s`` skips the cross-attention decoder), and
  bilinearly upsampled to every pixel when the stride is > 1;
- tracks: a grid (or given pixels) of the source frame queried against every frame
  (``point`` -> 3D, ``corr`` -> 2D, visibility logit -> visibility);
- scene flow and motion masks: queries on a grid of stride ``options.stride_for(H, W)`` on the
  pairs (0,1), ..., (T-2,T-1) and the reverse (T-1,T-2) (``uq4r.geometry.motion``), thresholded
  at ``motion_threshold_m`` after multiplying by ``metres_per_unit``;
- every other head's output (a plugin head: keys no product above reads) on the track queries
  (``heads.<key>.tracks`` (T, Q, ...)) and on the flow grid and pairs (``heads.<key>.flow``
  (T, Hf, Wf, ...)), decoded in the same passes; every dense head's map as ``dense.<key>``
  (T, h, w) at its own resolution. These are the model's values as they come (not moved into
  another window's frame by ``uq4r.predict.windows``).

Intrinsics: the camera head's (FoV clamped, always finite), or the ``intrinsics`` passed to
``predict`` (a known camera, in pixels of the frames given) for every frame.

Memory: queries are decoded in chunks whose size follows from ``memory_budget_mb``: the
budget minus the kept encoding, divided by an upper estimate of the working bytes per
query (``bytes_per_query``), capped by the model's ``chunk_size``. Chunk results move to the
CPU at once, so device memory after encoding is bounded by the budget. The backbone's own
peak during ``encode`` is not covered (use windows, ``uq4r.predict.windows``, for long clips).

Precision: ``options.precision`` (``uq4r.runtime.precision``); encode and query run inside
``inference_precision``, everything else (cameras to matrices, thresholds) in float32.

Options come from ``PredictOptions`` defaults, then the config's ``predict:`` section
(if any), then keyword arguments / command-line flags.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, cast

import numpy as np
import torch
from torch import Tensor

from uq4r import geometry
from uq4r.config import to_dict
from uq4r.geometry.motion import motion_mask_pairs, motion_masks_from_flow
from uq4r.predict.loading import load_predict_model
from uq4r.predict.options import PredictOptions
from uq4r.predict.windows import predict_windows, window_ranges
from uq4r.runtime.inputs import to_unit_range
from uq4r.runtime.precision import inference_precision, precision_name, resolve_precision

if TYPE_CHECKING:
    from uq4r.model import UniQuery4R

__all__ = ["Predictor", "ProgressFn", "known_intrinsics", "upsample_grid"]

ProgressFn = Callable[[str, int, int], None]

# the output fields each product needs: decoding only the heads that give them skips the rest
_DEPTH_FIELDS = ("depth", "depth_conf")
_TRACK_FIELDS = ("point", "corr", "corr_conf", "point_conf")
_FLOW_FIELDS = ("flow",)
_PRODUCT_FIELDS = frozenset(_DEPTH_FIELDS + _TRACK_FIELDS + _FLOW_FIELDS)


def upsample_grid(grid: Tensor, stride: int, height: int, width: int) -> Tensor:
    """Maps (N, hs, ws) sampled at pixels (i * stride, j * stride) -> (N, height, width), bilinear between them.

    Pixels past the last grid row / column take its value (no extrapolation).
    """
    if stride == 1:
        return grid
    N, hs, ws = grid.shape
    ys = (torch.arange(height, dtype=torch.float32) / stride).clamp(max=hs - 1)
    xs = (torch.arange(width, dtype=torch.float32) / stride).clamp(max=ws - 1)
    y0, x0 = ys.floor().long(), xs.floor().long()
    y1, x1 = (y0 + 1).clamp(max=hs - 1), (x0 + 1).clamp(max=ws - 1)
    wy, wx = (ys - y0)[:, None], (xs - x0)[None, :]
    g = grid.float()
    top = g[:, y0][:, :, x0] * (1 - wx) + g[:, y0][:, :, x1] * wx
    bot = g[:, y1][:, :, x0] * (1 - wx) + g[:, y1][:, :, x1] * wx
    return top * (1 - wy) + bot * wy


def known_intrinsics(K: Any, T: int) -> np.ndarray:
    """A known camera K (3, 3) or (T, 3, 3) -> (T, 3, 3) float32; ValueError naming the shape or the bad focal length."""
    k = np.asarray(K, dtype=np.float64)
    if k.shape == (3, 3):
        k = np.broadcast_to(k, (T, 3, 3))
    if k.shape != (T, 3, 3):
        raise ValueError(f"intrinsics must be (3, 3) or (T, 3, 3) = ({T}, 3, 3), got shape {k.shape}")
    if not (np.isfinite(k).all() and (k[:, 0, 0] > 0).all() and (k[:, 1, 1] > 0).all()):
        raise ValueError("intrinsics must be finite with fx, fy > 0")
    return k.astype(np.float32).copy()


class _ExtraHeads:
    """Heads no product reads (plugin heads): which output keys to keep and how to add them to a decoding pass."""

    def __init__(self, fields: dict[str, list[str]]) -> None:
        self.heads = list(fields)
        self.keys = [k for h in self.heads for k in fields[h]]

    def pick(self, o: Any) -> dict[str, Tensor]:
        """Their per-query outputs in ``o`` as ``x.<key>`` (scalars per batch are dropped)."""
        d = dict(o.items())
        return {f"x.{k}": d[k] for k in self.keys if k in d and d[k].ndim >= 2}

    def added_to(self, heads: list[str] | None) -> list[str] | None:
        """``heads`` plus these (None, every head, stays None)."""
        return heads if heads is None or not self.heads else heads + [h for h in self.heads if h not in heads]


class Predictor:
    """Encode a clip once, answer cameras, depth, tracks, flow and motion masks from that encoding.

    ``Predictor("uq4r_tiny")`` builds randomly initialized weights from a config (smoke runs);
    ``Predictor("run/last.pt")`` / ``Predictor.from_checkpoint(path)`` loads a checkpoint;
    ``Predictor(model)`` wraps an existing ``UniQuery4R``. Keyword options: ``PredictOptions``.
    """

    def __init__(
        self, config_or_checkpoint: Any = "uq4r_tiny", device: str | torch.device | None = None, **options: Any
    ) -> None:
        model = load_predict_model(config_or_checkpoint)
        cfg = getattr(model, "config", None)
        section = cfg.get("predict") if cfg is not None and hasattr(cfg, "get") else None
        if section is not None:
            section = to_dict(section)
        self.options = PredictOptions.merged(section, options)
        self.device = (
            torch.device(device) if device is not None else torch.device("cuda" if torch.cuda.is_available() else "cpu")
        )
        self.model = cast("UniQuery4R", model.to(self.device).eval())  # load_predict_model returns one
        self.patch_size = int(getattr(model.backbone, "patch_size", 14))
        self.dtype = resolve_precision(self.options.precision, self.device)
        self._head_fields: dict[str, set[str]] | None = None

    @property
    def precision(self) -> str:
        """'fp32' or 'bf16': the precision ``options.precision`` resolved to on this device."""
        return precision_name(self.dtype)

    @classmethod
    def from_checkpoint(
        cls, path: str | os.PathLike, config: Any = None, device: str | torch.device | None = None, **options: Any
    ) -> Predictor:
        """Rebuild the model from a checkpoint's config (or ``config`` when given) and load its weights strictly."""
        return cls(load_predict_model(path, config), device=device, **options)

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
        x = to_unit_range(x, torch.float32, "frames")  # the API's one rule (uq4r/runtime/inputs.py)
        H, W = x.shape[-2:]
        if H % self.patch_size or W % self.patch_size:
            raise ValueError(
                f"frame size {H}x{W} is not a multiple of the patch size {self.patch_size}; "
                "resize first (uq4r.data.video.resize_frames or read_input_frames)"
            )
        return x.clamp(0, 1)  # only the tolerated resampling overshoot is left to clip

    def heads_for(self, enc: Any, fields_needed: Sequence[str]) -> list[str] | None:
        """The model's heads whose outputs include any of ``fields_needed`` (None = all heads, when none match)."""
        if self._head_fields is None:
            none = enc.targets.new_zeros(1, 0, 2)
            idx = torch.zeros(1, 0, dtype=torch.long, device=none.device)
            with inference_precision(self.dtype, self.device, self.model):
                self._head_fields = {
                    h: {k for k, _ in self.model.query(enc, none, idx, idx, heads=[h]).items()}
                    for h in self.model.heads
                }
        names = [h for h, keys in self._head_fields.items() if keys & set(fields_needed)]
        return names or None

    def extra_heads(self, enc: Any) -> dict[str, list[str]]:
        """Heads none of the products reads (plugin heads) -> {head: its output keys}; empty when every head is used."""
        self.heads_for(enc, ())
        assert self._head_fields is not None
        return {h: sorted(keys) for h, keys in self._head_fields.items() if not keys & _PRODUCT_FIELDS}

    def _decode(
        self,
        enc,
        uv: Tensor,
        s: Tensor,
        t: Tensor,
        keep: Callable[[Any], dict[str, Tensor]],
        chunk: int,
        stage: str,
        progress: ProgressFn | None,
        heads: list[str] | None = None,
    ) -> dict[str, Tensor]:
        """Decode flat queries uv (Q, 2), s, t (Q,) in chunks with ``heads``; ``keep`` picks the fields to move to the CPU."""
        Q = uv.shape[0]
        parts: dict[str, list[Tensor]] = {}
        n = max(1, math.ceil(Q / chunk))
        for k, i in enumerate(range(0, Q, chunk)):
            with inference_precision(self.dtype, self.device, self.model):
                out = self.model.query(
                    enc,
                    uv[None, i : i + chunk],
                    s[None, i : i + chunk],
                    t[None, i : i + chunk],
                    chunk_size=chunk,
                    heads=heads,
                )
            for name, v in keep(out).items():
                parts.setdefault(name, []).append(v[0].float().cpu())
            if progress is not None:
                progress(stage, k + 1, n)
        return {k: torch.cat(v, dim=0) for k, v in parts.items()}

    def _encode(self, x: Tensor, progress: ProgressFn | None) -> tuple[Any, int]:
        """Frames (T, 3, H, W) -> (the clip's encoding, queries per decoding chunk under the memory budget)."""
        with inference_precision(self.dtype, self.device, self.model):
            enc = self.model.encode(x[None].to(self.device))
        if progress is not None:
            progress("encode", 1, 1)
        enc_bytes = (
            sum(p.numel() * p.element_size() for p in enc.pyramid) + enc.targets.numel() * enc.targets.element_size()
        )
        H, W = x.shape[-2:]
        return enc, self.chunk_size((H, W), enc_bytes)

    def _predict_depth(
        self, enc: Any, T: int, H: int, W: int, chunk: int, progress: ProgressFn | None
    ) -> dict[str, np.ndarray]:
        """Dense depth and its confidence (T, H, W): one self-pair query per grid point of every view, view-major."""
        ds = self.options.depth_stride_for((H, W))
        grid = geometry.pixel_grid(H, W, ds, device=self.device)
        views = torch.arange(T, device=self.device).repeat_interleave(grid.shape[0])
        d = self._decode(
            enc,
            grid.repeat(T, 1),
            views,
            views,
            lambda o: {"depth": o.depth, "depth_conf": o.depth_conf},
            chunk,
            "depth",
            progress,
            self.heads_for(enc, _DEPTH_FIELDS),
        )
        hd, wd = math.ceil(H / ds), math.ceil(W / ds)
        return {
            "depth": upsample_grid(d["depth"].reshape(T, hd, wd), ds, H, W).numpy(),
            "depth_conf": upsample_grid(d["depth_conf"].reshape(T, hd, wd), ds, H, W).numpy(),
        }

    def _track_queries(self, track_points: Any | None, H: int, W: int) -> Tensor:
        """The source pixels (Q, 2) to track: ``track_points`` checked, or the cell centres of the n x n grid."""
        if track_points is None:
            n = self.options.track_grid
            # cell centres of an n x n partition of the image, in pixel coordinates
            xs = (torch.arange(n, dtype=torch.float32) + 0.5) * W / n - 0.5
            ys = (torch.arange(n, dtype=torch.float32) + 0.5) * H / n - 0.5
            gy, gx = torch.meshgrid(ys, xs, indexing="ij")
            return torch.stack([gx, gy], dim=-1).reshape(-1, 2)
        pts = torch.as_tensor(np.asarray(track_points, dtype=np.float32))
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 1:
            raise ValueError(f"track_points must be (Q, 2) pixel coordinates with Q >= 1, got shape {tuple(pts.shape)}")
        if not bool(torch.isfinite(pts).all()):
            raise ValueError("track_points contain NaN or inf")
        return pts

    def _predict_tracks(
        self,
        enc: Any,
        pts: Tensor,
        src: int,
        T: int,
        H: int,
        W: int,
        chunk: int,
        progress: ProgressFn | None,
        extra: _ExtraHeads,
    ) -> dict[str, np.ndarray]:
        """Tracks of the source pixels ``pts`` (Q, 2) in every frame (target-frame major), plugin heads' outputs too."""
        Q = pts.shape[0]
        uv = geometry.pixel_to_normalized(pts, H, W).to(self.device)
        tgt = torch.arange(T, device=self.device).repeat_interleave(Q)
        tr = self._decode(
            enc,
            uv.repeat(T, 1),
            torch.full_like(tgt, src),
            tgt,
            lambda o: {
                "point": o.point,
                "corr": o.corr,
                "vis": o.corr_conf[..., 0],
                "conf": o.point_conf,
                **extra.pick(o),
            },
            chunk,
            "tracks",
            progress,
            extra.added_to(self.heads_for(enc, _TRACK_FIELDS)),
        )
        vis_prob = torch.sigmoid(tr["vis"]).reshape(T, Q)
        out = {
            "tracks_3d": tr["point"].reshape(T, Q, 3).numpy(),
            "tracks_2d": geometry.normalized_to_pixel(tr["corr"], H, W).reshape(T, Q, 2).numpy(),
            "track_vis_prob": vis_prob.numpy(),
            "track_visibility": (vis_prob > self.options.visibility_threshold).numpy(),
            "track_conf": tr["conf"].reshape(T, Q).numpy(),
            "track_queries": pts.numpy().astype(np.float32),
            "track_source": np.asarray(src, dtype=np.int64),
        }
        for k, v in tr.items():
            if k.startswith("x."):
                out[f"heads.{k[2:]}.tracks"] = v.reshape(T, Q, *v.shape[1:]).numpy()
        return out

    def _predict_flow(
        self, enc: Any, T: int, H: int, W: int, chunk: int, progress: ProgressFn | None, extra: _ExtraHeads
    ) -> dict[str, np.ndarray]:
        """Scene flow and motion masks on consecutive pairs (and the closing reverse pair), plugin heads' outputs too."""
        opt = self.options
        st = opt.stride_for((H, W))
        hf, wf = math.ceil(H / st), math.ceil(W / st)
        out: dict[str, np.ndarray] = {}
        if T >= 2:
            ps, pt = motion_mask_pairs(T, device=self.device)
            fgrid = geometry.pixel_grid(H, W, st, device=self.device)
            G = fgrid.shape[0]
            fl = self._decode(
                enc,
                fgrid.repeat(T, 1),
                ps.repeat_interleave(G),
                pt.repeat_interleave(G),
                lambda o: {"flow": o.flow, **extra.pick(o)},
                chunk,
                "flow",
                progress,
                extra.added_to(self.heads_for(enc, _FLOW_FIELDS)),
            )
            flow = fl["flow"].reshape(T, hf, wf, 3)
            pairs = torch.stack([ps, pt], dim=-1).cpu()
            for k, v in fl.items():
                if k.startswith("x."):
                    out[f"heads.{k[2:]}.flow"] = v.reshape(T, hf, wf, *v.shape[1:]).numpy()
        else:  # a single frame has no pair: no motion (and no pair for the other heads)
            flow = torch.zeros(T, hf, wf, 3)
            pairs = torch.zeros(T, 2, dtype=torch.long)
        out["flow"] = flow.numpy()
        out["flow_pairs"] = pairs.numpy().astype(np.int64)
        out["flow_stride"] = np.asarray(st, dtype=np.int64)
        out["motion_mask"] = motion_masks_from_flow(
            flow, scale=opt.metres_per_unit, threshold=opt.motion_threshold_m
        ).numpy()
        out["metres_per_unit"] = np.asarray(opt.metres_per_unit, dtype=np.float64)
        out["motion_threshold_m"] = np.asarray(opt.motion_threshold_m, dtype=np.float64)
        return out

    @torch.no_grad()
    def predict(
        self,
        frames: Any,
        track_points: Any | None = None,
        track_source: int | None = None,
        progress: ProgressFn | None = None,
        intrinsics: Any | None = None,
    ) -> dict[str, np.ndarray]:
        """Frames (T, 3, H, W) float in [0, 1] (or uint8 (T, H, W, 3)) -> predictions dict (docs/predict.md keys).

        ``track_points`` (Q, 2) pixel (x, y) in the source frame replace the N x N grid;
        ``track_source`` overrides the option; ``intrinsics`` K (3, 3) or (T, 3, 3) in pixels of
        these frames replaces the predicted intrinsics. One encoding serves every product.
        """
        x = self._as_frames(frames)
        T, _, H, W = x.shape
        src = self.options.track_source if track_source is None else int(track_source)
        if not 0 <= src < T:
            raise ValueError(f"track_source must lie in [0, {T}) for a clip of {T} frames, got {src}")
        enc, chunk = self._encode(x, progress)
        w2c, K = enc.camera_matrices()
        out: dict[str, np.ndarray] = {
            "extrinsics_w2c": w2c[0].float().cpu().numpy(),
            "intrinsics": K[0].float().cpu().numpy() if intrinsics is None else known_intrinsics(intrinsics, T),
        }
        extra = _ExtraHeads(self.extra_heads(enc))
        out.update(self._predict_depth(enc, T, H, W, chunk, progress))
        pts = self._track_queries(track_points, H, W)
        out.update(self._predict_tracks(enc, pts, src, T, H, W, chunk, progress, extra))
        out.update(self._predict_flow(enc, T, H, W, chunk, progress, extra))
        for k, v in enc.dense.items():  # the dense heads' own maps (B, T, h, w) at their resolution
            out[f"dense.{k}"] = v[0].float().cpu().numpy()
        out["images"] = (x.permute(0, 2, 3, 1).numpy() * 255.0).round().astype(np.uint8)
        out["image_size"] = np.asarray([H, W], dtype=np.int64)
        out["original_size"] = np.asarray([H, W], dtype=np.int64)
        out["frame_indices"] = np.arange(T, dtype=np.int64)
        return out

    def plan(self, num_frames: int, image_size: tuple[int, int]) -> dict[str, Any]:
        """Queries per product for a clip of ``num_frames`` frames of ``image_size`` (H, W) -> {stage: count, ...}.

        Windows (``options.window``) repeat the encode and the products of their overlap frames.
        """
        H, W = image_size
        st = self.options.stride_for((H, W))
        ds = self.options.depth_stride_for((H, W))
        ranges = window_ranges(num_frames, self.options.window, self.options.window_overlap)
        frames = sum(b - a for a, b in ranges)
        grid = math.ceil(H / st) * math.ceil(W / st)
        return {
            "windows": len(ranges),
            "frames_encoded": frames,
            "flow_stride": st,
            "depth_stride": ds,
            "depth": frames * math.ceil(H / ds) * math.ceil(W / ds),
            "tracks": frames * self.options.track_grid**2,
            "flow": frames * grid if num_frames >= 2 else 0,
        }

    @torch.no_grad()
    def estimate_seconds(
        self, frames: Any, probe_frames: int = 2, probe_queries: int = 2048, num_frames: int | None = None
    ) -> dict[str, float]:
        """Seconds ``predict_video(frames)`` will take, from a probe: encode ``probe_frames`` frames, decode
        ``probe_queries`` queries per product, scale by ``plan`` -> {encode, depth, tracks, flow, total}.

        ``num_frames``: plan for that many frames of this size (a streamed input passes its first
        frames only).

        Encoding is taken as linear in the frame count (the per-frame backbone work dominates at
        these clip lengths); the probe itself costs about ``probe_frames / T`` of the encode.
        """
        x = self._as_frames(frames)
        T, _, H, W = x.shape
        n = min(T, max(2, probe_frames))
        plan = self.plan(T if num_frames is None else int(num_frames), (H, W))
        dev = self.device
        t0 = time.perf_counter()
        with inference_precision(self.dtype, dev, self.model):
            enc = self.model.encode(x[:n][None].to(dev))
        per_frame = (time.perf_counter() - t0) / n
        uv = torch.rand(1, probe_queries, 2, device=dev) * 2 - 1
        s = torch.zeros(1, probe_queries, dtype=torch.long, device=dev)
        t = torch.full_like(s, n - 1)
        est = {"encode": per_frame * plan["frames_encoded"]}
        for stage, names in (("depth", _DEPTH_FIELDS), ("tracks", _TRACK_FIELDS), ("flow", _FLOW_FIELDS)):
            if not plan[stage]:
                est[stage] = 0.0
                continue
            heads = self.heads_for(enc, names)
            tgt = s if stage == "depth" else t
            with inference_precision(self.dtype, dev, self.model):
                # an untimed first call: kernel selection for new shapes (oneDNN bf16) is not per-query cost
                self.model.query(enc, uv[:, :64], tgt[:, :64], tgt[:, :64], heads=heads)
                t0 = time.perf_counter()
                self.model.query(enc, uv, tgt, tgt, heads=heads)
            est[stage] = (time.perf_counter() - t0) * plan[stage] / probe_queries
        est["total"] = sum(est.values())
        return est

    def predict_video(
        self, frames: Any, progress: ProgressFn | None = None, intrinsics: Any | None = None
    ) -> dict[str, np.ndarray]:
        """Like ``predict`` but splits clips longer than ``options.window`` into aligned overlapping windows.

        ``intrinsics`` K (3, 3) in pixels of these frames: a known camera for every frame. For
        long videos ``uq4r predict`` streams windows to disk instead (``uq4r.predict.windows.WindowStream``).
        """
        x = self._as_frames(frames)
        return predict_windows(
            self, x, self.options.window, self.options.window_overlap, progress=progress, intrinsics=intrinsics
        )
