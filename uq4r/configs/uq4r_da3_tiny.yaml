# Tiny UniQuery4R on the DA3-style multi-view ViT (per-view then alternating joint blocks).
_base_: uq4r_tiny
name: uq4r_da3_tiny
model:
  backbone: {name: da3_tiny}
  camera_head: {trunk_depth: 1, num_heads: 2}
