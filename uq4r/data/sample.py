"""The sample contract every dataset returns, its checker and the one normalization.

One sample is one clip (metric units unless normalized) plus supervision for queries:

=================  ==============  ============================================================
key                shape / dtype   meaning
=================  ==============  ============================================================
images             (T,3,H,W) f32   RGB in [0, 1]
depth              (T,H,W) f32     z in each view's camera (0 where invalid)
depth_valid        (T,H,W) bool    depth is ground truth
intrinsics         (T,3,3) f32     OpenCV K, pixel centres at integers
extrinsics         (T,4,4) f32     world-to-camera, world = view-0 camera (view 0 = identity)
query_uv           (Q,2) f32       source uv, normalized, align_corners=False
query_s, query_t   (Q,) i64        source / target view
target_uv          (Q,2) f32       projection of target_point into view t (not clipped)
target_point       (Q,3) f32       P: target-time position of the source point, view-0 frame
flow               (Q,3) f32       dP = P(t) - P(s), view-0 frame
target_visible     (Q,) bool       in view t's image and not occluded (depth test)
query_valid        (Q,) bool       the fields above are ground truth for this query
dynamic            (Q,) bool       metric |dP| > 0.02 m (decided before normalization)
scale              () f32          metres per unit of the geometry above (1 = metric)
dataset            str             dataset name (per-dataset loss weights)
=================  ==============  ============================================================

Invalid entries are zero-filled (never NaN) so that masked losses stay finite.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from uq4r.geometry import invert_extrinsics, transform_points, unproject_depth

__all__ = [
    "SAMPLE_KEYS",
    "TENSOR_KEYS",
    "DYNAMIC_THRESHOLD_M",
    "validate_sample",
    "clip_scale",
    "normalize_sample",
    "Normalize",
]

DYNAMIC_THRESHOLD_M = 0.02

# key -> (dtype, shape spec). Letters are dimensions that must agree across keys.
_SPEC: dict[str, tuple[torch.dtype, tuple[Any, ...]]] = {
    "images": (torch.float32, ("T", 3, "H", "W")),
    "depth": (torch.float32, ("T", "H", "W")),
    "depth_valid": (torch.bool, ("T", "H", "W")),
    "intrinsics": (torch.float32, ("T", 3, 3)),
    "extrinsics": (torch.float32, ("T", 4, 4)),
    "query_uv": (torch.float32, ("Q", 2)),
    "query_s": (torch.int64, ("Q",)),
    "query_t": (torch.int64, ("Q",)),
    "target_uv": (torch.float32, ("Q", 2)),
    "target_point": (torch.float32, ("Q", 3)),
    "flow": (torch.float32, ("Q", 3)),
    "target_visible": (torch.bool, ("Q",)),
    "query_valid": (torch.bool, ("Q",)),
    "dynamic": (torch.bool, ("Q",)),
    "scale": (torch.float32, ()),
}
TENSOR_KEYS: tuple[str, ...] = tuple(_SPEC)
SAMPLE_KEYS: tuple[str, ...] = TENSOR_KEYS + ("dataset",)


def validate_sample(sample: Mapping[str, Any], atol: float = 1e-4) -> None:
    """Raise ValueError unless ``sample`` is exactly the sample contract (keys, shapes, dtypes, values)."""
    if not isinstance(sample, Mapping):
        raise ValueError(f"a sample must be a dict, got {type(sample).__name__}")
    keys = set(sample)
    missing = sorted(set(SAMPLE_KEYS) - keys)
    extra = sorted(keys - set(SAMPLE_KEYS))
    if missing or extra:
        raise ValueError(f"sample keys differ from the contract: missing {missing}, unexpected {extra}")
    if not isinstance(sample["dataset"], str):
        raise ValueError(f"sample['dataset'] must be a str, got {type(sample['dataset']).__name__}")
    dims: dict[str, int] = {}
    for key, (dtype, spec) in _SPEC.items():
        x = sample[key]
        if not isinstance(x, Tensor):
            raise ValueError(f"sample['{key}'] must be a torch.Tensor, got {type(x).__name__}")
        if x.dtype != dtype:
            raise ValueError(f"sample['{key}'] must have dtype {dtype}, got {x.dtype}")
        if x.ndim != len(spec):
            raise ValueError(f"sample['{key}'] must have shape {spec}, got {tuple(x.shape)}")
        for d, (want, got) in enumerate(zip(spec, x.shape)):
            if isinstance(want, int):
                if got != want:
                    raise ValueError(f"sample['{key}'] dim {d} must be {want}, got shape {tuple(x.shape)}")
            elif dims.setdefault(want, got) != got:
                raise ValueError(
                    f"sample['{key}'] has {want}={got} but another key has {want}={dims[want]} (shape {tuple(x.shape)})"
                )
        if x.is_floating_point() and not torch.isfinite(x).all():
            raise ValueError(f"sample['{key}'] contains NaN or inf")
    if dims["T"] < 1:
        raise ValueError("a sample needs at least one view")
    img = sample["images"]
    if img.numel() and (img.min() < 0 or img.max() > 1):
        raise ValueError(f"sample['images'] must lie in [0, 1], got range [{img.min():.3f}, {img.max():.3f}]")
    T = dims["T"]
    for key in ("query_s", "query_t"):
        v = sample[key]
        if v.numel() and (v.min() < 0 or v.max() >= T):
            raise ValueError(f"sample['{key}'] must index views 0..{T - 1}, got range [{v.min()}, {v.max()}]")
    eye = torch.eye(4, dtype=torch.float32)
    if not torch.allclose(sample["extrinsics"][0], eye, atol=atol):
        raise ValueError("sample['extrinsics'][0] must be the identity (world = view-0 camera)")
    if not (sample["extrinsics"][:, 3] - eye[3]).abs().max() <= atol:
        raise ValueError("sample['extrinsics'] last rows must be [0, 0, 0, 1]")
    if float(sample["scale"]) <= 0:
        raise ValueError(f"sample['scale'] must be positive, got {float(sample['scale'])}")


def clip_scale(
    depth: Tensor, depth_valid: Tensor, intrinsics: Tensor, extrinsics: Tensor, fallback: Tensor | None = None
) -> Tensor:
    """Mean distance to the view-0 origin of all valid depth points of the clip: () metres.

    depth (T,H,W), depth_valid (T,H,W), intrinsics (T,3,3), extrinsics (T,4,4) world-to-camera with
    world = view 0. Every view's valid points are moved into the view-0 frame first (the paper's
    "clip-level" mean). Without valid depth, ``fallback`` points (N,3) are used, else 1.
    """
    if depth.ndim != 3 or depth_valid.shape != depth.shape:
        raise ValueError(f"depth and depth_valid must be (T,H,W), got {tuple(depth.shape)}, {tuple(depth_valid.shape)}")
    if depth_valid.any():
        pts = unproject_depth(depth, intrinsics)  # (T,H,W,3) camera frames
        pts = transform_points(invert_extrinsics(extrinsics), pts.flatten(1, 2))  # (T,HW,3) view-0 frame
        d = pts.norm(dim=-1)[depth_valid.flatten(1)]
        d = d[torch.isfinite(d)]
        if d.numel():
            return d.mean().clamp_min(1e-6).to(torch.float32)
    if fallback is not None and fallback.numel():
        return fallback.norm(dim=-1).mean().clamp_min(1e-6).to(torch.float32)
    return torch.tensor(1.0)


def normalize_sample(sample: dict[str, Any]) -> dict[str, Any]:
    """Divide all geometry of a metric sample by its clip scale; records it in ``sample['scale']``.

    Scales depth, extrinsic translations, target_point and flow; intrinsics, uv, visibility and the
    dynamic flag (decided in metres) are unchanged. Idempotent: an already normalized sample
    (scale != 1) is returned as is, so a metric sample is recovered with ``x * sample['scale']``.
    """
    if float(sample["scale"]) != 1.0:
        return sample
    qv = sample["query_valid"]
    s = clip_scale(
        sample["depth"],
        sample["depth_valid"],
        sample["intrinsics"],
        sample["extrinsics"],
        fallback=sample["target_point"][qv],
    )
    out = dict(sample)
    out["depth"] = sample["depth"] / s
    ext = sample["extrinsics"].clone()
    ext[:, :3, 3] = ext[:, :3, 3] / s
    out["extrinsics"] = ext
    out["target_point"] = sample["target_point"] / s
    out["flow"] = sample["flow"] / s
    out["scale"] = s.reshape(()).to(torch.float32)
    return out


class Normalize:
    """Transform wrapper of :func:`normalize_sample` (usable in a transform list)."""

    def __call__(self, sample: dict[str, Any]) -> dict[str, Any]:
        """Normalize one sample dict (see normalize_sample)."""
        return normalize_sample(sample)
