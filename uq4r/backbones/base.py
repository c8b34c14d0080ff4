"""The contract every registered backbone fulfils.

A backbone maps a clip ``images (B, T, 3, H, W)`` in [0, 1] to

* ``layers``: a list of ``num_levels`` tensors ``(B, T, h_l, w_l, C_l)`` ordered shallow/fine
  -> deep -- for the ViT families patch tokens (special tokens removed) from the blocks named
  by ``out_layers`` (any non-empty list; 4 in the shipped configs), all at
  ``h = H // patch_size``, ``w = W // patch_size``; a hybrid backbone (``hybrid_vit``) may
  return finer levels first (any resolution: the pyramid and the sampling work in
  normalized coordinates);
* ``camera``: per-view camera tokens ``(B, T, C_cam)`` read by the camera head.

Each backbone normalizes the [0, 1] input itself (ImageNet mean/std for the DINOv2
families), exposes ``patch_size``, ``layer_dims`` (``C_l`` per returned layer, so
``num_levels == len(layer_dims)`` is known at build time) and ``camera_dim``, and must work
for any ``T >= 1``.
"""

from __future__ import annotations

import operator
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

__all__ = [
    "BackboneOutput",
    "Backbone",
    "check_images",
    "check_out_layers",
    "per_view_tokens",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
]

# The DINOv2 families normalize [0, 1] input with these (so do our from-scratch ViTs).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class BackboneOutput:
    """Backbone features: ``layers`` num_levels x (B, T, h, w, C_l), ``camera`` (B, T, C_cam)."""

    layers: list[Tensor]
    camera: Tensor


class Backbone(nn.Module):
    """Base class: subclasses set ``patch_size``, ``layer_dims``, ``camera_dim`` (and ``embed_dim``) and implement ``forward``."""

    patch_size: int = 14
    layer_dims: tuple[int, ...] = ()
    camera_dim: int = 0
    # trunk width: a bf16 region keeps a backbone narrower than uq4r.runtime.precision.BF16_MIN_BACKBONE_WIDTH
    # in fp32 (no gain there); 0 (undeclared) runs under autocast
    embed_dim: int = 0

    @property
    def num_levels(self) -> int:
        """How many feature levels ``forward`` returns (``len(layer_dims)``), known before any forward."""
        return len(self.layer_dims)

    def example_inputs(self, batch_size: int = 1) -> tuple[Tensor]:
        """A small valid clip (batch_size, 2, 3, 2p, 3p) in [0, 1] (the conformance suite's input)."""
        p = self.patch_size
        return (torch.rand(batch_size, 2, 3, 2 * p, 3 * p),)


def check_images(images: Tensor, patch_size: int) -> None:
    """Raise ValueError unless images is a finite (B, T, 3, H, W) clip divisible by the patch size."""
    if not isinstance(images, Tensor):
        raise ValueError(f"images must be a torch.Tensor, got {type(images).__name__}")
    if images.ndim != 5 or images.shape[2] != 3:
        raise ValueError(f"images must be (B, T, 3, H, W), got shape {tuple(images.shape)}")
    B, T, _, H, W = images.shape
    if B < 1 or T < 1:
        raise ValueError(f"images must hold at least one clip and one view, got shape {tuple(images.shape)}")
    if H % patch_size or W % patch_size:
        raise ValueError(
            f"image height and width must be multiples of the patch size {patch_size}, got H={H}, W={W} "
            "(resize in the data pipeline)"
        )
    if not torch.isfinite(images).all():
        raise ValueError("images contain NaN or inf values")


def check_out_layers(
    out_layers: Sequence[int], depth: int, *, unique: bool = True, increasing: bool = False
) -> tuple[int, ...]:
    """Validate block indices to return features from -> tuple of ints; ValueError names what is wrong.

    Any non-empty list of indices in ``[0, depth)``; ``unique`` refuses repeats,
    ``increasing`` also asks for block order (backbones that collect outputs while
    running the blocks return them in that order, so another order would be silently lost).
    """
    if isinstance(out_layers, (str, bytes)) or not isinstance(out_layers, Sequence):
        raise ValueError(f"out_layers must be a list of block indices, got {out_layers!r}")
    if any(isinstance(i, bool) or not hasattr(i, "__index__") for i in out_layers):
        raise ValueError(f"out_layers must hold integer block indices, got {list(out_layers)}")
    idx = tuple(operator.index(i) for i in out_layers)
    if not idx:
        raise ValueError("out_layers must name at least one block, got an empty list")
    bad = [i for i in idx if not 0 <= i < depth]
    if bad:
        raise ValueError(f"out_layers {list(idx)} has indices {bad} outside [0, {depth}) for depth {depth}")
    if unique and len(set(idx)) != len(idx):
        raise ValueError(f"out_layers {list(idx)} repeats a block; name each block once")
    if increasing and list(idx) != sorted(idx):
        raise ValueError(f"out_layers {list(idx)} must be in increasing block order (outputs come in that order)")
    return idx


def per_view_tokens(pair: Tensor, num_views: int) -> Tensor:
    """Learned tokens (2, ...) [reference view, other views] -> (num_views, ...): view 0 takes the first.

    VGGT's convention, shared by every multi-view family here: the reference view
    (view 0, the world frame) has its own camera/register tokens, all others share one.
    """
    if pair.shape[0] != 2:
        raise ValueError(f"expected a (2, ...) pair of [reference, other] tokens, got {tuple(pair.shape)}")
    if num_views < 1:
        raise ValueError(f"num_views must be >= 1, got {num_views}")
    return torch.cat([pair[:1], pair[1:].expand(num_views - 1, *pair.shape[1:])], dim=0)
