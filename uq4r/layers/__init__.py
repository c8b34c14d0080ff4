"""Shared building blocks of the backbones and heads: one concept per file, no imports from the rest of uq4r.

* ``rope``: 2D rotary position embedding (VGGT / DA3 convention);
* ``attention``: the one attention kernel call and the self-attention module;
* ``ffn``: GELU MLP and fused SwiGLU;
* ``fused``: linear + bias / ReLU / GELU / residual add as one oneDNN GEMM for bf16 inference on CPU;
* ``pos_embed``: resampling a learned absolute position grid;
* ``block``: the pre-norm transformer block with LayerScale / drop path / qk-norm;
* ``activations``: output activations picked by name.
"""

from uq4r.layers.activations import ACTIVATIONS, expp1, get_activation, inv_log
from uq4r.layers.attention import Attention, attention
from uq4r.layers.block import Block, DropPath, LayerScale, maybe_checkpoint
from uq4r.layers.ffn import FFN_LAYERS, Mlp, SwiGLUFused, make_ffn
from uq4r.layers.pos_embed import resample_abs_pos_embed
from uq4r.layers.rope import RopeTables, RotaryEmbedding2D, apply_rope_2d, grid_positions, rope_2d_tables

__all__ = [
    "ACTIVATIONS",
    "get_activation",
    "inv_log",
    "expp1",
    "attention",
    "Attention",
    "Block",
    "DropPath",
    "LayerScale",
    "maybe_checkpoint",
    "Mlp",
    "SwiGLUFused",
    "FFN_LAYERS",
    "make_ffn",
    "resample_abs_pos_embed",
    "RopeTables",
    "RotaryEmbedding2D",
    "apply_rope_2d",
    "grid_positions",
    "rope_2d_tables",
]
