"""DA3-style multi-view ViT backbone (Depth Anything 3's DINOv2 encoder), timm-style family file.

Architecture (checked tensor for tensor against ByteDance-Seed/Depth-Anything-3 @ 2c21ea8 =
PyPI ``depth-anything-3`` 0.1.1, see ``tests/backbones/test_backbones_da3.py``):

* 14 px conv patch embedding, a cls token and a learned absolute position embedding on a
  square grid (``img_size // patch_size``), resampled to the input grid bicubically with
  DINOv2's 0.1 offset (scale factor ``(h + 0.1) / M``) and no antialias;
* pre-norm blocks (LayerNorm eps 1e-6, LayerScale, MLP-GELU or fused SwiGLU FFN), from
  ``uq4r.layers`` like the attention and the RoPE (``DA3Block`` etc. are aliases kept for
  old imports);
* blocks ``i < alt_start`` attend within each view; from ``alt_start`` on, odd blocks attend
  jointly over all views of a clip and even blocks within a view;
* at block ``alt_start`` token 0 (cls) is replaced by a learned camera token: index 0 for
  the reference view, index 1 for all others;
* from ``qknorm_start`` / ``rope_start`` on, attention uses per-head LayerNorm on q and k
  (eps 1e-5) and 2D RoPE (rotate-half, first half of each head by row, second by column).
  Per-view blocks place patches at (row + 1, col + 1); joint blocks put every patch at
  (1, 1), i.e. no spatial position across views; token 0 always sits at (0, 0);
* ``out_layers``: any non-empty increasing list of block indices (as DINOv2's
  ``get_intermediate_layers``); output layer ``i`` = concat(latest per-view block output (no norm), block ``i`` output
  through the final LayerNorm (eps 1e-5)); token 0 is dropped from the features and kept,
  un-normed, as that layer's camera token.

Reference view: the paper (UniQuery4R) fixes view 0, so ``ref_view_strategy="first"`` is the
default. DA3's automatic selection (``"saddle_balanced"``, also ``"middle"``,
``"saddle_sim_range"``) is an option: the views are reordered so the chosen one comes first
before block ``alt_start - 1`` (chosen from the cls tokens entering that block), and every
output is put back in the caller's view order. As in DA3, selection only runs for clips of
at least 3 views (``ref_select_min_views``) and ``alt_start >= 1``. ``ref_view`` in the
outputs is the chosen index in the caller's order (0 when nothing was reordered).

Checkpoints: DA3 releases prefix keys with ``model.``; the encoder sits under
``model.backbone.pretrained.``. ``checkpoint_filter_fn`` maps that layout (and DA3's legacy
``module.`` / ``.net.`` / ``camera_token_extra`` spellings) to ours; everything else in the
file (heads, camera encoder/decoder) is dropped. Nothing is downloaded.
"""

from __future__ import annotations

import difflib
import inspect
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from timm.layers import PatchEmbed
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
from uq4r.io.weights import load_pretrained
from uq4r.layers.attention import Attention as DA3Attention
from uq4r.layers.block import Block as DA3Block
from uq4r.layers.block import maybe_checkpoint
from uq4r.layers.ffn import SwiGLUFused as DA3SwiGLU
from uq4r.layers.pos_embed import resample_abs_pos_embed
from uq4r.layers.rope import RopeTables, apply_rope_2d, grid_positions, rope_2d_tables
from uq4r.registry import BACKBONES

__all__ = [
    "DA3Tokens",
    "DA3SwiGLU",
    "DA3Attention",
    "DA3Block",
    "DA3ViT",
    "DA3_CONFIGS",
    "REF_VIEW_STRATEGIES",
    "select_reference_view",
    "reference_view_order",
    "rope_2d_tables",
    "apply_rope_2d",
    "checkpoint_filter_fn",
    "da3_vit",
    "da3_giant",
    "da3_large",
    "da3_base",
    "da3_small",
    "da3_tiny",
]

REF_VIEW_STRATEGIES = ("first", "middle", "saddle_balanced", "saddle_sim_range")


# ----------------------------------------------------------------------------- outputs
@dataclass
class DA3Tokens:
    """Raw encoder outputs: ``feats`` / ``cameras`` one per out layer, (B, T, N, C_out) / (B, T, C_out); ``ref_view`` (B,)."""

    feats: list[Tensor]
    cameras: list[Tensor]
    ref_view: Tensor


