"""2D rotary position embedding (RoPE) as used by VGGT and DA3.

The first half of each head is rotated by the row (y) position, the second half by the
column (x); within a half, channels ``j`` and ``j + head_dim / 4`` form a rotation pair
(rotate-half convention), with frequencies ``base ** (-4 j / head_dim)``.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["RopeTables", "rope_2d_tables", "apply_rope_2d", "grid_positions", "RotaryEmbedding2D"]

RopeTables = tuple[Tensor, Tensor]


def rope_2d_tables(pos: Tensor, head_dim: int, base: float = 100.0, dtype: torch.dtype = torch.float32) -> RopeTables:
    """Integer positions ``pos`` (L, 2) = (row, col) -> (cos, sin) tables, each (L, head_dim).

    The rotation's sign is folded into ``sin`` so that ``apply_rope_2d`` needs a single
    channel swap. Angles and their cos/sin are computed in float32 (the references'
    recipe, so results agree to the last bit) and only then cast to ``dtype``.
    """
    if pos.ndim != 2 or pos.shape[-1] != 2:
        raise ValueError(f"RoPE positions must be (L, 2), got {tuple(pos.shape)}")
    if head_dim % 4:
        raise ValueError(f"2D RoPE needs a head dim divisible by 4, got {head_dim}")
    if base <= 0:
        raise ValueError(f"RoPE base frequency must be > 0, got {base}")
    half = head_dim // 2
    inv_freq = 1.0 / (base ** (torch.arange(0, half, 2, device=pos.device).float() / half))  # (head_dim/4,)
    ang = pos.float()[:, :, None] * inv_freq  # (L, 2, head_dim/4)
    ang = torch.cat((ang, ang), dim=-1)  # (L, 2, head_dim/2)
    sign = torch.ones(2, half, device=pos.device)
    sign[:, : half // 2] = -1.0
    return ang.cos().flatten(1).to(dtype), (ang.sin() * sign).flatten(1).to(dtype)


def apply_rope_2d(t: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate ``t`` (..., L, head_dim) by tables ``cos`` / ``sin`` (L, head_dim) from ``rope_2d_tables``."""
    if t.shape[-2:] != cos.shape or cos.shape != sin.shape:
        raise ValueError(f"RoPE tables {tuple(cos.shape)} do not fit tokens {tuple(t.shape)}")
    hd = t.shape[-1]
    # Tables follow t's dtype so that low-precision attention stays in one dtype.
    cos, sin = cos.to(t.dtype), sin.to(t.dtype)
    # Swapping the two quarters of each half (the sign lives in ``sin``) is rotate-half.
    swapped = t.unflatten(-1, (2, 2, hd // 4)).flip(-2).flatten(-3)
    return torch.addcmul(t * cos, swapped, sin)


def grid_positions(h: int, w: int, num_special: int, device: torch.device | None = None) -> Tensor:
    """RoPE positions (num_special + h*w, 2): special tokens at (0, 0), patches row-major at (row+1, col+1)."""
    rows = torch.arange(h, device=device).repeat_interleave(w)
    cols = torch.arange(w, device=device).repeat(h)
    special = torch.zeros(num_special, 2, dtype=torch.long, device=device)
    return torch.cat((special, torch.stack((rows, cols), dim=-1) + 1), dim=0)


class RotaryEmbedding2D(nn.Module):
    """Parameter-free 2D RoPE with a fixed base frequency (a module so that models can hold and print it)."""

    def __init__(self, frequency: float = 100.0) -> None:
        super().__init__()
        if frequency <= 0:
            raise ValueError(f"RoPE frequency must be > 0, got {frequency}")
        self.frequency = float(frequency)

    def tables(self, positions: Tensor, head_dim: int, dtype: torch.dtype = torch.float32) -> RopeTables:
        """Positions (L, 2) as (row, col) -> (cos, sin), each (L, head_dim)."""
        return rope_2d_tables(positions, head_dim, self.frequency, dtype)

    # Shadows nn.Module.apply (a true override mismatch): the public name is kept because callers use
    # RotaryEmbedding2D.apply(x, tables); so Module.apply(fn) must not recurse into this module.
    @staticmethod
    def apply(x: Tensor, tables: RopeTables) -> Tensor:  # type: ignore[override]
        """Rotate x (..., L, head_dim) with ``tables`` (each (L, head_dim))."""
        return apply_rope_2d(x, *tables)

    def extra_repr(self) -> str:
        return f"frequency={self.frequency:g}"
