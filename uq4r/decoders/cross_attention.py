"""Source-to-target cross-attention: q_s attends to the whole target map M_t -> q_c."""

from __future__ import annotations

from collections.abc import Iterable
from typing import cast

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from uq4r.decoders.ffn import FFN
from uq4r.layers.fused import linear_add, linear_bias
from uq4r.registry import DECODERS

__all__ = ["CrossAttentionBlock", "CrossAttentionDecoder", "group_by_key"]


class CrossAttentionBlock(nn.Module):
    """Pre-LN block: x += Attn(LN(x), LN(m)); x += FFN(LN(x)). No dropout, no temporal embedding."""

    def __init__(self, dim: int, num_heads: int = 8, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} must be divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm_ffn = nn.LayerNorm(dim)
        self.ffn = FFN(dim, int(dim * mlp_ratio), dim)

    def keys_values(self, m: Tensor) -> tuple[Tensor, Tensor]:
        """m (G, N, D) target tokens -> keys, values (G, h, N, D/h) (computed once per call, shared by all tiles)."""
        G, N, D = m.shape
        h = self.num_heads
        k, v = linear_bias(self.norm_kv(m), self.kv).reshape(G, N, 2, h, D // h).permute(2, 0, 3, 1, 4)
        return k, v

    def attend(self, x: Tensor, k: Tensor, v: Tensor) -> Tensor:
        """x (G, Q, D) queries, k/v (G, h, N, D/h) -> (G, Q, D)."""
        G, Q, D = x.shape
        h = self.num_heads
        q = linear_bias(self.norm_q(x), self.q).reshape(G, Q, h, D // h).transpose(1, 2)
        a = F.scaled_dot_product_attention(q, k, v)
        # residual adds in the GEMMs' epilogues (in place, or fused in bf16 inference on CPU)
        y = linear_add(a.transpose(1, 2).reshape(G, Q, D), self.proj, x)
        return self.ffn(self.norm_ffn(y), residual=y)

    def forward(self, x: Tensor, m: Tensor) -> Tensor:
        """x (G, Q, D) queries, m (G, N, D) target tokens -> (G, Q, D)."""
        return self.attend(x, *self.keys_values(m))


def group_by_key(key: Tensor) -> tuple[Tensor, Tensor, Tensor, int, bool]:
    """Flat group keys (Q,) -> (unique keys (G,), group index (Q,), rank in group (Q,), max group size, in order).

    "In order": the keys come sorted in groups of equal size, so the flat order already is the
    padded (G, max size) layout (query i sits at group i // size, rank i % size).
    """
    groups, inverse, counts = torch.unique(key, return_inverse=True, return_counts=True)
    qmax = int(counts.max())
    if groups.numel() * qmax == key.numel() and bool((inverse[1:] >= inverse[:-1]).all()):
        return groups, inverse, torch.arange(key.numel(), device=key.device) % qmax, qmax, True
    order = torch.argsort(inverse, stable=True)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.empty_like(inverse)
    rank[order] = torch.arange(key.numel(), device=key.device) - starts[inverse[order]]
    return groups, inverse, rank, qmax, False


@DECODERS.register("cross_attention", test_config={"dim": 16, "num_blocks": 1, "num_heads": 2})
class CrossAttentionDecoder(nn.Module):
    """Stack of Pre-LN cross-attention blocks + linear readout (q_s, M_t) -> q_c.

    Queries of one call may target different views: they are grouped by (batch, target
    view) and padded into one batched attention, so only the chosen targets' tokens are
    attended and the cost does not grow with the clip length.
    """

    # the model passes ``tile_size`` only to decoders that declare it (results never depend on it)
    supports_tiling = True

    def __init__(self, dim: int = 256, num_blocks: int = 4, num_heads: int = 8, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        if num_blocks < 0:
            raise ValueError(f"num_blocks must be >= 0, got {num_blocks}")
        self.dim = dim
        self.blocks = nn.ModuleList(CrossAttentionBlock(dim, num_heads, mlp_ratio) for _ in range(num_blocks))
        self.norm = nn.LayerNorm(dim)
        self.readout = nn.Linear(dim, dim)

    def _blocks(self) -> Iterable[CrossAttentionBlock]:
        """``self.blocks`` typed as what it holds (ModuleList types its items as Module)."""
        return cast("Iterable[CrossAttentionBlock]", self.blocks)

    def example_inputs(self, batch_size: int = 2) -> tuple[Tensor, Tensor, Tensor]:
        """(q_s (B, 5, D), t (B, 5), target tokens (B, 3, 6, D))."""
        return (
            torch.randn(batch_size, 5, self.dim),
            torch.randint(0, 3, (batch_size, 5)),
            torch.randn(batch_size, 3, 6, self.dim),
        )

    def forward(self, q_s: Tensor, t: Tensor, targets: Tensor, tile_size: int | None = None) -> Tensor:
        """q_s (B, Q, D), t (B, Q) long, targets (B, T, N, D) token maps -> q_c (B, Q, D).

        ``tile_size`` (queries per tile, all groups together; None = one tile) runs the
        block stack depth-first on tiles of the padded groups: keys/values are computed once
        per call, each tile's activations stay cache-sized, and groups that have no queries
        left in a tile are dropped from it, so unequal groups cost their real size rather
        than the largest group's. Results do not depend on the tiling.
        """
        B, Q, D = q_s.shape
        T, N = targets.shape[1], targets.shape[2]
        key = (torch.arange(B, device=t.device)[:, None] * T + t).reshape(-1)
        groups, inverse, rank, qmax, in_order = group_by_key(key)
        G = groups.numel()
        # queries that already come as whole groups in order (each batch item's chunk targets one
        # view, as predict's and eval's chunks do) are their own padded layout: no scatter, no gather
        if in_order:
            x = q_s.reshape(G, qmax, D)
        else:
            x = q_s.new_zeros(G, qmax, D)
            x[inverse, rank] = q_s.reshape(B * Q, D)
        m = targets.reshape(B * T, N, D)[groups]
        kvs = [blk.keys_values(m) for blk in self._blocks()]
        if tile_size is None or G * qmax <= int(tile_size):
            out = self._stack(x, kvs)
        else:
            counts = torch.bincount(inverse, minlength=G).tolist()
            # every row a query occupies is written below; padding rows are never read back
            out = x.new_empty(G, qmax, D)
            i = 0
            while i < qmax:
                active = [g for g in range(G) if counts[g] > i]
                rows = max(1, int(tile_size) // len(active))  # a tile keeps ~tile_size rows as groups drop out
                if len(active) == G:
                    out[:, i : i + rows] = self._stack(x[:, i : i + rows], kvs)
                else:
                    sel = torch.tensor(active, device=x.device)
                    sub = [(k[sel], v[sel]) for k, v in kvs]
                    out[sel, i : i + rows] = self._stack(x[sel, i : i + rows], sub)
                i += rows
        return out.reshape(B, Q, D) if in_order else out[inverse, rank].reshape(B, Q, D)

    def _stack(self, x: Tensor, kvs: list[tuple[Tensor, Tensor]]) -> Tensor:
        for blk, (k, v) in zip(self._blocks(), kvs):
            x = blk.attend(x, k, v)
        return linear_bias(self.norm(x), self.readout)
