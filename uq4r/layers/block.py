"""Pre-norm transformer block (DINOv2 / VGGT / DA3 layout) with LayerScale, stochastic depth and qk-norm."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from uq4r.layers.attention import Attention
from uq4r.layers.ffn import make_ffn
from uq4r.layers.rope import RopeTables

__all__ = ["LayerScale", "DropPath", "Block", "maybe_checkpoint"]


class LayerScale(nn.Module):
    """x (..., C) -> x * gamma (C,), gamma initialised to ``init_values`` (key ``gamma`` as timm/DINOv2)."""

    def __init__(self, dim: int, init_values: float = 1e-5) -> None:
        super().__init__()
        self.gamma = nn.Parameter(init_values * torch.ones(dim))

    def forward(self, x: Tensor) -> Tensor:
        """x (..., C) -> (..., C)."""
        return x * self.gamma


class DropPath(nn.Module):
    """Stochastic depth: in training, zero a sample's residual branch with probability ``p`` (rescaled)."""

    def __init__(self, p: float = 0.0) -> None:
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"drop path probability must be in [0, 1), got {p}")
        self.p = p

    def forward(self, x: Tensor) -> Tensor:
        """x (N, ...) -> (N, ...)."""
        if not self.training or self.p == 0.0:
            return x
        keep = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(1.0 - self.p)
        return x * keep / (1.0 - self.p)

    def extra_repr(self) -> str:
        return f"p={self.p:g}"


class Block(nn.Module):
    """x (N, L, C) -> x + ls1(attn(norm1 x)), then + ls2(ffn(norm2 x)); keys as timm's / VGGT's / DA3's Block.

    ``init_values`` None or 0 drops LayerScale; ``qk_norm_eps`` defaults to ``norm_eps``;
    ``ffn_layer`` is 'mlp' (GELU) or 'swiglu' (DINOv2's fused SwiGLU).
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        ffn_bias: bool = True,
        init_values: float | None = None,
        qk_norm: bool = False,
        norm_eps: float = 1e-5,
        drop_path: float = 0.0,
        ffn_layer: str = "mlp",
        qk_norm_eps: float | None = None,
    ) -> None:
        super().__init__()
        qk_eps = norm_eps if qk_norm_eps is None else qk_norm_eps
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(
            dim, num_heads, qkv_bias=qkv_bias, proj_bias=proj_bias, qk_norm=qk_norm, qk_norm_eps=qk_eps
        )
        self.ls1: nn.Module = LayerScale(dim, init_values) if init_values else nn.Identity()
        self.drop_path1: nn.Module = DropPath(drop_path) if drop_path > 0 else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = make_ffn(ffn_layer, dim, int(dim * mlp_ratio), bias=ffn_bias)
        self.ls2: nn.Module = LayerScale(dim, init_values) if init_values else nn.Identity()
        self.drop_path2: nn.Module = DropPath(drop_path) if drop_path > 0 else nn.Identity()

    @staticmethod
    def _residual(x: Tensor, y: Tensor, ls: nn.Module, dp: nn.Module) -> Tensor:
        if isinstance(ls, LayerScale) and isinstance(dp, nn.Identity):
            # One fused pass for scale + residual instead of two.
            return torch.addcmul(x, y, ls.gamma)
        return x + dp(ls(y))

    def forward(self, x: Tensor, rope: RopeTables | None = None) -> Tensor:
        """x (N, L, C), optional RoPE tables 2 x (L, head_dim) -> (N, L, C)."""
        x = self._residual(x, self.attn(self.norm1(x), rope), self.ls1, self.drop_path1)
        return self._residual(x, self.mlp(self.norm2(x)), self.ls2, self.drop_path2)


def maybe_checkpoint(fn: Callable[..., Tensor], *args: Any, enabled: bool) -> Tensor:
    """fn(*args), recomputed in backward instead of stored when ``enabled`` and autograd is recording."""
    if enabled and torch.is_grad_enabled():
        return checkpoint(fn, *args, use_reentrant=False)
    return fn(*args)
