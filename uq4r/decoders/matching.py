"""Global feature matching of each query's source point in its target view (a small-scale aid).

The paper's corr head regresses the target 2D position from q_c. Trained from scratch at CPU
scale that regression does not beat predicting no 2D motion at all (docs/small_scale.md): the
decoder has to discover matching and encode the matched position into q_c, and the budget
ends first. This stage matches explicitly, as correspondence networks do: a shared projection
of one pyramid level embeds the source feature at (uv, view s) and every pixel of view t; a
softmax over their scaled dot products gives a distribution over view t whose expectation
(soft-argmax) is the match u_m. The model adds an MLP of [matched feature, source feature,
displacement u_m - uv] to q_c, so the point and flow heads see the match, and a
``corr_from_match`` head returns u_m plus a small q_c residual. Off by default
(``model.matcher: null``).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from uq4r.decoders.position import token_centres
from uq4r.decoders.sampling import sample_views
from uq4r.registry import MATCHERS

__all__ = ["GlobalMatch", "OwnFeatures"]


class OwnFeatures(nn.Module):
    """images (B, T, 3, H, W) in [0, 1] -> (B, C, T, h, w): three 3x3 convs to stride 4, resized to (h, w)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        mid = max(8, channels // 2)
        self.net = nn.Sequential(
            nn.Conv2d(3, mid, 3, stride=2, padding=1),
            nn.GELU(),
            nn.Conv2d(mid, channels, 3, stride=2, padding=1),
            nn.GELU(),
            nn.Conv2d(channels, channels, 3, padding=1),
        )

    def forward(self, images: Tensor, size: tuple[int, int] | torch.Size) -> Tensor:
        """images (B, T, 3, H, W), level size (h, w) -> features (B, C, T, h, w)."""
        B, T = images.shape[:2]
        first = self.net[0]
        assert isinstance(first, nn.Conv2d)
        x = self.net(images.flatten(0, 1).to(first.weight.dtype) - 0.5)
        if tuple(x.shape[-2:]) != tuple(size):
            x = nn.functional.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False)
        return x.reshape(B, T, *x.shape[1:]).transpose(1, 2)


