# Tiny UniQuery4R on the VGGT-style aggregator (frame/global blocks, 2D RoPE, registers).
_base_: uq4r_tiny
name: uq4r_vggt_tiny
model:
  backbone: {name: vggt_tiny}
  camera_head: {trunk_depth: 1, num_heads: 2}
