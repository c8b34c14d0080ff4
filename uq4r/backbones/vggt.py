"""VGGT-style aggregator backbone (the VGGT family, self-contained in this file).

Architecture (architecture-compatible with facebookresearch/vggt's ``Aggregator`` so that
its published checkpoints load after ``checkpoint_filter_fn``):

* patch embedding: a strided conv (``patch_embed="conv"``) or a DINOv2 ViT with 4
  registers (``"dinov2_vitl14_reg"`` etc.) whose final-norm patch tokens are used;
* per frame the tokens are ``[camera, registers..., patches]``; frame 0 takes the first of
  two learned camera/register tokens, every other frame the second;
* ``depth`` pairs of blocks alternate frame attention (within a view) and global
  attention (over all views of a clip), both with qk-norm, 2D RoPE (patches at
  ``(row+1, col+1)``, special tokens at ``(0, 0)``, first half of each head rotated by y,
  second half by x, rotate-half convention) and LayerScale;
* intermediate output ``i`` = ``concat(frame block i output, global block i output)``
  (``2C`` channels), one per depth step.

The registered backbone returns, per the ``Backbone`` contract, the patch tokens of the
configurable depth steps ``out_layers`` (any number, VGGT-1B: 4, 11, 17, 23 -> 2048-D) and
the camera token (token 0) of the last depth step, which is what VGGT's camera head reads.
Blocks, attention and RoPE come from ``uq4r.layers``.

Key layout: our aggregator's state dict equals VGGT's ``aggregator.*`` keys with the prefix
removed; our ``CameraHead`` (``uq4r.heads.camera``) equals ``camera_head.*`` with the prefix
removed. Point/depth/track heads of a VGGT checkpoint are dropped by the filters.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping, Sequence
from typing import Any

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
from uq4r.backbones.pretrained import PretrainedCfg, register_pretrained
from uq4r.io.weights import load_pretrained, strip_prefix
from uq4r.layers.attention import Attention
from uq4r.layers.block import Block, maybe_checkpoint
from uq4r.layers.pos_embed import resample_abs_pos_embed
from uq4r.layers.rope import RopeTables, RotaryEmbedding2D, grid_positions
from uq4r.registry import BACKBONES

__all__ = [
    "RotaryEmbedding2D",
    "Attention",
    "Block",
    "ConvPatchEmbed",
    "DinoV2Embed",
    "VGGTAggregator",
    "VGGT_CFGS",
    "VGGT_CAMERA_HEAD_CFGS",
    "checkpoint_filter_fn",
    "vggt",
    "vggt_1b",
    "vggt_tiny",
]

# DINOv2-with-registers embedding ViTs VGGT can use: name -> (width, depth, heads).
_DINOV2_SIZES: dict[str, tuple[int, int, int]] = {
    "dinov2_vits14_reg": (384, 12, 6),
    "dinov2_vitb14_reg": (768, 12, 12),
    "dinov2_vitl14_reg": (1024, 24, 16),
}


# ----------------------------------------------------------------------------- layers
class ConvPatchEmbed(nn.Module):
    """Non-overlapping conv patch embedding: (N, 3, H, W) -> (N, h*w, C), row-major."""

    def __init__(self, patch_size: int, embed_dim: int, in_chans: int = 3) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        """x (N, 3, H, W) -> (N, h*w, C)."""
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoV2Embed(nn.Module):
    """DINOv2 ViT with registers used as VGGT's patch embedding (returns final-norm patch tokens).

    Learned absolute positions (``img_size // patch_size`` squared grid) are resized
    bicubically with antialias and no offset, as VGGT configures DINOv2.
    """

    def __init__(
        self,
        img_size: int,
        patch_size: int,
        embed_dim: int,
        depth: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        num_register_tokens: int = 4,
        init_values: float = 1.0,
    ) -> None:
        super().__init__()
        self.patch_size = patch_size
        grid = img_size // patch_size
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, embed_dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_register_tokens, embed_dim))
        # Unused at inference but part of the published state dict.
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim), requires_grad=False)
        self.patch_embed = ConvPatchEmbed(patch_size, embed_dim)
        self.blocks = nn.ModuleList(
            Block(embed_dim, num_heads, mlp_ratio, init_values=init_values, norm_eps=1e-6) for _ in range(depth)
        )
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        self.num_register_tokens = num_register_tokens
        if not self.pos_embed.is_meta:
            nn.init.trunc_normal_(self.pos_embed, std=0.02)
            nn.init.normal_(self.cls_token, std=1e-6)
            nn.init.normal_(self.register_tokens, std=1e-6)

    def _pos_embed(self, h: int, w: int) -> Tensor:
        """Position embedding (1, 1 + h*w, C) for an h x w patch grid (cls entry first)."""
        return resample_abs_pos_embed(self.pos_embed, h, w, offset=0.0, antialias=True)

    def forward(self, x: Tensor, grad_checkpointing: bool = False) -> Tensor:
        """x (N, 3, H, W) normalized -> final-norm patch tokens (N, h*w, C)."""
        N, _, H, W = x.shape
        h, w = H // self.patch_size, W // self.patch_size
        t = self.patch_embed(x)
        t = torch.cat([self.cls_token.expand(N, -1, -1), t], dim=1)
        t = t + self._pos_embed(h, w)
        t = torch.cat([t[:, :1], self.register_tokens.expand(N, -1, -1), t[:, 1:]], dim=1)
        for blk in self.blocks:
            t = maybe_checkpoint(blk, t, enabled=grad_checkpointing)
        return self.norm(t)[:, 1 + self.num_register_tokens :]


# ------------------------------------------------------------------------- aggregator
class VGGTAggregator(Backbone):
    """VGGT aggregator: alternating frame/global attention over [camera, registers, patches] tokens.

    ``forward`` follows the ``Backbone`` contract; ``forward_reference`` returns VGGT's own
    output (list of ``depth`` tensors (B, T, P, 2C) and ``patch_start_idx``).
    ``out_layers`` index those ``depth`` outputs (default: VGGT's (4, 11, 17, 23) for
    depth 24, otherwise the last step of each quarter of the depth).
    """

    _mean: Tensor  # buffer
    _std: Tensor  # buffer

    def __init__(
        self,
        img_size: int = 518,
        patch_size: int = 14,
        embed_dim: int = 1024,
        depth: int = 24,
        num_heads: int = 16,
        mlp_ratio: float = 4.0,
        num_register_tokens: int = 4,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        ffn_bias: bool = True,
        patch_embed: str = "dinov2_vitl14_reg",
        aa_order: Sequence[str] = ("frame", "global"),
        aa_block_size: int = 1,
        qk_norm: bool = True,
        rope_freq: float = 100.0,
        init_values: float | None = 0.01,
        out_layers: Sequence[int] | None = None,
        drop_path_rate: float = 0.0,
        patch_embed_depth: int | None = None,
        patch_embed_heads: int | None = None,
    ) -> None:
        super().__init__()
        if sorted(aa_order) != ["frame", "global"]:
            raise ValueError(f"aa_order must order 'frame' and 'global' once each, got {list(aa_order)}")
        if depth < 1 or depth % aa_block_size:
            raise ValueError(f"depth {depth} must be a positive multiple of aa_block_size {aa_block_size}")
        if out_layers is None:
            out_layers = (4, 11, 17, 23) if depth == 24 else tuple(max(0, (i + 1) * depth // 4 - 1) for i in range(4))
        # Repeats stay allowed: configs written before any-length lists repeat steps of shallow models.
        out_layers = check_out_layers(out_layers, depth, unique=False)
        self.patch_size = patch_size
        self.embed_dim = embed_dim
        self.depth = depth
        self.aa_order = tuple(aa_order)
        self.aa_block_size = aa_block_size
        self.out_layers = out_layers
        self.layer_dims = (2 * embed_dim,) * len(out_layers)
        self.camera_dim = 2 * embed_dim
        self.patch_start_idx = 1 + num_register_tokens
        self.grad_checkpointing = False

        if patch_embed == "conv":
            self.patch_embed: nn.Module = ConvPatchEmbed(patch_size, embed_dim)
        elif patch_embed in _DINOV2_SIZES:
            width, pe_depth, pe_heads = _DINOV2_SIZES[patch_embed]
            if width != embed_dim and (patch_embed_depth is None or patch_embed_heads is None):
                raise ValueError(
                    f"patch_embed '{patch_embed}' has width {width} but embed_dim is {embed_dim}; "
                    "give patch_embed_depth and patch_embed_heads for a resized DINOv2 embedding"
                )
            self.patch_embed = DinoV2Embed(
                img_size,
                patch_size,
                embed_dim,
                patch_embed_depth or pe_depth,
                patch_embed_heads or pe_heads,
                mlp_ratio=4.0,
                num_register_tokens=num_register_tokens,
                init_values=1.0,
            )
        else:
            raise ValueError(f"unknown patch_embed '{patch_embed}'; use 'conv' or one of {sorted(_DINOV2_SIZES)}")
        self.rope = RotaryEmbedding2D(rope_freq) if rope_freq and rope_freq > 0 else None
        dpr = [float(x) for x in torch.linspace(0, drop_path_rate, depth)] if drop_path_rate > 0 else [0.0] * depth

        def make(i: int) -> Block:
            return Block(
                embed_dim, num_heads, mlp_ratio, qkv_bias, proj_bias, ffn_bias, init_values, qk_norm, drop_path=dpr[i]
            )

        self.frame_blocks = nn.ModuleList(make(i) for i in range(depth))
        self.global_blocks = nn.ModuleList(make(i) for i in range(depth))
        self.camera_token = nn.Parameter(torch.zeros(1, 2, 1, embed_dim))
        self.register_token = nn.Parameter(torch.zeros(1, 2, num_register_tokens, embed_dim))
        if not self.camera_token.is_meta:
            nn.init.normal_(self.camera_token, std=1e-6)
            nn.init.normal_(self.register_token, std=1e-6)
        self.register_buffer("_mean", torch.tensor(IMAGENET_MEAN).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("_std", torch.tensor(IMAGENET_STD).view(1, 1, 3, 1, 1), persistent=False)

    # -- helpers ---------------------------------------------------------------------
    def set_grad_checkpointing(self, enable: bool = True) -> None:
        """Recompute block activations in backward to save memory (same results)."""
        self.grad_checkpointing = enable

    def example_inputs(self, batch_size: int = 1) -> tuple[Tensor]:
        """A small valid clip: (batch_size, 2, 3, 2p, 3p) in [0, 1]."""
        p = self.patch_size
        dev = self._mean.device
        return (torch.rand(batch_size, 2, 3, 2 * p, 3 * p, device=dev),)

    @staticmethod
    def checkpoint_filter_fn(sd: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """VGGT checkpoint -> our keys (see module-level ``checkpoint_filter_fn``)."""
        return checkpoint_filter_fn(sd)

    def _special_tokens(self, B: int, S: int) -> Tensor:
        """(B*S, 1 + R, C): frame 0 gets the first camera/register pair, the others the second."""
        special = torch.cat([self.camera_token, self.register_token], dim=2)[0]  # (2, 1+R, C)
        return per_view_tokens(special, S).expand(B, -1, -1, -1).reshape(B * S, special.shape[1], -1)

    def _rope_tables(self, h: int, w: int, device: torch.device, dtype: torch.dtype) -> RopeTables | None:
        if self.rope is None:
            return None
        pos = grid_positions(h, w, self.patch_start_idx, device)
        first = self.frame_blocks[0]
        assert isinstance(first, Block)  # the aggregator's blocks are all Blocks
        return self.rope.tables(pos, self.embed_dim // first.attn.num_heads, dtype)

    def _run_block(self, blk: nn.Module, x: Tensor, rope: RopeTables | None) -> Tensor:
        return maybe_checkpoint(blk, x, rope, enabled=self.grad_checkpointing)

    def _aggregate(self, images: Tensor, keep: set[int] | None) -> dict[int, Tensor]:
        """Run the aggregator; returns {depth step: (B, T, P, 2C)} for the steps in ``keep`` (None: all)."""
        B, S, _, H, W = images.shape
        h, w = H // self.patch_size, W // self.patch_size
        x = ((images - self._mean) / self._std).reshape(B * S, 3, H, W)
        if isinstance(self.patch_embed, DinoV2Embed):
            patches = self.patch_embed(x, grad_checkpointing=self.grad_checkpointing and torch.is_grad_enabled())
        else:
            patches = self.patch_embed(x)
        tokens = torch.cat([self._special_tokens(B, S).to(patches.dtype), patches], dim=1)  # (B*S, P, C)
        P, C = tokens.shape[1], tokens.shape[2]
        rope_f = self._rope_tables(h, w, tokens.device, tokens.dtype)
        # Global attention sees the S frames of a clip as one sequence with repeated positions.
        rope_g = None if rope_f is None else (rope_f[0].repeat(S, 1), rope_f[1].repeat(S, 1))
        out: dict[int, Tensor] = {}
        f_idx = g_idx = 0
        for _ in range(self.depth // self.aa_block_size):
            inter: dict[str, list[Tensor]] = {}
            for kind in self.aa_order:
                inter[kind] = []
                for _ in range(self.aa_block_size):
                    if kind == "frame":
                        tokens = self._run_block(self.frame_blocks[f_idx], tokens.reshape(B * S, P, C), rope_f)
                        f_idx += 1
                    else:
                        tokens = self._run_block(self.global_blocks[g_idx], tokens.reshape(B, S * P, C), rope_g)
                        g_idx += 1
                    inter[kind].append(tokens.reshape(B, S, P, C))
            for i in range(self.aa_block_size):
                step = f_idx - self.aa_block_size + i
                if keep is None or step in keep:
                    out[step] = torch.cat([inter["frame"][i], inter["global"][i]], dim=-1)
        return out

    # -- public API ------------------------------------------------------------------
    def forward_reference(self, images: Tensor) -> tuple[list[Tensor], int]:
        """images (B, T, 3, H, W) in [0, 1] -> (``depth`` x (B, T, P, 2C) tokens, patch_start_idx)."""
        check_images(images, self.patch_size)
        out = self._aggregate(images, None)
        return [out[i] for i in range(self.depth)], self.patch_start_idx

    def forward(self, images: Tensor) -> BackboneOutput:
        """images (B, T, 3, H, W) in [0, 1] -> layers len(out_layers) x (B, T, h, w, 2C), camera (B, T, 2C)."""
        check_images(images, self.patch_size)
        B, T, _, H, W = images.shape
        h, w = H // self.patch_size, W // self.patch_size
        out = self._aggregate(images, set(self.out_layers) | {self.depth - 1})
        layers = [out[i][:, :, self.patch_start_idx :].reshape(B, T, h, w, -1) for i in self.out_layers]
        return BackboneOutput(layers=layers, camera=out[self.depth - 1][:, :, 0])


# ------------------------------------------------------------------ checkpoints/configs
def checkpoint_filter_fn(sd: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """VGGT state dict -> aggregator keys: strips ``aggregator.``, drops heads; our own layout passes."""
    if any(k.startswith("aggregator.") for k in sd):
        return strip_prefix(sd, "aggregator.")
    return dict(sd)


VGGT_CFGS: dict[str, dict[str, Any]] = {
    # VGGT-1B: DINOv2 ViT-L/14 (4 registers) embedding, 24 frame + 24 global blocks.
    "vggt_1b": dict(
        img_size=518,
        patch_size=14,
        embed_dim=1024,
        depth=24,
        num_heads=16,
        mlp_ratio=4.0,
        num_register_tokens=4,
        patch_embed="dinov2_vitl14_reg",
        qk_norm=True,
        rope_freq=100,
        init_values=0.01,
        out_layers=(4, 11, 17, 23),
    ),
    # Smallest CPU config (same family as the shipped parity fixture).
    "vggt_tiny": dict(
        img_size=70,
        patch_size=14,
        embed_dim=32,
        depth=4,
        num_heads=2,
        mlp_ratio=4.0,
        num_register_tokens=4,
        patch_embed="conv",
        qk_norm=True,
        rope_freq=100,
        init_values=0.01,
        out_layers=(0, 1, 2, 3),
    ),
}

# Camera head kwargs (uq4r.heads.camera.CameraHead) that pair with each aggregator config.
VGGT_CAMERA_HEAD_CFGS: dict[str, dict[str, Any]] = {
    "vggt_1b": dict(name="camera", dim_in=2048, trunk_depth=4, num_heads=16, mlp_ratio=4.0, init_values=0.01),
    "vggt_tiny": dict(name="camera", dim_in=64, trunk_depth=1, num_heads=2, mlp_ratio=4.0, init_values=0.01),
}

register_pretrained(
    PretrainedCfg(
        name="vggt_1b",
        family="vggt",
        architecture="vggt_1b",
        licence="VGGT License (custom Meta licence, non-commercial research use)",
        source="https://huggingface.co/facebook/VGGT-1B (model.pt; keys aggregator.*, camera_head.*, ...)",
        input_size=(3, 518, 518),
        notes="Load with uq4r.io.weights.load_pretrained(aggregator, path); the camera head with "
        "CameraHead.checkpoint_filter_fn. Point/depth/track heads are dropped.",
    )
)
register_pretrained(
    PretrainedCfg(
        name="vggt_1b_commercial",
        family="vggt",
        architecture="vggt_1b",
        licence="VGGT License (custom Meta licence; this checkpoint is released for commercial use under its terms)",
        source="https://huggingface.co/facebook/VGGT-1B-Commercial",
        input_size=(3, 518, 518),
        notes="Same architecture and key layout as vggt_1b.",
    )
)


def _build(cfg_name: str, overrides: Mapping[str, Any], pretrained: str | None, device: Any) -> VGGTAggregator:
    cfg = {**VGGT_CFGS[cfg_name], **overrides}
    with torch.device(device) if device is not None else contextlib.nullcontext():
        model = VGGTAggregator(**cfg)
    if pretrained is not None:
        load_pretrained(model, pretrained)
    return model


@BACKBONES.register("vggt", test_config=dict(VGGT_CFGS["vggt_tiny"], img_size=28, depth=2, out_layers=(0, 0, 1, 1)))
def vggt(pretrained: str | None = None, device: Any = None, **kwargs: Any) -> VGGTAggregator:
    """VGGT-style aggregator from explicit kwargs (VGGT-1B defaults); ``pretrained``: local checkpoint path."""
    return _build("vggt_1b", kwargs, pretrained, device)


@BACKBONES.register(
    "vggt_1b",
    test_config=dict(
        embed_dim=32,
        depth=2,
        num_heads=2,
        img_size=28,
        out_layers=(0, 0, 1, 1),
        patch_embed_depth=1,
        patch_embed_heads=2,
    ),
)
def vggt_1b(pretrained: str | None = None, device: Any = None, **overrides: Any) -> VGGTAggregator:
    """VGGT-1B aggregator (DINOv2 ViT-L/14 embedding, 2x24 blocks, outputs 4/11/17/23 at 2048-D).

    ``device="meta"`` builds it without memory (shape/parameter checks); ``overrides``
    change any architecture argument (the conformance tests shrink it that way).
    """
    return _build("vggt_1b", overrides, pretrained, device)


@BACKBONES.register("vggt_tiny", test_config=dict(img_size=28, depth=2, out_layers=(0, 0, 1, 1)))
def vggt_tiny(pretrained: str | None = None, device: Any = None, **overrides: Any) -> VGGTAggregator:
    """Tiny VGGT-style aggregator for CPU tests (width 32, depth 4, conv patch embedding)."""
    return _build("vggt_tiny", overrides, pretrained, device)
