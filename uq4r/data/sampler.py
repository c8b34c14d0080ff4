"""From a loaded clip to a training sample: frames, (s, t) pairs, queries and their ground truth.

Readers load a :class:`RawClip` (images, cameras, optional depth, optional 3-D tracks, in any
world frame). :func:`clip_to_sample` turns it into the sample contract:

* the world becomes the view-0 camera (``E_i <- E_i E_0^-1``, points ``X <- E_0 X``);
* ``N`` ordered (s, t) pairs for an ``N``-view clip, including self-pairs (``sample_pairs``);
* queries follow the annotated tracks where a clip has them (tracks visible at ``s`` and valid
  at ``s`` and ``t``), a ``dynamic_query_fraction`` of them on tracks that move between s and t;
  otherwise they sit on the integer pixel grid where depth is valid. Without tracks a scene
  that is not known to be static only gets self-pairs (its motion is unknown); a static scene
  (``static_scene=True``) gets cross-view targets by depth reprojection, visible when the target
  depth map agrees within ``depth_tolerance`` (relative).

:class:`ClipDataset` is the base of every reader: it draws 4-12 temporally sorted frames with a
random stride, resizes keeping the aspect ratio (max side, sides multiples of 14), builds the
sample, optionally augments it, and skips a broken clip with a warning instead of crashing.
"""

from __future__ import annotations

import abc
import pickle
import warnings
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import Dataset

from uq4r.data.augment import ClipAugment
from uq4r.data.sample import DYNAMIC_THRESHOLD_M, normalize_sample
from uq4r.data.synthetic import sample_pairs, split_counts
from uq4r.data.video import target_size
from uq4r.geometry import invert_extrinsics, normalized_to_pixel, pixel_to_normalized, project, transform_points

__all__ = [
    "RawClip",
    "sample_clip_frames",
    "resize_clip",
    "clip_to_sample",
    "unproject_pixels",
    "ClipDataset",
]


@dataclass
class RawClip:
    """A loaded clip in its dataset's world frame (metres).

    images (T,3,H,W) [0,1]; intrinsics (T,3,3) OpenCV; extrinsics (T,4,4) world-to-camera;
    depth / depth_valid (T,H,W) or None; tracks_3d (T,N,3) world, tracks_2d (T,N,2) pixels,
    track_visible / track_valid (T,N) bool, or None; static_scene: nothing moves.
    """

    images: Tensor
    intrinsics: Tensor
    extrinsics: Tensor
    depth: Tensor | None = None
    depth_valid: Tensor | None = None
    tracks_3d: Tensor | None = None
    tracks_2d: Tensor | None = None
    track_visible: Tensor | None = None
    track_valid: Tensor | None = None
    static_scene: bool = False
    name: str = "clip"

    def __post_init__(self) -> None:
        if self.images.ndim != 4 or self.images.shape[1] != 3:
            raise ValueError(f"{self.name}: images must be (T,3,H,W), got {tuple(self.images.shape)}")
        T, _, H, W = self.images.shape
        if self.intrinsics.shape != (T, 3, 3):
            raise ValueError(f"{self.name}: intrinsics must be ({T},3,3), got {tuple(self.intrinsics.shape)}")
        if self.extrinsics.shape != (T, 4, 4):
            raise ValueError(f"{self.name}: extrinsics must be ({T},4,4), got {tuple(self.extrinsics.shape)}")
        if not (torch.isfinite(self.intrinsics).all() and torch.isfinite(self.extrinsics).all()):
            raise ValueError(f"{self.name}: cameras contain NaN or inf")
        if self.depth is not None:
            if self.depth.shape != (T, H, W):
                raise ValueError(f"{self.name}: depth must be ({T},{H},{W}), got {tuple(self.depth.shape)}")
            finite = torch.isfinite(self.depth) & (self.depth > 0)
            self.depth_valid = finite if self.depth_valid is None else (self.depth_valid.bool() & finite)
            self.depth = torch.where(finite, self.depth, torch.zeros_like(self.depth))
        if self.tracks_3d is not None:
            N = self.tracks_3d.shape[1] if self.tracks_3d.ndim == 3 else -1
            if self.tracks_3d.shape != (T, N, 3):
                raise ValueError(f"{self.name}: tracks_3d must be ({T},N,3), got {tuple(self.tracks_3d.shape)}")
            for key in ("track_visible", "track_valid"):
                v = getattr(self, key)
                if v is not None and v.shape != (T, N):
                    raise ValueError(f"{self.name}: {key} must be ({T},{N}), got {tuple(v.shape)}")
            if self.tracks_2d is not None and self.tracks_2d.shape != (T, N, 2):
                raise ValueError(f"{self.name}: tracks_2d must be ({T},{N},2), got {tuple(self.tracks_2d.shape)}")
            finite = torch.isfinite(self.tracks_3d).all(-1)
            valid = finite if self.track_valid is None else self.track_valid.bool() & finite
            self.track_valid = valid
            self.track_visible = valid if self.track_visible is None else self.track_visible.bool() & valid
            self.tracks_3d = torch.where(finite[..., None], self.tracks_3d, torch.zeros_like(self.tracks_3d))
            if self.tracks_2d is not None:
                self.tracks_2d = torch.nan_to_num(self.tracks_2d, nan=0.0, posinf=0.0, neginf=0.0)

    @property
    def num_frames(self) -> int:
        """Number of views T."""
        return int(self.images.shape[0])

    def select(self, frames: Tensor) -> RawClip:
        """The clip restricted to views ``frames`` (L,) long, in that order."""
        kw: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            kw[f.name] = v[frames] if isinstance(v, Tensor) else v
        return RawClip(**kw)