# ----------------------------------------------------------------------------- reference view
def select_reference_view(tokens: Tensor, strategy: str = "saddle_balanced") -> Tensor:
    """Reference view index (B,) chosen from the cls tokens ``tokens[:, :, 0]`` of (B, T, N, C).

    ``first`` -> 0, ``middle`` -> T // 2; ``saddle_balanced`` picks the view whose mean
    cosine similarity to the others, cls-token norm and normalized-token variance (each
    min-max scaled over the views) are jointly closest to the middle of their ranges;
    ``saddle_sim_range`` the view with the widest spread of similarities (DA3's rules).
    """
    if tokens.ndim != 4:
        raise ValueError(f"tokens must be (B, T, N, C), got {tuple(tokens.shape)}")
    if strategy not in REF_VIEW_STRATEGIES:
        raise ValueError(f"unknown ref_view_strategy {strategy!r}; choose one of {REF_VIEW_STRATEGIES}")
    B, T = tokens.shape[:2]
    if T <= 1 or strategy == "first":
        return torch.zeros(B, dtype=torch.long, device=tokens.device)
    if strategy == "middle":
        return torch.full((B,), T // 2, dtype=torch.long, device=tokens.device)
    cls = tokens[:, :, 0]
    norm = cls.norm(dim=-1)  # (B, T)
    unit = cls / norm[..., None]
    # The diagonal of a cosine matrix is 1; DA3 subtracts it rather than masking it.
    sim = unit @ unit.transpose(1, 2) - torch.eye(T, device=tokens.device, dtype=cls.dtype)
    if strategy == "saddle_sim_range":
        return (sim.max(dim=-1).values - sim.min(dim=-1).values).argmax(dim=1)

    def minmax(m: Tensor) -> Tensor:
        lo, hi = m.min(dim=1, keepdim=True).values, m.max(dim=1, keepdim=True).values
        return (m - lo) / (hi - lo + 1e-8)

    a, b, c = ((minmax(m) - 0.5).abs() for m in (sim.sum(-1) / (T - 1), norm, unit.var(dim=-1)))
    score = a + b + c
    return score.argmin(dim=1)


def reference_view_order(ref: Tensor, num_views: int) -> Tensor:
    """View permutation (B, T) that moves view ``ref`` (B,) first and keeps the others in order."""
    if ref.ndim != 1:
        raise ValueError(f"ref must be (B,), got {tuple(ref.shape)}")
    ar = torch.arange(num_views, device=ref.device).expand(ref.shape[0], -1)
    r = ref[:, None]
    return torch.where(ar == 0, r, torch.where(ar <= r, ar - 1, ar))


def _take_views(x: Tensor, order: Tensor) -> Tensor:
    """x (B, T, ...) gathered along T by order (B, T)."""
    return x[torch.arange(x.shape[0], device=x.device)[:, None], order]


# ----------------------------------------------------------------------------- model
class DA3ViT(Backbone):
    """DA3 multi-view ViT: images (B, T, 3, H, W) in [0, 1] -> len(out_layers) x (B, T, h, w, 2C) + camera (B, T, 2C).

    ``qknorm_start`` / ``rope_start`` default to ``alt_start``; a value >= ``depth``
    switches the feature off. ``rope_freq <= 0`` disables RoPE. See the module docstring
    for the block pattern and the output definition.
    """

    mean: Tensor  # buffer
    std: Tensor  # buffer

    def __init__(
        self,
        embed_dim: int = 48,
        depth: int = 12,
        num_heads: int = 3,
        mlp_ratio: float = 4.0,
        ffn_layer: str = "swiglu",
        patch_size: int = 14,
        img_size: int = 98,
        out_layers: Sequence[int] = (5, 7, 9, 11),
        alt_start: int = 3,
        qknorm_start: int | None = None,
        rope_start: int | None = None,
        rope_freq: float = 100.0,
        init_values: float | None = 1.0,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        ffn_bias: bool = True,
        cat_token: bool = True,
        ref_view_strategy: str = "first",
        ref_select_min_views: int = 3,
        interpolate_offset: float = 0.1,
        interpolate_antialias: bool = False,
        block_norm_eps: float = 1e-6,
        final_norm_eps: float = 1e-5,
        qk_norm_eps: float = 1e-5,
        drop_path_rate: float = 0.0,
    ) -> None:
        super().__init__()
        out_layers = check_out_layers(out_layers, depth, unique=True, increasing=True)
        if not 0 <= alt_start < depth:
            raise ValueError(f"alt_start must be in [0, depth={depth}), got {alt_start}")
        if ref_view_strategy not in REF_VIEW_STRATEGIES:
            raise ValueError(f"unknown ref_view_strategy {ref_view_strategy!r}; choose one of {REF_VIEW_STRATEGIES}")
        if img_size % patch_size:
            raise ValueError(f"img_size {img_size} must be a multiple of patch_size {patch_size}")
        if embed_dim % num_heads:
            raise ValueError(f"embed_dim {embed_dim} is not divisible by num_heads {num_heads}")
        if rope_freq > 0 and (embed_dim // num_heads) % 4:
            raise ValueError(f"2D RoPE needs head_dim divisible by 4, got {embed_dim // num_heads}")
        qknorm_start = alt_start if qknorm_start is None else qknorm_start
        rope_start = alt_start if rope_start is None else rope_start
        self.embed_dim = embed_dim
        self.depth = depth
        self.num_heads = num_heads
        self.patch_size = patch_size
        self.out_layers = out_layers
        self.alt_start = alt_start
        self.qknorm_start = qknorm_start
        self.rope_start = rope_start if rope_freq > 0 else depth
        self.rope_freq = float(rope_freq)
        self.cat_token = cat_token
        self.ref_view_strategy = ref_view_strategy
        self.ref_select_min_views = ref_select_min_views
        self.interpolate_offset = interpolate_offset
        self.interpolate_antialias = interpolate_antialias
        self.pos_grid = img_size // patch_size
        out_dim = 2 * embed_dim if cat_token else embed_dim
        self.layer_dims = (out_dim,) * len(out_layers)
        self.camera_dim = out_dim
        self.grad_checkpointing = False

        self.patch_embed = PatchEmbed(
            img_size=None, patch_size=patch_size, in_chans=3, embed_dim=embed_dim, strict_img_size=False
        )
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.camera_token = nn.Parameter(torch.zeros(1, 2, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, self.pos_grid**2 + 1, embed_dim))
        dpr = torch.linspace(0, drop_path_rate, depth).tolist() if drop_path_rate > 0 else [0.0] * depth
        self.blocks = nn.ModuleList(
            DA3Block(
                embed_dim,
                num_heads,
                mlp_ratio,
                qkv_bias,
                proj_bias,
                ffn_bias,
                init_values,
                qk_norm=i >= qknorm_start,
                norm_eps=block_norm_eps,
                drop_path=dpr[i],
                ffn_layer=ffn_layer,
                qk_norm_eps=qk_norm_eps,
            )
            for i in range(depth)
        )
        self.norm = nn.LayerNorm(embed_dim, eps=final_norm_eps)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 1, 3, 1, 1), persistent=False)
        self._init_weights()

    def _init_weights(self) -> None:
        # DINOv2 recipe for training from scratch; checkpoints overwrite all of it.
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        nn.init.normal_(self.camera_token, std=0.02)

    # -- helpers ------------------------------------------------------------------------
    def is_global(self, i: int) -> bool:
        """True when block ``i`` attends jointly over all views (odd blocks from alt_start on)."""
        return i >= self.alt_start and i % 2 == 1

    def uses_rope(self, i: int) -> bool:
        """True when block ``i`` rotates q and k with 2D RoPE (from ``rope_start`` on)."""
        return i >= self.rope_start

    def set_grad_checkpointing(self, enable: bool = True) -> None:
        """Recompute block activations in backward to save memory (same results)."""
        self.grad_checkpointing = enable

    def checkpoint_filter_fn(self, sd: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """Map a published DA3 state dict to this module's keys (see ``checkpoint_filter_fn``)."""
        return checkpoint_filter_fn(sd)

    def example_inputs(self, batch_size: int = 1) -> tuple[Tensor]:
        """A small valid clip (batch_size, 3 views, 3, 2p, 3p) in [0, 1]."""
        p = self.patch_size
        return (torch.rand(batch_size, 3, 3, 2 * p, 3 * p, device=self.pos_embed.device),)

    def interpolate_pos_embed(self, h: int, w: int) -> Tensor:
        """Position embedding (1, 1 + h*w, C) for an h x w patch grid (cls entry first)."""
        return resample_abs_pos_embed(self.pos_embed, h, w, self.interpolate_offset, self.interpolate_antialias)

    def _rope_tables(
        self, h: int, w: int, T: int, device: torch.device, dtype: torch.dtype
    ) -> tuple[RopeTables | None, RopeTables | None]:
        """(local, global) rope tables, each 2 x (L, head_dim), or (None, None) without RoPE."""
        if self.rope_start >= self.depth:
            return None, None
        hd = self.embed_dim // self.num_heads
        local_pos = grid_positions(h, w, 1, device)
        # Joint blocks put every patch at (1, 1): no spatial position across views.
        global_pos = torch.ones(1 + h * w, 2, dtype=torch.long, device=device)
        global_pos[0] = 0
        local = rope_2d_tables(local_pos, hd, self.rope_freq, dtype)
        cos_g, sin_g = rope_2d_tables(global_pos, hd, self.rope_freq, dtype)
        return local, (cos_g.repeat(T, 1), sin_g.repeat(T, 1))

    def _run_block(self, blk: nn.Module, x: Tensor, rope: RopeTables | None) -> Tensor:
        return maybe_checkpoint(blk, x, rope, enabled=self.grad_checkpointing)

    # -- forward ------------------------------------------------------------------------
    def forward_tokens(self, x: Tensor, ref_view_strategy: str | None = None) -> DA3Tokens:
        """Already-normalized x (B, T, 3, H, W) -> DA3Tokens (per out layer: feats (B, T, h*w, C_out), cameras (B, T, C_out)).

        Outputs are in the caller's view order whatever the reference-view strategy
        (default: the module's ``ref_view_strategy``).
        """
        check_images(x, self.patch_size)
        return self._encode(x, ref_view_strategy)

    def _encode(self, x: Tensor, ref_view_strategy: str | None) -> DA3Tokens:
        """``forward_tokens`` without the input checks (callers have done them)."""
        strategy = self.ref_view_strategy if ref_view_strategy is None else ref_view_strategy
        if strategy not in REF_VIEW_STRATEGIES:
            raise ValueError(f"unknown ref_view_strategy {strategy!r}; choose one of {REF_VIEW_STRATEGIES}")
        B, T, _, H, W = x.shape
        h, w = H // self.patch_size, W // self.patch_size
        N, C = h * w + 1, self.embed_dim
        tok = self.patch_embed(x.flatten(0, 1))
        tok = torch.cat((self.cls_token.expand(B * T, -1, -1).to(tok.dtype), tok), dim=1)
        x = (tok + self.interpolate_pos_embed(h, w)).view(B, T, N, C)
        rope_local, rope_global = self._rope_tables(h, w, T, x.device, x.dtype)

        # As in DA3, the choice is made on the tokens entering block alt_start - 1, so a
        # model that alternates from block 0 never reorders.
        reorder = strategy != "first" and T >= self.ref_select_min_views and self.alt_start >= 1
        select_at = self.alt_start - 1
        ref_view = torch.zeros(B, dtype=torch.long, device=x.device)
        order = inverse = None
        local_x = x
        feats: list[Tensor] = []
        cams: list[Tensor] = []
        # Blocks after the last output layer cannot change any output: skip them.
        for i, blk in enumerate(self.blocks[: self.out_layers[-1] + 1]):
            if reorder and i == select_at:
                ref_view = select_reference_view(x, strategy)
                order = reference_view_order(ref_view, T)
                inverse = order.argsort(dim=1)
                x, local_x = _take_views(x, order), _take_views(local_x, order)
            if i == self.alt_start:
                cam = per_view_tokens(self.camera_token[0], T).to(x.dtype)  # (T, C)
                x = torch.cat((cam.expand(B, -1, -1).unsqueeze(2), x[:, :, 1:]), dim=2)
                # DA3 writes the camera token in place, so the per-view half sees it too.
                local_x = x
            if self.is_global(i):
                x = self._run_block(blk, x.reshape(B, T * N, C), rope_global if self.uses_rope(i) else None)
                x = x.view(B, T, N, C)
            else:
                x = self._run_block(blk, x.reshape(B * T, N, C), rope_local if self.uses_rope(i) else None)
                x = x.view(B, T, N, C)
                local_x = x
            if i in self.out_layers:
                normed = self.norm(x[:, :, 1:])
                if self.cat_token:
                    feat = torch.cat((local_x[:, :, 1:], normed), dim=-1)
                    cam_tok = torch.cat((local_x[:, :, 0], x[:, :, 0]), dim=-1)
                else:
                    feat, cam_tok = normed, x[:, :, 0]
                if inverse is not None:
                    feat, cam_tok = _take_views(feat, inverse), _take_views(cam_tok, inverse)
                feats.append(feat)
                cams.append(cam_tok)
        return DA3Tokens(feats, cams, ref_view)

    def forward(self, images: Tensor, ref_view_strategy: str | None = None) -> BackboneOutput:
        """images (B, T, 3, H, W) in [0, 1] -> BackboneOutput(layers num_levels x (B, T, h, w, C_out), camera (B, T, C_out))."""
        check_images(images, self.patch_size)
        B, T, _, H, W = images.shape
        x = (images - self.mean.to(images.dtype)) / self.std.to(images.dtype)
        out = self._encode(x, ref_view_strategy)
        h, w = H // self.patch_size, W // self.patch_size
        layers = [f.reshape(B, T, h, w, f.shape[-1]) for f in out.feats]
        return BackboneOutput(layers=layers, camera=out.cameras[-1])


# ----------------------------------------------------------------------------- checkpoints
def checkpoint_filter_fn(sd: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Published DA3 state dict (any of its prefixings) -> DA3ViT keys; non-encoder keys are dropped.

    Handles the release layout (``model.backbone.pretrained.*``), the bare encoder and the
    legacy training layout (``module.`` / ``.net.`` with ``camera_token_extra``). A file
    holding several encoders (DA3-Nested: ``model.da3.*`` and ``model.da3_metric.*``) is
    ambiguous: strip the wanted one's prefix first (``pretrained.strip_prefix``).
    """
    sd = {re.sub(r"^module\.", "model.", k).replace(".net.", ".backbone."): v for k, v in sd.items()}
    # The encoder is wherever its position embedding is; its prefix locates everything else.
    prefixes = sorted({k[: -len("pos_embed")] for k in sd if k.endswith("pos_embed")})
    if len(prefixes) > 1:
        raise ValueError(
            f"state dict holds {len(prefixes)} DA3 encoders under prefixes {prefixes}; "
            "strip the prefix of the one to load first"
        )
    if prefixes and prefixes[0]:
        prefix = prefixes[0]
        sd = {k[len(prefix) :]: v for k, v in sd.items() if k.startswith(prefix)}
    if "camera_token_extra" in sd:
        # Legacy checkpoints keep a stale ``camera_token`` next to the trained ``_extra`` one.
        sd["camera_token"] = sd.pop("camera_token_extra")
    return dict(sd)


_SOURCE = "https://github.com/ByteDance-Seed/Depth-Anything-3"
for _name, _lic in (
    ("small", "Apache-2.0"),
    ("base", "Apache-2.0"),
    ("large", "CC-BY-NC-4.0"),
    ("giant", "CC-BY-NC-4.0"),
):
    register_pretrained(
        PretrainedCfg(
            name=f"da3_{_name}.depth_anything_3",
            family="da3",
            architecture=f"da3_{_name}",
            licence=f"weights {_lic}; code Apache-2.0",
            source=f"https://huggingface.co/depth-anything/DA3-{_name.upper()} ({_SOURCE})",
            input_size=(3, 504, 504),
            notes="Load a local model.safetensors with load_pretrained(model, path); keys under "
            "model.backbone.pretrained. are kept, the rest (heads, camera enc/dec) dropped.",
        )
    )


# ----------------------------------------------------------------------------- configs
DA3_CONFIGS: dict[str, dict[str, Any]] = {
    # sizes from DA3's configs/da3-*.yaml; img_size 518 -> 37 x 37 position grid
    "da3_giant": dict(
        embed_dim=1536,
        depth=40,
        num_heads=24,
        ffn_layer="swiglu",
        img_size=518,
        out_layers=(19, 27, 33, 39),
        alt_start=13,
    ),
    "da3_large": dict(
        embed_dim=1024, depth=24, num_heads=16, ffn_layer="mlp", img_size=518, out_layers=(11, 15, 19, 23), alt_start=8
    ),
    "da3_base": dict(
        embed_dim=768, depth=12, num_heads=12, ffn_layer="mlp", img_size=518, out_layers=(5, 7, 9, 11), alt_start=4
    ),
    "da3_small": dict(
        embed_dim=384, depth=12, num_heads=6, ffn_layer="mlp", img_size=518, out_layers=(5, 7, 9, 11), alt_start=4
    ),
    # the parity fixture's config: CPU-sized, same block pattern as the released models
    "da3_tiny": dict(
        embed_dim=48, depth=12, num_heads=3, ffn_layer="swiglu", img_size=98, out_layers=(5, 7, 9, 11), alt_start=3
    ),
}

# Conformance tests run every registered name: keep each family's FFN and block pattern,
# shrink width/depth so the sweep stays fast.
_SMALLEST = dict(embed_dim=32, depth=6, num_heads=2, img_size=42, out_layers=(2, 3, 4, 5), alt_start=2)


def _check_overrides(kwargs: Mapping[str, Any]) -> None:
    accepted = [p for p in inspect.signature(DA3ViT.__init__).parameters if p != "self"]
    bad = [k for k in kwargs if k not in accepted]
    if bad:
        hints = [
            f"'{k}'" + (f" (did you mean '{c[0]}'?)" if (c := difflib.get_close_matches(k, accepted, 1)) else "")
            for k in bad
        ]
        raise TypeError(f"DA3ViT got unknown argument(s) {', '.join(hints)}; accepted arguments: {accepted}")


def _create(variant: str, pretrained: str | None, device: str | torch.device | None, **overrides: Any) -> DA3ViT:
    _check_overrides(overrides)
    cfg = {**DA3_CONFIGS[variant], **overrides}
    if device is not None:
        with torch.device(device):
            model = DA3ViT(**cfg)
    else:
        model = DA3ViT(**cfg)
    if pretrained is not None:
        load_pretrained(model, pretrained)
    return model


@BACKBONES.register("da3_vit", test_config=dict(_SMALLEST))
def da3_vit(
    variant: str = "da3_tiny", pretrained: str | None = None, device: str | torch.device | None = None, **overrides: Any
) -> DA3ViT:
    """DA3 multi-view ViT of a named size (``variant``) with any architecture argument overridden."""
    if variant not in DA3_CONFIGS:
        close = difflib.get_close_matches(variant, list(DA3_CONFIGS), n=1)
        raise KeyError(
            f"unknown DA3 variant {variant!r}{f' (did you mean {close[0]!r}?)' if close else ''}; "
            f"choose one of {sorted(DA3_CONFIGS)}"
        )
    return _create(variant, pretrained, device, **overrides)


@BACKBONES.register("da3_giant", test_config=dict(_SMALLEST))
def da3_giant(pretrained: str | None = None, device: str | torch.device | None = None, **overrides: Any) -> DA3ViT:
    """DA3-Giant encoder: width 1536, 40 blocks, SwiGLU, outputs [19, 27, 33, 39] -> 3072-D tokens."""
    return _create("da3_giant", pretrained, device, **overrides)


@BACKBONES.register("da3_large", test_config=dict(_SMALLEST))
def da3_large(pretrained: str | None = None, device: str | torch.device | None = None, **overrides: Any) -> DA3ViT:
    """DA3-Large encoder: width 1024, 24 blocks, MLP, outputs [11, 15, 19, 23] -> 2048-D tokens."""
    return _create("da3_large", pretrained, device, **overrides)


@BACKBONES.register("da3_base", test_config=dict(_SMALLEST))
def da3_base(pretrained: str | None = None, device: str | torch.device | None = None, **overrides: Any) -> DA3ViT:
    """DA3-Base encoder: width 768, 12 blocks, MLP, outputs [5, 7, 9, 11] -> 1536-D tokens."""
    return _create("da3_base", pretrained, device, **overrides)


@BACKBONES.register("da3_small", test_config=dict(_SMALLEST))
def da3_small(pretrained: str | None = None, device: str | torch.device | None = None, **overrides: Any) -> DA3ViT:
    """DA3-Small encoder: width 384, 12 blocks, MLP, outputs [5, 7, 9, 11] -> 768-D tokens."""
    return _create("da3_small", pretrained, device, **overrides)


@BACKBONES.register("da3_tiny", test_config=dict(_SMALLEST))
def da3_tiny(pretrained: str | None = None, device: str | torch.device | None = None, **overrides: Any) -> DA3ViT:
    """CPU-sized DA3 encoder (the parity fixture's config): width 48, 12 blocks, SwiGLU."""
    return _create("da3_tiny", pretrained, device, **overrides)
