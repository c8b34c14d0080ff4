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
data:
  batch_size: 1
  num_workers: 0
  train:
    datasets:
      synthetic: {name: synthetic, num_clips: 100000, num_views: 4, height: 112, width: 112, num_queries: 1024, dynamic_query_fraction: 0.5, seed: 0}
  val: {name: synthetic, num_clips: 2, num_views: 4, height: 112, width: 112, num_queries: 1024, seed: 900000}
train:
  max_steps: 3000
  lr: 5.0e-4
  backbone_lr_mult: 1.0         # the tiny backbone is trained from scratch
  warmup_steps: 100
  precision: "32"
  accelerator: cpu
  checkpoint_every: 200
  log_every: 10
  limit_val_batches: 0
