"""Photometric / blur / JPEG-compression augmentation of a clip with kornia (no flips).

Geometry is untouched (the paper uses no horizontal flip), so supervision stays exact. Colour
jitter uses one draw per clip (views of one clip keep consistent colours, as a real camera
does); blur and JPEG quality are drawn per view (they vary frame to frame in real video).
Deterministic for a given ``seed``: kornia draws from the global RNG, which is forked.
"""

from __future__ import annotations

from collections.abc import Sequence

import kornia.augmentation as KA
import torch
from torch import Tensor

__all__ = ["ClipAugment"]


def _range(v: Sequence[float], name: str) -> tuple[float, float]:
    """A (low, high) pair from a config sequence."""
    if len(v) != 2:
        raise ValueError(f"{name} must be (low, high), got {tuple(v)}")
    return v[0], v[1]


class ClipAugment:
    """Callable ``(images (T,3,H,W) in [0,1], seed) -> augmented images (T,3,H,W)``."""

    def __init__(
        self,
        brightness: float = 0.2,
        contrast: float = 0.2,
        saturation: float = 0.2,
        hue: float = 0.02,
        jitter_p: float = 0.8,
        blur_p: float = 0.2,
        blur_sigma: Sequence[float] = (0.1, 1.5),
        jpeg_p: float = 0.3,
        jpeg_quality: Sequence[float] = (40.0, 95.0),
    ) -> None:
        self.jitter = KA.ColorJitter(brightness, contrast, saturation, hue, p=jitter_p, same_on_batch=True)
        self.blur = KA.RandomGaussianBlur((5, 5), _range(blur_sigma, "blur_sigma"), p=blur_p) if blur_p > 0 else None
        self.jpeg = KA.RandomJPEG(jpeg_quality=_range(jpeg_quality, "jpeg_quality"), p=jpeg_p) if jpeg_p > 0 else None

    def __call__(self, images: Tensor, seed: int | None = None) -> Tensor:
        """Augment one clip (T,3,H,W) in [0,1]; same seed -> same output."""
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (T,3,H,W), got {tuple(images.shape)}")
        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(seed)
            with torch.no_grad():
                x = self.jitter(images)
                if self.blur is not None:
                    x = self.blur(x)
                if self.jpeg is not None:
                    x = self.jpeg(x.clamp(0, 1))
        return x.clamp(0, 1).contiguous()
