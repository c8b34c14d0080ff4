"""The contract every registered backbone fulfils.

A backbone maps a clip ``images (B, T, 3, H, W)`` in [0, 1] to

* ``layers``: a list of 4 tensors ``(B, T, h_l, w_l, C_l)`` ordered shallow/fine -> deep --
  for the ViT families patch tokens (special tokens removed) from 4 chosen blocks, all at
  ``h = H // patch_size``, ``w = W // patch_size``; a hybrid backbone (``hybrid_vit``) may
  return finer levels first (any resolution: the pyramid and the sampling work in
  normalized coordinates);
* ``camera``: per-view camera tokens ``(B, T, C_cam)`` read by the camera head.

Each backbone normalizes the [0, 1] input itself (ImageNet mean/std for the DINOv2
families), exposes ``patch_size``, ``layer_dims`` (``C_l`` per returned layer) and
``camera_dim``, and must work for any ``T >= 1``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

__all__ = ["BackboneOutput", "Backbone", "check_images"]


@dataclass
class BackboneOutput:
    """Backbone features: ``layers`` 4 x (B, T, h, w, C_l), ``camera`` (B, T, C_cam)."""

    layers: list[Tensor]
    camera: Tensor


class Backbone(nn.Module):
    """Base class: subclasses set the three attributes and implement ``forward``."""

    patch_size: int = 14
    layer_dims: tuple[int, ...] = ()
    camera_dim: int = 0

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
