"""A CPU-sized multi-view ViT with frame/global alternating attention and camera tokens.

Same contract as the large families (see ``base.py``) so every part of the toolkit runs on
a laptop. Tokens per view are ``[camera, patches]``; view 0 uses its own learned camera
token (it is the reference frame), the other views share a second one, as in VGGT.
Patches carry a fixed 2D sin-cos embedding so the backbone sees where each token is.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from uq4r.backbones.base import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    Backbone,
    BackboneOutput,
    check_images,
    check_out_layers,
    per_view_tokens,
)
from uq4r.layers.block import Block
from uq4r.registry import BACKBONES

__all__ = ["TinyViT", "sincos_2d", "with_camera_tokens", "alternating_block"]


def sincos_2d(h: int, w: int, dim: int, device=None, dtype=torch.float32) -> Tensor:
    """Fixed 2D sin-cos embedding of an h x w grid -> (h*w, dim); dim divisible by 4."""
    if dim % 4:
        raise ValueError(f"sincos_2d needs dim divisible by 4, got {dim}")
    q = dim // 4
    omega = 1.0 / (10000 ** (torch.arange(q, device=device, dtype=torch.float32) / q))
    ys, xs = torch.meshgrid(
        torch.arange(h, device=device, dtype=torch.float32),
        torch.arange(w, device=device, dtype=torch.float32),
        indexing="ij",
    )
    out = []
    for coord in (ys.reshape(-1), xs.reshape(-1)):
        ang = coord[:, None] * omega[None]
        out += [ang.sin(), ang.cos()]
    return torch.cat(out, dim=1).to(dtype)


def with_camera_tokens(camera_token: Tensor, x: Tensor, B: int, T: int) -> Tensor:
    """camera_token (2, C) [reference view, other views], patch tokens x (B*T, N, C) -> (B*T, 1+N, C)."""
    cam = per_view_tokens(camera_token, T)[None].expand(B, T, -1).reshape(B * T, 1, -1)
    return torch.cat([cam, x], dim=1)


def alternating_block(blk: nn.Module, x: Tensor, i: int, B: int, T: int) -> Tensor:
    """Block i on tokens (B*T, n, C): within each view for even i, over all views of the clip for odd i."""
    if i % 2 == 1:
        n = x.shape[1]
        return blk(x.reshape(B, T * n, -1)).reshape(B * T, n, -1)
    return blk(x)


@BACKBONES.register(
    "tiny_vit",
    test_config={"embed_dim": 32, "depth": 4, "num_heads": 2, "out_layers": (0, 1, 2, 3)},
)
class TinyViT(Backbone):
    """Tiny alternating-attention ViT: block i attends within a view (even i) or over all views (odd i)."""

    mean: Tensor  # buffer
    std: Tensor  # buffer

    def __init__(
        self,
        embed_dim: int = 64,
        depth: int = 8,
        num_heads: int = 4,
        mlp_ratio: float = 4.0,
        patch_size: int = 14,
        out_layers: tuple[int, ...] | list[int] = (1, 3, 5, 7),
        qk_norm: bool = True,
        init_values: float | None = 0.1,
        drop_path: float = 0.0,
    ) -> None:
        super().__init__()
        # Outputs are collected while the blocks run, so the list must follow block order.
        out_layers = check_out_layers(out_layers, depth, unique=True, increasing=True)
        self.patch_size = patch_size
        self.embed_dim = embed_dim
        self.out_layers = out_layers
        self.layer_dims = (embed_dim,) * len(out_layers)
        self.camera_dim = embed_dim
        self.patch_embed = nn.Conv2d(3, embed_dim, kernel_size=patch_size, stride=patch_size)
        # [reference view, other views] camera tokens
        self.camera_token = nn.Parameter(torch.randn(2, embed_dim) * 0.02)
        self.blocks = nn.ModuleList(
            # eps 1e-6 everywhere: the timm Block this replaced (checkpoints keep its keys and numbers).
            Block(
                embed_dim,
                num_heads,
                mlp_ratio=mlp_ratio,
                qkv_bias=True,
                qk_norm=qk_norm,
                init_values=init_values,
                norm_eps=1e-6,
                drop_path=drop_path,
            )
            for _ in range(depth)
        )
        self.norm = nn.LayerNorm(embed_dim)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: Tensor) -> BackboneOutput:
        """images (B, T, 3, H, W) in [0, 1] -> len(out_layers) x (B, T, h, w, C) patch tokens + camera (B, T, C)."""
        check_images(images, self.patch_size)
        B, T, _, H, W = images.shape
        h, w = H // self.patch_size, W // self.patch_size
        x = (images.reshape(B * T, 3, H, W) - self.mean) / self.std
        x = self.patch_embed(x).flatten(2).transpose(1, 2)  # (B*T, h*w, C)
        x = x + sincos_2d(h, w, self.embed_dim, x.device, x.dtype)[None]
        x = with_camera_tokens(self.camera_token, x, B, T)  # (B*T, 1+N, C)
        layers, camera = [], None
        for i, blk in enumerate(self.blocks):
            x = alternating_block(blk, x, i, B, T)
            if i in self.out_layers:
                y = self.norm(x)
                layers.append(y[:, 1:].reshape(B, T, h, w, -1))
                camera = y[:, 0].reshape(B, T, -1)
        assert camera is not None  # out_layers is non-empty (check_out_layers)
        return BackboneOutput(layers=layers, camera=camera)