def sample_clip_frames(
    num_frames: int, num_views: Sequence[int] | int, generator: torch.Generator, max_stride: int = 1
) -> Tensor:
    """Temporally sorted frame indices (L,): L drawn in num_views (min, max), a random stride, random start."""
    if num_frames < 1:
        raise ValueError(f"a sequence needs at least one frame, got {num_frames}")
    lo, hi = (num_views, num_views) if isinstance(num_views, int) else (int(num_views[0]), int(num_views[1]))
    if lo < 1 or hi < lo:
        raise ValueError(f"num_views must be >= 1 and min <= max, got {num_views}")
    L = int(torch.randint(lo, hi + 1, (1,), generator=generator))
    L = min(L, num_frames)
    top = max(1, min(int(max_stride), (num_frames - 1) // max(L - 1, 1)))
    stride = int(torch.randint(1, top + 1, (1,), generator=generator))
    span = (L - 1) * stride + 1
    start = int(torch.randint(0, num_frames - span + 1, (1,), generator=generator))
    return start + stride * torch.arange(L)


def resize_clip(
    clip: RawClip, max_side: int | None = 504, multiple: int = 14, size: tuple[int, int] | None = None
) -> RawClip:
    """Resize keeping the aspect ratio so the longer side is <= max_side and both sides are multiples.

    ``size`` (H, W), when given, is the exact output size instead (aspect not kept).
    Images are resized bilinearly (antialiased), depth and validity by nearest neighbour;
    intrinsics follow the pixel-centre convention; normalized uv are unchanged by construction.
    """
    T, _, H, W = clip.images.shape
    if size is not None:
        h, w = int(size[0]), int(size[1])
        if h < 1 or w < 1:
            raise ValueError(f"size must be positive (H, W), got {tuple(size)}")
    else:
        h, w = target_size(H, W, max_side, multiple)
    if (h, w) == (H, W):
        return clip
    sx, sy = w / W, h / H
    images = F.interpolate(clip.images, size=(h, w), mode="bilinear", align_corners=False, antialias=True).clamp(0, 1)
    K = clip.intrinsics.clone()
    K[:, 0, 0] *= sx
    K[:, 1, 1] *= sy
    K[:, 0, 2] = (K[:, 0, 2] + 0.5) * sx - 0.5
    K[:, 1, 2] = (K[:, 1, 2] + 0.5) * sy - 0.5
    depth = valid = None
    if clip.depth is not None:
        # nearest keeps depth edges sharp (no mixed foreground/background values)
        depth = F.interpolate(clip.depth[:, None], size=(h, w), mode="nearest-exact")[:, 0]
        assert clip.depth_valid is not None  # __post_init__ sets it whenever depth is set
        valid = F.interpolate(clip.depth_valid[:, None].float(), size=(h, w), mode="nearest-exact")[:, 0] > 0.5
    t2d = None
    if clip.tracks_2d is not None:
        t2d = (clip.tracks_2d + 0.5) * clip.tracks_2d.new_tensor([sx, sy]) - 0.5
    return replace(clip, images=images, intrinsics=K, depth=depth, depth_valid=valid, tracks_2d=t2d)


def unproject_pixels(xy: Tensor, depth: Tensor, K: Tensor) -> Tensor:
    """Pixel coords xy (N,2), z-depth (N,), K (N,3,3) -> camera-frame points (N,3)."""
    if xy.ndim != 2 or xy.shape[-1] != 2 or depth.shape != xy.shape[:1] or K.shape != (xy.shape[0], 3, 3):
        raise ValueError(
            f"need xy (N,2), depth (N,), K (N,3,3); got {tuple(xy.shape)}, {tuple(depth.shape)}, {tuple(K.shape)}"
        )
    x = (xy[:, 0] - K[:, 0, 2]) / K[:, 0, 0]
    y = (xy[:, 1] - K[:, 1, 2]) / K[:, 1, 1]
    return torch.stack([x * depth, y * depth, depth], -1)


def _choose(weights: Tensor, counts: Tensor, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """Per row of weights (P,M) draw counts[p] indices: flat indices (Q,), row of each (Q,)."""
    P = weights.shape[0]
    n_max = int(counts.max())
    w = torch.where(weights.sum(-1, keepdim=True) > 0, weights, torch.ones_like(weights))
    idx = torch.multinomial(w, n_max, replacement=True, generator=generator)
    keep = torch.arange(n_max)[None] < counts[:, None]
    return idx[keep], torch.arange(P)[:, None].expand(P, n_max)[keep]


class _Queries(NamedTuple):
    """Drawn queries (Q,): source / target views, source uv, validity, 3D points at s and t, target uv, visibility."""

    s: Tensor
    t: Tensor
    uv: Tensor
    valid: Tensor
    X_s: Tensor
    X_t: Tensor
    tuv: Tensor
    visible: Tensor


def _track_queries(
    clip: RawClip,
    ext: Tensor,
    K: Tensor,
    pairs: Tensor,
    counts: Tensor,
    generator: torch.Generator,
    dynamic_query_fraction: float,
) -> _Queries:
    """Queries drawn from the clip's 3D tracks per pair, ``dynamic_query_fraction`` of them on moving points."""
    T, _, H, W = clip.images.shape
    s_p, t_p = pairs[:, 0], pairs[:, 1]
    assert clip.tracks_3d is not None
    X = transform_points(clip.extrinsics[0], clip.tracks_3d)  # (T,N,3) view-0 frame
    vis, val = clip.track_visible, clip.track_valid
    assert vis is not None and val is not None  # __post_init__ sets both whenever tracks_3d is set
    cand = (vis[s_p] & val[s_p] & val[t_p]).float()  # (P,N)
    moving = ((X[t_p] - X[s_p]).norm(dim=-1) > DYNAMIC_THRESHOLD_M).float() * cand
    n_mov, n_all = moving.sum(-1, keepdim=True), cand.sum(-1, keepdim=True)
    frac = torch.where(
        (n_mov > 0) & (n_mov < n_all), torch.full_like(n_mov, dynamic_query_fraction), (n_mov > 0).float()
    )
    w = moving * frac / n_mov.clamp_min(1) + (cand - moving) * (1 - frac) / (n_all - n_mov).clamp_min(1)
    n_idx, row = _choose(w, counts, generator)
    s, t = s_p[row], t_p[row]
    X_s, X_t = X[s, n_idx], X[t, n_idx]
    cam_s = transform_points(ext[s], X_s[:, None])
    uv, _ = project(cam_s, K[s], H, W)
    uv = uv[:, 0]
    valid = vis[s, n_idx] & val[s, n_idx] & val[t, n_idx]
    cam_t = transform_points(ext[t], X_t[:, None])
    tuv, z = project(cam_t, K[t], H, W)
    tuv, z = tuv[:, 0], z[:, 0]
    visible = vis[t, n_idx] & (tuv.abs() <= 1).all(-1) & (z > 0)
    return _Queries(s, t, uv, valid, X_s, X_t, tuv, visible)


def _depth_queries(
    depth: Tensor,
    dvalid: Tensor,
    ext: Tensor,
    K: Tensor,
    pairs: Tensor,
    counts: Tensor,
    generator: torch.Generator,
    depth_tolerance: float,
) -> _Queries:
    """Queries drawn from valid depth pixels of a static scene; visible in t where t's depth agrees."""
    T, H, W = depth.shape
    s_p, t_p = pairs[:, 0], pairs[:, 1]
    pix, row = _choose(dvalid[s_p].flatten(1).float(), counts, generator)
    s, t = s_p[row], t_p[row]
    xy = torch.stack([pix % W, pix // W], -1)
    uv = pixel_to_normalized(xy.float(), H, W)
    valid = dvalid[s, xy[:, 1], xy[:, 0]]
    pts = unproject_pixels(xy.float(), depth[s, xy[:, 1], xy[:, 0]], K[s])
    X_s = transform_points(invert_extrinsics(ext[s]), pts[:, None])[:, 0]
    X_t = X_s
    cam_t = transform_points(ext[t], X_t[:, None])
    tuv, z = project(cam_t, K[t], H, W)
    tuv, z = tuv[:, 0], z[:, 0]
    px = normalized_to_pixel(tuv, H, W).round().long()
    inside = (tuv.abs() <= 1).all(-1) & (z > 0)
    px = torch.stack([px[:, 0].clamp(0, W - 1), px[:, 1].clamp(0, H - 1)], -1)
    d_t = depth[t, px[:, 1], px[:, 0]]
    agree = dvalid[t, px[:, 1], px[:, 0]] & ((d_t - z).abs() <= depth_tolerance * z.abs())
    same = s == t
    visible = same | (inside & agree)
    tuv = torch.where(same[:, None], uv, tuv)
    return _Queries(s, t, uv, valid, X_s, X_t, tuv, visible)


def clip_to_sample(
    clip: RawClip,
    num_queries: int,
    generator: torch.Generator,
    self_pair_fraction: float = 0.25,
    dynamic_query_fraction: float = 0.5,
    depth_tolerance: float = 0.03,
    normalize: bool = True,
    dataset: str | None = None,
) -> dict[str, Any]:
    """Build the sample-contract dict of a (resized) clip: see the module docstring."""
    T, _, H, W = clip.images.shape
    ext = clip.extrinsics @ invert_extrinsics(clip.extrinsics[0])
    ext[0] = torch.eye(4)
    K = clip.intrinsics.float()
    has_tracks = clip.tracks_3d is not None and clip.tracks_3d.shape[1] > 0
    pairs = sample_pairs(T, self_pair_fraction, generator)
    if not has_tracks and not clip.static_scene:
        pairs[:, 1] = pairs[:, 0]
    counts = split_counts(num_queries, pairs.shape[0])
    depth = clip.depth if clip.depth is not None else torch.zeros(T, H, W)
    dvalid = clip.depth_valid if clip.depth_valid is not None else torch.zeros(T, H, W, dtype=torch.bool)
    if has_tracks:
        q = _track_queries(clip, ext, K, pairs, counts, generator, dynamic_query_fraction)
    else:
        q = _depth_queries(depth, dvalid, ext, K, pairs, counts, generator, depth_tolerance)
    flow = torch.where((q.s == q.t)[:, None], torch.zeros_like(q.X_s), q.X_t - q.X_s)
    vm = q.valid[:, None].float()
    sample: dict[str, Any] = {
        "images": clip.images.float().contiguous(),
        "depth": depth.float().contiguous(),
        "depth_valid": dvalid.bool().contiguous(),
        "intrinsics": K.contiguous(),
        "extrinsics": ext.float().contiguous(),
        "query_uv": q.uv.float(),
        "query_s": q.s.long(),
        "query_t": q.t.long(),
        "target_uv": (q.tuv * vm).float(),
        "target_point": (q.X_t * vm).float(),
        "flow": (flow * vm).float(),
        "target_visible": q.visible & q.valid,
        "query_valid": q.valid,
        "dynamic": (flow.norm(dim=-1) > DYNAMIC_THRESHOLD_M) & q.valid,
        "scale": torch.tensor(1.0),
        "dataset": dataset or clip.name,
    }
    return normalize_sample(sample) if normalize else sample


# what reading a damaged or refused file raises (a pickle that would run code, a truncated zip or
# deflate stream): the clip is skipped with a warning naming it instead of stopping training
_BROKEN_CLIP = (
    ValueError,
    KeyError,
    OSError,
    IndexError,
    RuntimeError,
    EOFError,
    pickle.UnpicklingError,
    zipfile.BadZipFile,
    zlib.error,
)


class ClipDataset(Dataset, metaclass=abc.ABCMeta):
    """Base of all readers: frame sampling, resizing, query sampling, augmentation, error skipping.

    Subclasses fill ``self.sequences`` (any per-sequence handle) in ``__init__`` and implement
    ``sequence_length(i)`` and ``load_frames(i, frames) -> RawClip``. Sample ``index`` uses
    sequence ``index % len(sequences)`` and an RNG seeded by ``seed + index`` (deterministic).
    """

    dataset_name = "clips"

    def __init__(
        self,
        num_views: int | Sequence[int] = (4, 12),
        num_queries: int = 2048,
        max_side: int | None = 504,
        multiple: int = 14,
        max_stride: int = 3,
        self_pair_fraction: float = 0.25,
        dynamic_query_fraction: float = 0.5,
        samples_per_sequence: int = 1,
        augment: dict[str, Any] | bool | None = None,
        normalize: bool = True,
        seed: int = 0,
        max_retries: int = 8,
    ) -> None:
        self.num_views, self.num_queries = num_views, int(num_queries)
        self.max_side, self.multiple, self.max_stride = max_side, int(multiple), int(max_stride)
        self.self_pair_fraction, self.dynamic_query_fraction = float(self_pair_fraction), float(dynamic_query_fraction)
        self.samples_per_sequence, self.normalize, self.seed = int(samples_per_sequence), bool(normalize), int(seed)
        self.max_retries = int(max_retries)
        self.augment = None
        if augment:
            self.augment = ClipAugment(**(augment if isinstance(augment, dict) else {}))
        self.sequences: list[Any] = []

    # -- subclass API --------------------------------------------------------------------
    @abc.abstractmethod
    def sequence_length(self, i: int) -> int:
        """Number of frames of sequence i."""

    @abc.abstractmethod
    def load_frames(self, i: int, frames: Tensor) -> RawClip:
        """Load views ``frames`` (L,) of sequence i as a RawClip (its dataset's world frame)."""

    def load_sequence(self, i: int) -> RawClip:
        """All frames of sequence i."""
        return self.load_frames(i, torch.arange(self.sequence_length(i)))

    # -- Dataset -------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.sequences) * self.samples_per_sequence

    def make_sample(self, index: int) -> dict[str, Any]:
        """The sample of ``index`` without error skipping."""
        i = index % len(self.sequences)
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + index)
        frames = sample_clip_frames(self.sequence_length(i), self.num_views, g, self.max_stride)
        clip = resize_clip(self.load_frames(i, frames), self.max_side, self.multiple)
        sample = clip_to_sample(
            clip,
            self.num_queries,
            g,
            self.self_pair_fraction,
            self.dynamic_query_fraction,
            normalize=self.normalize,
            dataset=self.dataset_name,
        )
        if self.augment is not None:
            sample["images"] = self.augment(sample["images"], seed=int(torch.randint(0, 2**31 - 1, (1,), generator=g)))
        return sample

    def __getitem__(self, index: int) -> dict[str, Any]:
        """Sample ``index``; a broken clip is skipped (warning) for the next one, up to max_retries."""
        if len(self) == 0:
            raise IndexError(f"{type(self).__name__} has no readable sequences")
        err: Exception | None = None
        for k in range(self.max_retries + 1):
            j = (int(index) + k) % len(self)
            try:
                return self.make_sample(j)
            except _BROKEN_CLIP as e:
                err = e
                warnings.warn(
                    f"{type(self).__name__}: skipping sample {j} "
                    f"(sequence {self.sequences[j % len(self.sequences)]!r}): {e}",
                    stacklevel=2,
                )
        raise RuntimeError(f"{type(self).__name__}: {self.max_retries + 1} consecutive samples failed; last: {err}")
