# CPU-sized UniQuery4R: everything runs on a laptop (tiny_vit backbone, width-64 decoder).
_base_: base
name: uq4r_tiny
model:
  dim: 64
  chunk_size: 8192
  backbone:
    name: tiny_vit
    embed_dim: 64
    depth: 8
    num_heads: 4
    patch_size: 14
    out_layers: [1, 3, 5, 7]
  decoder:
    num_blocks: 4
    num_heads: 4
  camera_head:
    trunk_depth: 1
    num_heads: 4
