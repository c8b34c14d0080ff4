"""Local-correlation refinement of q_c around the predicted correspondence (a small-scale aid).

The paper's decoder reads the target view only through cross-attention to M_t, whose tokens
are 8-14 px wide; at CPU scale that cannot resolve 1-4 px motion. This stage looks again,
locally: it reads the corr head's estimate u_t from q_c (detached, as in RAFT's iterative
updates), samples the target view's fine pyramid levels on a (2r+1)^2 grid of level-pixel
offsets around u_t, correlates them with the source feature at (u, v) of view s, and adds an
MLP update of [q_c, correlations, target feature at u_t, source feature] to q_c. Its last
layer starts near zero, so the model starts as the paper's. Off by default
(``model.refiner: null``).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from uq4r.decoders.sampling import sample_views
from uq4r.registry import REFINERS

__all__ = ["LocalCorrelationRefiner"]


@REFINERS.register("local_correlation", test_config={"dim": 16, "level_dims": (16, 16, 16, 16)})
class LocalCorrelationRefiner(nn.Module):
    """q_c (B, Q, D) + pyramid + (uv, s, t, u_t) -> refined q_c (B, Q, D)."""

    offsets: Tensor  # buffer (K, 2): pixel offsets of the correlation window

    def __init__(
        self,
        dim: int,
        level_dims: tuple[int, ...] | list[int],
        levels: tuple[int, ...] | list[int] = (0, 1),
        radius: int = 2,
        corr_head: str = "corr",
        mlp_ratio: float = 2.0,
    ) -> None:
        super().__init__()
        level_dims = tuple(int(c) for c in level_dims)
        self.levels = tuple(int(lv) for lv in levels)
        if not self.levels or any(not -len(level_dims) <= lv < len(level_dims) for lv in self.levels):
            raise ValueError(f"levels must name pyramid levels in [0, {len(level_dims)}), got {list(levels)}")
        if radius < 0:
            raise ValueError(f"radius must be >= 0, got {radius}")
        self.dim = dim
        self.level_dims = level_dims
        self.radius = int(radius)
        self.corr_head = corr_head
        r = torch.arange(-self.radius, self.radius + 1, dtype=torch.float32)
        dy, dx = torch.meshgrid(r, r, indexing="ij")
        self.register_buffer(
            "offsets", torch.stack([dx.reshape(-1), dy.reshape(-1)], -1), persistent=False
        )  # (K, 2) px
        K = self.offsets.shape[0]
        feat = sum(2 * level_dims[lv] for lv in self.levels)
        in_dim = dim + K * len(self.levels) + feat
        hidden = int(dim * mlp_ratio)
        self.norm = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, dim))
        # near-zero (not zero: every weight must get a gradient from step 0) so training starts from the paper's decoder
        last = self.mlp[-1]
        assert isinstance(last, nn.Linear)  # the Sequential ends in a Linear
        nn.init.normal_(last.weight, std=1e-3)
        nn.init.zeros_(last.bias)

    def example_inputs(self, batch_size: int = 1) -> tuple:
        """(q_c (B, 5, D), pyramid 4 x (B, C, 2, 6, 6), uv, s, t, u_t) for a 2-view clip."""
        pyr = [torch.randn(batch_size, c, 2, 6, 6) for c in self.level_dims]
        uv = torch.rand(batch_size, 5, 2) * 2 - 1
        s = torch.zeros(batch_size, 5, dtype=torch.long)
        return (torch.randn(batch_size, 5, self.dim), pyr, uv, s, 1 - s, uv.clone())

    def forward(self, q_c: Tensor, pyramid: list[Tensor], uv: Tensor, s: Tensor, t: Tensor, u_t: Tensor) -> Tensor:
        """q_c (B, Q, D), pyramid levels (B, C_l, T, H_l, W_l), uv/u_t (B, Q, 2), s/t (B, Q) -> (B, Q, D)."""
        B, Q, _ = q_c.shape
        K = self.offsets.shape[0]
        parts = [self.norm(q_c)]
        u_t = u_t.detach().clamp(-1.5, 1.5)  # a wild early estimate still samples the border
        for lv in self.levels:
            vol = pyramid[lv]
            H, W = vol.shape[-2:]
            f_s = sample_views(vol, uv, s)  # (B, Q, C)
            step = self.offsets.to(u_t.dtype) * u_t.new_tensor([2.0 / W, 2.0 / H])  # level pixels -> normalized
            grid = (u_t[:, :, None, :] + step).reshape(B, Q * K, 2)
            f_t = sample_views(vol, grid, t[:, :, None].expand(B, Q, K).reshape(B, Q * K)).reshape(B, Q, K, -1)
            corr = (f_t * f_s[:, :, None]).sum(-1) / math.sqrt(f_s.shape[-1])  # (B, Q, K)
            parts += [corr.to(q_c.dtype), f_t[:, :, K // 2].to(q_c.dtype), f_s.to(q_c.dtype)]
        return q_c + self.mlp(torch.cat(parts, dim=-1))
