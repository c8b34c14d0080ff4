"""Batch samples whose clips differ in length (T) and query count (Q).

Views are padded to the longest clip by repeating the clip's last view (cameras stay finite and
invertible) and flagged in ``view_mask (B,T)``; queries are padded with zeros, flagged in
``query_mask (B,Q)`` and marked invalid (``query_valid`` False), so masked losses ignore them.
All clips of a batch must share H and W (resizing is the dataset's job).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from uq4r.data.sample import TENSOR_KEYS

__all__ = ["collate_samples", "VIEW_KEYS", "QUERY_KEYS"]

VIEW_KEYS = ("images", "depth", "depth_valid", "intrinsics", "extrinsics")
QUERY_KEYS = (
    "query_uv",
    "query_s",
    "query_t",
    "target_uv",
    "target_point",
    "flow",
    "target_visible",
    "query_valid",
    "dynamic",
)


def _pad(x: Tensor, n: int, mode: str) -> Tensor:
    extra = n - x.shape[0]
    if extra == 0:
        return x
    fill = x[-1:].expand(extra, *x.shape[1:]) if mode == "repeat" else x.new_zeros(extra, *x.shape[1:])
    return torch.cat([x, fill], 0)


def collate_samples(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """List of sample dicts -> batch dict: tensors (B, ...), view_mask (B,T), query_mask (B,Q), dataset list."""
    if not samples:
        raise ValueError("cannot collate an empty list of samples")
    sizes = {tuple(s["images"].shape[-2:]) for s in samples}
    if len(sizes) > 1:
        raise ValueError(f"samples in a batch must share H x W, got {sorted(sizes)} (resize in the dataset)")
    T = max(s["images"].shape[0] for s in samples)
    Q = max(s["query_uv"].shape[0] for s in samples)
    out: dict[str, Any] = {}
    for k in VIEW_KEYS:
        out[k] = torch.stack([_pad(s[k], T, "repeat") for s in samples])
    for k in QUERY_KEYS:
        out[k] = torch.stack([_pad(s[k], Q, "zeros") for s in samples])
    out["scale"] = torch.stack([torch.as_tensor(s["scale"], dtype=torch.float32).reshape(()) for s in samples])
    out["view_mask"] = torch.stack([torch.arange(T) < s["images"].shape[0] for s in samples])
    out["query_mask"] = torch.stack([torch.arange(Q) < s["query_uv"].shape[0] for s in samples])
    out["dataset"] = [s["dataset"] for s in samples]
    missing = set(TENSOR_KEYS) - set(out)
    if missing:  # the contract grew without this function
        raise KeyError(f"collate_samples does not handle sample keys {sorted(missing)}")
    return out
