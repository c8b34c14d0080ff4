"""Multi-head self-attention; every attention product in the backbones goes through ``attention``."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from uq4r.layers.rope import RopeTables, apply_rope_2d

__all__ = ["attention", "Attention"]


def attention(q: Tensor, k: Tensor, v: Tensor, dropout_p: float = 0.0) -> Tensor:
    """softmax(q k^T / sqrt(d)) v: q (N, heads, Lq, d), k/v (N, heads, Lk, d) -> (N, heads, Lq, d).

    The single place that picks the attention kernel (SDPA today), so that a faster
    path for a dtype or device is chosen once for every model.
    """
    return F.scaled_dot_product_attention(q, k, v, dropout_p=dropout_p)


class Attention(nn.Module):
    """Self-attention with optional per-head qk LayerNorm and 2D RoPE: x (N, L, C) -> (N, L, C).

    Keys ``qkv``, ``q_norm``, ``k_norm``, ``proj`` as timm's / DINOv2's / VGGT's attention.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int = 8,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        qk_norm: bool = False,
        qk_norm_eps: float = 1e-5,
        attn_drop: float = 0.0,
        proj_drop: float = 0.0,
    ) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.q_norm = nn.LayerNorm(self.head_dim, eps=qk_norm_eps) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=qk_norm_eps) if qk_norm else nn.Identity()
        self.attn_drop = attn_drop
        self.proj = nn.Linear(dim, dim, bias=proj_bias)
        self.proj_drop = nn.Dropout(proj_drop) if proj_drop > 0 else nn.Identity()

    def forward(self, x: Tensor, rope: RopeTables | None = None) -> Tensor:
        """x (N, L, C), ``rope`` (cos, sin) tables 2 x (L, head_dim) or None -> (N, L, C)."""
        N, L, C = x.shape
        q, k, v = self.qkv(x).view(N, L, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            q, k = apply_rope_2d(q, *rope), apply_rope_2d(k, *rope)
        x = attention(q, k, v, self.attn_drop if self.training else 0.0)
        return self.proj_drop(self.proj(x.transpose(1, 2).reshape(N, L, C)))
