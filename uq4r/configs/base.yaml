# Paper-scale UniQuery4R defaults (supplementary "Implementation Details").
# Every other config is a small delta on this one.
name: uq4r
seed: 2024
model:
  dim: 256                      # query decoder width
  chunk_size: 30000             # queries per decoding chunk (bounds peak memory)
  tile_size: 2048               # CPU: queries per cache-sized tile inside a chunk (speed only; null = whole chunk; GPUs take whole chunks)
  query_position: true          # add a Fourier embedding of (u, v) to q_s (paper silent; docs/architecture.md)
  target_position: true         # add the same embedding to M_t's tokens (absolute position)
  position_freqs: 8
  position: null                # uv embedding component (POSITIONS); null = {name: fourier, num_freqs: position_freqs}
  target_level: -1              # pyramid level that forms M_t (the paper: the deepest)
  dense_heads: {}               # per-pixel heads computed in encode, e.g. {depth: {name: dense_depth}} (not in the paper)
  refiner: null                 # e.g. {name: local_correlation}: refine q_c from local correlations (not in the paper)
  matcher: null                 # e.g. {name: global_match}: soft-argmax feature matching in view t, added to q_c (not in the paper)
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
loss:
  # Paper table (supplementary "Losses"): term weights, per-dataset overrides, camera outer x10.
  outer: {camera: 10.0}
  terms:
    depth: {name: depth, weight: 1.0, overrides: {dl3dv: 0.0, waymo: 0.0, vkitti2: 0.0, stereo4d: 0.0}}
    point: {name: point, weight: 10.0, overrides: {dl3dv: 0.1, waymo: 0.0, vkitti2: 0.0, stereo4d: 0.1}}
    flow_displacement: {name: flow_displacement, weight: 50.0, overrides: {waymo: 30.0, vkitti2: 30.0, stereo4d: 30.0}}
    flow_direction: {name: flow_direction, weight: 1.0}
    correspondence: {name: correspondence, weight: 5.0, overrides: {pointodyssey: 0.0}}
    camera: {name: camera, weight: 1.0}
data:
  batch_size: 1                 # per device (paper: 1 per GPU, 16 GPUs)
  num_workers: 4
  train:
    datasets:
      synthetic: {name: synthetic, num_clips: 100000, num_views: [4, 12], height: 504, width: 504, num_queries: 4096, seed: 0}
    weights: {synthetic: 1.0}
    # extra single views of other scenes per item, for dense depth terms with `queries: images`
    # (a small-scale aid; 0 = the paper: off): {num: N, dataset: {name: synthetic, num_views: 1, ...}}
    depth_images: {num: 0, dataset: null}
  val: {name: synthetic, num_clips: 4, num_views: 8, height: 504, width: 504, num_queries: 4096, seed: 900000}
train:
  max_steps: 150000
  lr: 1.0e-4                    # new modules; backbone at lr * backbone_lr_mult
  backbone_lr_mult: 0.1
  betas: [0.9, 0.999]
  eps: 1.0e-10
  weight_decay: 1.0e-3
  warmup_steps: 1000
  min_lr: 1.0e-8
  grad_clip: 1.0
  freeze_backbone: false        # fine-tuning variant: backbone frozen (and in eval mode) ...
  unfreeze_last_blocks: 0       # ... but its last N blocks and final norm (needs freeze_backbone: true)
  uniform_depth_queries: 0      # extra pixel-centre depth queries per clip for terms with `queries: uniform` (0 = the paper: off)
  precision: bf16-mixed
  accelerator: auto
  devices: 1
  num_nodes: 1
  strategy: auto                # ddp / fsdp for multi-GPU (Lightning's own)
  checkpoint_every: 1000
  log_every: 50
  grad_norm_every: 0            # log each loss term's gradient norm on the backbone every N steps (one backward per term; 0 = off)
  val_every: null
  limit_val_batches: 1.0
  time_budget_minutes: null
  stop_at_step: null            # stop early as if interrupted (resume tests)
  deterministic: false