@MATCHERS.register("global_match", test_config={"dim": 16, "level_dims": (16, 16, 16, 16), "match_dim": 8})
class GlobalMatch(nn.Module):
    """(q_c, pyramid, uv, s, t) -> (q_c + match update (B, Q, D), {"uv": soft-argmax match (B, Q, 2), "logits", "cells"})."""

    def __init__(
        self,
        dim: int,
        level_dims: tuple[int, ...] | list[int],
        level: int = 1,
        match_dim: int = 32,
        init_scale: float = 10.0,
        mlp_ratio: float = 2.0,
        window: int | None = None,
        backbone_grad: float = 1.0,
        own_features: int = 0,
    ) -> None:
        super().__init__()
        level_dims = tuple(int(c) for c in level_dims)
        if not -len(level_dims) <= int(level) < len(level_dims):
            raise ValueError(f"level must name a pyramid level in [0, {len(level_dims)}), got {level}")
        if match_dim < 1 or init_scale <= 0:
            raise ValueError(f"match_dim must be >= 1 and init_scale > 0, got {match_dim}, {init_scale}")
        if window is not None and int(window) < 0:
            raise ValueError(f"window must be >= 0 level pixels or null (the whole view), got {window}")
        self.window = None if window is None else int(window)
        if not 0.0 <= float(backbone_grad) <= 1.0:
            raise ValueError(f"backbone_grad must lie in [0, 1], got {backbone_grad}")
        self.backbone_grad = float(backbone_grad)
        self.dim = dim
        self.level_dims = level_dims
        self.level = int(level)
        if int(own_features) < 0:
            raise ValueError(f"own_features must be >= 0 channels (0 = none), got {own_features}")
        self.own_features = int(own_features)
        # a small conv encoder of the images (stride 4) whose features only matching trains: matching
        # then need not reshape the backbone's features, which depth also needs (docs/small_scale.md)
        self.encoder = OwnFeatures(self.own_features) if self.own_features else None
        c = level_dims[self.level] + self.own_features
        self.key = nn.Sequential(nn.LayerNorm(c), nn.Linear(c, match_dim))  # shared by both views: a siamese embedding
        self.value = nn.Linear(c, match_dim)
        # logits = exp(log_scale) * cos-similarity: a learned temperature that starts peaked enough to
        # give the soft-argmax a gradient toward the right pixel, not towards the image centre
        self.log_scale = nn.Parameter(torch.tensor(math.log(init_scale)))
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(
            nn.LayerNorm(2 * match_dim + 2), nn.Linear(2 * match_dim + 2, hidden), nn.GELU(), nn.Linear(hidden, dim)
        )
        last = self.mlp[-1]
        assert isinstance(last, nn.Linear)  # the Sequential ends in a Linear
        nn.init.normal_(last.weight, std=1e-3)  # starts as the paper's decoder (q_c almost unchanged)
        nn.init.zeros_(last.bias)

    def example_inputs(self, batch_size: int = 1) -> tuple:
        """(q_c (B, 5, D), pyramid 4 x (B, C, 2, 6, 6), uv (B, 5, 2), s, t) for a 2-view clip."""
        pyr = [torch.randn(batch_size, c, 2, 6, 6) for c in self.level_dims]
        uv = torch.rand(batch_size, 5, 2) * 2 - 1
        s = torch.zeros(batch_size, 5, dtype=torch.long)
        return torch.randn(batch_size, 5, self.dim), pyr, uv, s, 1 - s

    def _level(self, pyramid: list[Tensor], images: Tensor | None = None) -> Tensor:
        """The matched features (B, C [+ own], T, H_l, W_l): the level, its backbone gradient scaled, [+ own features]."""
        vol = pyramid[self.level]
        if self.backbone_grad < 1.0:
            # the shared features get a scaled share of the matching gradient (the matcher's own layers the
            # whole of it): matching then competes less with depth for the backbone
            vol = vol * self.backbone_grad + vol.detach() * (1.0 - self.backbone_grad)
        if self.encoder is not None:
            if images is None:
                raise ValueError(
                    "global_match with own_features needs the images (B, T, 3, H, W): model.encode passes them"
                )
            vol = torch.cat([vol, self.encoder(images, vol.shape[-2:]).to(vol.dtype)], dim=1)
        return vol

    def embed_targets(self, pyramid: list[Tensor], images: Tensor | None = None) -> dict[str, Tensor]:
        """levels [, images] -> {"keys": unit keys, "values": (B, T, N, c)[, "volume"]} of every pixel: once per clip."""
        vol = self._level(pyramid, images)
        B, C, T, H, W = vol.shape
        grid = vol.permute(0, 2, 3, 4, 1).reshape(B, T, H * W, C)
        out = {"keys": nn.functional.normalize(self.key(grid), dim=-1), "values": self.value(grid)}
        if self.encoder is not None:
            out["volume"] = vol  # query tiles sample their source feature from it, not from a recomputed encoder
        return out

    def window_cells(self, uv: Tensor, H: int, W: int) -> tuple[Tensor, Tensor]:
        """uv (B, Q, 2) -> flat indices (B, Q, (2w+1)^2) of the window around uv's cell (clamped), on-level mask."""
        assert self.window is not None, "window_cells is the windowed search"
        w = self.window
        col = ((uv[..., 0].detach() + 1) * 0.5 * W).floor().clamp(0, W - 1).long()
        row = ((uv[..., 1].detach() + 1) * 0.5 * H).floor().clamp(0, H - 1).long()
        d = torch.arange(-w, w + 1, device=uv.device)
        cols = (col[..., None, None] + d[None, :]).expand(*col.shape, 2 * w + 1, 2 * w + 1)
        rows = (row[..., None, None] + d[:, None]).expand(*row.shape, 2 * w + 1, 2 * w + 1)
        inside = ((cols >= 0) & (cols < W) & (rows >= 0) & (rows < H)).flatten(-2)
        cells = (rows.clamp(0, H - 1) * W + cols.clamp(0, W - 1)).flatten(-2)
        return cells, inside

    def forward(
        self,
        q_c: Tensor,
        pyramid: list[Tensor],
        uv: Tensor,
        s: Tensor,
        t: Tensor,
        targets: dict[str, Tensor] | None = None,
        images: Tensor | None = None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """q_c (B, Q, D), levels (B, C_l, T, H_l, W_l), uv (B, Q, 2), s/t (B, Q) -> (q_c' (B, Q, D), match).

        match: {"uv": soft-argmax u_m (B, Q, 2), "logits": matching logits (B, Q, K) over the K searched
        cells of view t (all H_l * W_l, or the (2w+1)^2 window; -inf off the level), "cells": their flat
        level index row * W_l + col (B, Q, K), -1 off the level, "size": (H_l, W_l)}. ``targets`` is ``embed_targets(pyramid)`` (the model computes
        it in ``encode``, so query tiles do not project every target pixel again); None computes it here
        (from ``images`` too when the matcher has its own features).
        """
        targets = self.embed_targets(pyramid, images) if targets is None else targets
        vol = targets["volume"] if "volume" in targets else self._level(pyramid)
        B, C, T, H, W = vol.shape
        Q = uv.shape[1]
        f_s = sample_views(vol, uv, s)  # (B, Q, C)
        k_t, v_t = targets["keys"], targets["values"]  # (B, T, N, c)
        k_s = nn.functional.normalize(self.key(f_s), dim=-1)  # (B, Q, c)
        centres = token_centres(H, W, device=vol.device)  # (N, 2)
        if self.window is None:
            # all views at once, then the query's own view: one batched GEMM instead of a (Q, N, c) copy
            logits = torch.einsum("bqc,btnc->bqtn", k_s, k_t)
            logits = logits.gather(2, t[:, :, None, None].expand(B, Q, 1, H * W)).squeeze(2)  # (B, Q, N)
            cells = torch.arange(H * W, device=vol.device).expand(B, Q, H * W)
            inside = None
        else:
            cells, inside = self.window_cells(uv, H, W)  # (B, Q, K)
            # gather only the (2w+1)^2 window keys of view t: the work no longer grows with the level's size
            flat = (t[:, :, None] * (H * W) + cells).reshape(B, -1, 1)

            def in_window(x: Tensor) -> Tensor:  # (B, T, N, c) -> the window's rows of view t (B, Q, K, c)
                c = x.shape[-1]
                return x.reshape(B, T * H * W, c).gather(1, flat.expand(-1, -1, c)).reshape(B, Q, -1, c)

            k_t, v_t = in_window(k_t), in_window(v_t)
            logits = torch.einsum("bqc,bqkc->bqk", k_s, k_t)
        logits = logits * self.log_scale.exp()
        if inside is not None:
            logits = logits.masked_fill(~inside, float("-inf"))
        p = logits.float().softmax(-1)
        u_m = (p[..., None] * centres[cells]).sum(-2)  # (B, Q, 2)
        if self.window is None:
            matched = torch.einsum("bqn,btnc->bqtc", p.to(v_t.dtype), v_t)
            matched = matched.gather(2, t[:, :, None, None].expand(B, Q, 1, matched.shape[-1])).squeeze(2)
        else:
            matched = torch.einsum("bqk,bqkc->bqc", p.to(v_t.dtype), v_t)
        disp = (u_m - uv) * u_m.new_tensor([W / 2.0, H / 2.0])  # level pixels
        update = self.mlp(torch.cat([matched, self.value(f_s), disp.to(matched.dtype)], dim=-1))
        if inside is not None:
            cells = cells.masked_fill(~inside, -1)
        size = torch.tensor([H, W], device=vol.device)
        match = {"uv": u_m.to(uv.dtype), "logits": logits, "cells": cells, "size": size}
        return q_c + update.to(q_c.dtype), match
