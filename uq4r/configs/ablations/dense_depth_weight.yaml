# Loss balance of the dense depth path: at weight 1 the dense depth term's gradient on the shared
# backbone was 10-50x smaller than the point and flow terms' (diag/grad_norm/<term> in the training
# logs), so AdamW's steps on the shared parameters followed the other tasks. Rows scale both dense
# depth terms (the clip's and the extra single-view images'); the recipe uses 30.
# docs/small_scale_history.md has the measured table.
#
#     uq4r sweep uq4r/configs/ablations/dense_depth_weight.yaml --max-parallel 2
#
# 4 variants x 2 seeds at 400 steps, about 14 minutes on 2 cores with two runs at a time.
name: dense_depth_weight
base: quickstart
overrides:
  - train.max_steps=400
  - train.warmup_steps=40
  - train.checkpoint_every=200
variants:
  - {name: w1, label: "dense depth terms weight 1", overrides: ["loss.terms.dense_depth.weight=1.0", "loss.terms.dense_depth_images.weight=1.0"]}
  - {name: w10, label: "dense depth terms weight 10", overrides: ["loss.terms.dense_depth.weight=10.0", "loss.terms.dense_depth_images.weight=10.0"]}
  - {name: w30, label: "dense depth terms weight 30 (recipe)", overrides: []}
  - {name: w100, label: "dense depth terms weight 100", overrides: ["loss.terms.dense_depth.weight=100.0", "loss.terms.dense_depth_images.weight=100.0"]}
seeds: [2024, 12024]
budget_minutes: 30            # a safety cap only: max_steps ends every run
eval: {num_clips: 6, num_views: 4, height: 112, width: 112, num_tracks: 256, max_targets: 64, depth_stride: 2, object_speed: [0.15, 0.4]}
metrics: [depth_pearson, depth_abs_rel, corr_px_median, flow_cos_t1, flow_epe_t1_unaligned, dyn_point_epe]
labels: {depth_pearson: depth r, depth_abs_rel: depth AbsRel, corr_px_median: corr px, flow_cos_t1: flow cos t>=1,
         flow_epe_t1_unaligned: flow EPE t>=1 unal. (m), dyn_point_epe: dyn point EPE (m)}
slurm: {nodes: 1, gpus_per_node: 1, timeout_min: 240, partition: null, cpus_per_task: 8}
