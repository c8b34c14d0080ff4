"""Input rules of the Python API, written once (``UniQuery4R.encode``, ``Predictor.predict``).

Images:

- ``uint8`` is read as 0..255 and divided by 255;
- floating point (float16 / bfloat16 / float32 / float64) must lie in [0, 1], with a tolerance of
  ``RANGE_TOLERANCE`` for resampling overshoot; anything else (0..255 floats, [-1, 1]
  normalisation) is a ValueError naming the range found and the fix;
- the result is cast to the model's parameter dtype (so float64 arrays from numpy just work);
- NaN / inf, other integer types and bool are ValueErrors.

Query coordinates ``uv`` (normalized, align_corners=False: pixel centre x sits at
(x + 0.5) / W * 2 - 1) may lie outside [-1, 1]: features are then sampled at the nearest
border pixel (``grid_sample`` with ``padding_mode="border"``, see
``uq4r.decoders.sampling.bilinear_taps``) while the uv position embedding sees the raw value,
so answers far outside the image are extrapolations. NaN / inf uv are errors (``_check_query``).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["RANGE_TOLERANCE", "param_dtype", "to_unit_range", "prepare_images"]

RANGE_TOLERANCE = 1e-3


def param_dtype(module: nn.Module) -> torch.dtype:
    """The floating dtype of ``module``'s first floating parameter (float32 if none)."""
    for p in module.parameters():
        if p.is_floating_point():
            return p.dtype
    return torch.float32


def to_unit_range(x: Tensor, dtype: torch.dtype = torch.float32, what: str = "images") -> Tensor:
    """Images of any shape, uint8 0..255 or float in [0, 1] -> float ``dtype`` in [0, 1]; ValueError otherwise."""
    if not isinstance(x, Tensor):
        raise ValueError(f"{what} must be a torch.Tensor, got {type(x).__name__}")
    if x.dtype == torch.uint8:
        return x.to(dtype) / 255.0
    if not x.is_floating_point():
        raise ValueError(f"{what} must be uint8 (0..255) or floating point in [0, 1], got dtype {x.dtype}")
    if x.numel() == 0:
        return x.to(dtype)
    lo_t, hi_t = torch.aminmax(x.detach().float() if x.dtype in (torch.float16, torch.bfloat16) else x.detach())
    lo, hi = float(lo_t), float(hi_t)
    if not (torch.isfinite(torch.tensor([lo, hi])).all()):
        raise ValueError(f"{what} contain NaN or inf")
    if lo < -RANGE_TOLERANCE or hi > 1 + RANGE_TOLERANCE:
        if lo >= -RANGE_TOLERANCE and hi <= 255 + RANGE_TOLERANCE:
            fix = "they look like 0..255 values: divide by 255 or pass uint8"
        elif lo >= -1 - RANGE_TOLERANCE and hi <= 1 + RANGE_TOLERANCE:
            fix = "they look normalized to [-1, 1]: pass (x + 1) / 2"
        else:
            fix = "rescale them to [0, 1] (uq4r normalizes internally)"
        raise ValueError(f"float {what} must lie in [0, 1], found values in [{lo:.4g}, {hi:.4g}]; {fix}")
    return x.to(dtype)


def prepare_images(images: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
    """images (B, T, 3, H, W) uint8 or float in [0, 1] -> (B, T, 3, H, W) ``dtype`` in [0, 1]; clear ValueErrors."""
    if not isinstance(images, Tensor):
        raise ValueError(f"images must be a torch.Tensor (B, T, 3, H, W), got {type(images).__name__}")
    if images.ndim != 5 or images.shape[2] != 3:
        raise ValueError(f"images must be (B, T, 3, H, W) RGB, got shape {tuple(images.shape)}")
    return to_unit_range(images, dtype)
