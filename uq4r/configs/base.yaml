# Paper-scale UniQuery4R defaults (supplementary "Implementation Details").
# Every other config is a small delta on this one.
name: uq4r
seed: 2024
model:
  dim: 256                      # query decoder width
  chunk_size: 30000             # queries per decoding chunk (bounds peak memory)
  query_position: true          # add a Fourier embedding of (u, v) to q_s (paper silent; DESIGN.md)
  target_position: true         # add the same embedding to M_t's tokens (absolute position)
  position_freqs: 8
  backbone:
    name: da3_giant             # DA3-Giant ViT: blocks 19/27/33/39 -> 3072-D tokens
  pyramid:
    name: pixel_shuffle_pyramid
    factors: [4, 2, 1, 1]
  fusion:
    name: gated                 # single_scale = "w/o multi-scale" ablation; concat_mlp = alternative
  decoder:
    name: cross_attention
    num_blocks: 4
    num_heads: 8                # head width 32
    mlp_ratio: 4.0
  heads:
    point: {name: mlp, out_channels: 3, activation: inv_log}
    point_conf: {name: mlp, out_channels: 1, activation: expp1}
    flow: {name: flow, param: {name: dir_mag, eps: 1.0e-4}}
    corr: {name: mlp, out_channels: 2, activation: identity}
    corr_conf: {name: mlp, out_channels: 4, activation: identity}
    depth: {name: depth, input: qs}
  camera_head:
    name: camera
    trunk_depth: 4
    num_heads: 16
    num_iterations: 4
