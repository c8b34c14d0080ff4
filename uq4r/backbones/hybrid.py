"""A CPU-sized hybrid backbone: a convolutional stem, a multi-view ViT on stride-8 tokens, a top-down path.

Why it exists: a from-scratch ViT with 14 px patches learns a position prior instead of
depth at the scale a CPU trains, and cannot see 1-4 px motion (see docs/small_scale.md).
The convolutional stem gives the fine levels the locality bias of a U-Net; the ViT
(frame/global alternation and camera tokens as in ``tiny_vit``) reasons across views on
stride-8 tokens; a top-down path (FPN) carries the ViT's context back to the stride-4 and
stride-2 levels, so every pyramid level holds both detail and context.

Unlike the ViT families, the returned ``layers`` have different resolutions, finest
first: ``[stride 2, stride 4, stride 8 (mid ViT block), stride 8 (last ViT block)]``, so
the model's pyramid uses factors ``(1, 1, 1, 1)`` (per-level projections only; sampling
works in normalized coordinates at any resolution). Sizes round up (``ceil(H / s)``), so
any H, W that are multiples of ``patch_size`` (14, the data pipeline's unit) work.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from uq4r.backbones.base import IMAGENET_MEAN, IMAGENET_STD, Backbone, BackboneOutput, check_images
from uq4r.backbones.tiny_vit import alternating_block, sincos_2d, with_camera_tokens
from uq4r.layers.block import Block
from uq4r.registry import BACKBONES

__all__ = ["HybridViT", "ConvBlock"]


class ConvBlock(nn.Module):
    """conv3x3 (stride s) -> GroupNorm -> GELU -> conv3x3 -> GroupNorm -> GELU: (N, C_in, H, W) -> (N, C_out, H/s, W/s)."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1, groups: int = 8) -> None:
        super().__init__()
        g = groups if c_out % groups == 0 else 1
        self.body = nn.Sequential(
            nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False),
            nn.GroupNorm(g, c_out),
            nn.GELU(),
            nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False),
            nn.GroupNorm(g, c_out),
            nn.GELU(),
        )

    def forward(self, x: Tensor) -> Tensor:
        """x (N, C_in, H, W) -> (N, C_out, ceil(H/s), ceil(W/s))."""
        return self.body(x)


@BACKBONES.register(
    "hybrid_vit",
    test_config={"stem_dims": (8, 8, 16), "embed_dim": 16, "depth": 2, "num_heads": 2, "out_dim": 16},
)
class HybridViT(Backbone):
    """Conv stem (strides 2/4/8) + alternating frame/global ViT on stride-8 tokens + top-down path to strides 4 and 2."""

    mean: Tensor  # buffer
    std: Tensor  # buffer

    def __init__(
        self,
        stem_dims: tuple[int, int, int] | list[int] = (32, 48, 64),
        embed_dim: int = 64,
        depth: int = 6,
        num_heads: int = 4,
        mlp_ratio: float = 4.0,
        out_dim: int = 64,
        mid_layer: int | None = None,
        patch_size: int = 14,
        qk_norm: bool = True,
        init_values: float | None = 0.1,
        channels_last: bool = True,
    ) -> None:
        super().__init__()
        if len(stem_dims) != 3:
            raise ValueError(f"stem_dims must give 3 widths (strides 2, 4, 8), got {list(stem_dims)}")
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        c2, c4, c8 = (int(c) for c in stem_dims)
        self.mid_layer = depth // 2 - 1 if mid_layer is None else int(mid_layer)
        if not 0 <= self.mid_layer < depth:
            raise ValueError(f"mid_layer must lie in [0, {depth}), got {mid_layer}")
        self.patch_size = int(patch_size)
        self.channels_last = bool(channels_last)
        self.embed_dim = embed_dim
        self.layer_dims = (out_dim,) * 4
        self.camera_dim = embed_dim
        self.stem2 = ConvBlock(3, c2, stride=2)
        self.stem4 = ConvBlock(c2, c4, stride=2)
        self.stem8 = ConvBlock(c4, c8, stride=2)
        self.to_tokens = nn.Linear(c8, embed_dim)
        self.camera_token = nn.Parameter(torch.randn(2, embed_dim) * 0.02)  # [reference view, other views]
        self.blocks = nn.ModuleList(
            # eps 1e-6: the timm Block this replaced (checkpoints keep its keys and numbers).
            Block(
                embed_dim, num_heads, mlp_ratio, qkv_bias=True, qk_norm=qk_norm, init_values=init_values, norm_eps=1e-6
            )
            for _ in range(depth)
        )
        self.norm = nn.LayerNorm(embed_dim)
        # top-down path: lateral 1x1 convs + a 3x3 smoothing conv per merged level
        self.lat8 = nn.Conv2d(embed_dim, out_dim, 1)
        self.mid8 = nn.Conv2d(embed_dim, out_dim, 1)
        self.lat4 = nn.Conv2d(c4, out_dim, 1)
        self.lat2 = nn.Conv2d(c2, out_dim, 1)
        self.smooth4 = nn.Sequential(nn.Conv2d(out_dim, out_dim, 3, 1, 1), nn.GELU())
        self.smooth2 = nn.Sequential(nn.Conv2d(out_dim, out_dim, 3, 1, 1), nn.GELU())
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: Tensor) -> BackboneOutput:
        """images (B, T, 3, H, W) in [0, 1] -> layers [s2, s4, s8 mid, s8 last] (B, T, h_l, w_l, out_dim) + camera (B, T, C)."""
        check_images(images, self.patch_size)
        B, T, _, H, W = images.shape
        x = (images.reshape(B * T, 3, H, W) - self.mean) / self.std
        if self.channels_last:
            # oneDNN's convolutions and their backward are faster on NHWC than on NCHW at these
            # widths; the layout follows the input through every conv (docs/small_scale.md, "Steps per minute")
            x = x.contiguous(memory_format=torch.channels_last)
        f2 = self.stem2(x)
        f4 = self.stem4(f2)
        f8 = self.stem8(f4)
        h, w = f8.shape[-2:]
        tok = self.to_tokens(f8.flatten(2).transpose(1, 2))  # (B*T, h*w, C)
        tok = tok + sincos_2d(h, w, self.embed_dim, tok.device, tok.dtype)[None]
        z = with_camera_tokens(self.camera_token, tok, B, T)
        mid = None
        for i, blk in enumerate(self.blocks):
            z = alternating_block(blk, z, i, B, T)
            if i == self.mid_layer:
                mid = self.norm(z)
        assert mid is not None  # mid_layer lies in [0, depth) (checked in __init__)
        z = self.norm(z)
        camera = z[:, 0].reshape(B, T, -1)

        def grid(t: Tensor) -> Tensor:  # (B*T, 1+h*w, C) -> (B*T, C, h, w)
            return t[:, 1:].transpose(1, 2).reshape(B * T, -1, h, w)

        p8 = self.lat8(grid(z))
        p8_mid = self.mid8(grid(mid))
        p4 = self.smooth4(self.lat4(f4) + F.interpolate(p8, size=f4.shape[-2:], mode="bilinear", align_corners=False))
        p2 = self.smooth2(self.lat2(f2) + F.interpolate(p4, size=f2.shape[-2:], mode="bilinear", align_corners=False))
        layers = [p.permute(0, 2, 3, 1).reshape(B, T, p.shape[-2], p.shape[-1], -1) for p in (p2, p4, p8_mid, p8)]
        return BackboneOutput(layers=layers, camera=camera)
