# `uq4r quickstart`: the tiny model with the small-scale recipe (docs/small_scale.md).
# Each change below is a registered component or a config value, measured leave-one-out by
# `uq4r sweep uq4r/configs/ablations/small_scale_recipe.yaml`; paper-scale configs keep
# base.yaml's values.
_base_: uq4r_tiny
name: quickstart
model:
  backbone:                     # conv stem (strides 2/4/8) + ViT on stride-8 tokens + top-down path
    name: hybrid_vit
    stem_dims: [24, 32, 64]
    embed_dim: 64
    depth: 6
    num_heads: 4
    out_dim: 64
  pyramid: {factors: [1, 1, 1, 1]}  # the hybrid backbone returns strides 2/4/8/8 already
  query_position: false         # no Fourier uv on q_s: it made "image centre = near" the cheapest depth fit
loss:
  terms:
    flow_direction: {weight: 10.0}
    depth_uniform: {name: depth_silog, queries: uniform, weight: 1.0}  # scale-invariant log depth on uniform pixels
train:
  uniform_depth_queries: 1024   # pixel-centre depth queries per clip, spread over every view
