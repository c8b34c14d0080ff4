# Scene diversity for dense depth at CPU scale: each training step adds N single views of other
# scenes (data.train.depth_images), encoded as one-view clips through the backbone and the dense
# depth head only and trained by the dense scale-invariant log loss (queries: images). One clip of
# 4 correlated views per step gave the backbone's depth r 0.58 at 600 steps where 4 single images
# of 4 scenes gave 0.69 (docs/small_scale_history.md, iso1 / iso2).
# docs/small_scale_history.md has the measured table.
#
#     uq4r sweep uq4r/configs/ablations/depth_images.yaml --max-parallel 2
#
# 4 variants x 2 seeds at 400 steps (fair steps; the wall clock is only a cap), with the dense
# depth terms at weight 1 as when it was measured (the recipe now uses 30: dense_depth_weight.yaml).
# Paper-scale configs are not affected: data.train.depth_images.num is 0 in base.yaml.
name: depth_images
base: quickstart
overrides:
  - train.max_steps=400
  - train.warmup_steps=40
  - train.checkpoint_every=200
  - loss.terms.dense_depth.weight=1.0
  - loss.terms.dense_depth_images.weight=1.0
variants:
  - {name: none, label: "no extra depth images", overrides: ["data.train.depth_images.num=0", "loss.terms.dense_depth_images=null"]}
  - {name: four, label: "+ 4 single views of other scenes per step", overrides: ["data.train.depth_images.num=4"]}
  - {name: eight, label: "+ 8 single views of other scenes per step", overrides: ["data.train.depth_images.num=8"]}
  - name: four_nograd
    label: "+ 4 views, matcher features detached from the backbone (backbone_grad 0)"
    overrides: ["data.train.depth_images.num=4", "model.matcher.backbone_grad=0.0"]
seeds: [2024, 12024]
budget_minutes: 30            # a safety cap only: max_steps ends every run
eval: {num_clips: 6, num_views: 4, height: 112, width: 112, num_tracks: 256, max_targets: 64, depth_stride: 2, object_speed: [0.15, 0.4]}
metrics: [depth_pearson, depth_abs_rel, corr_px_median, flow_cos_t1, flow_epe_t1_unaligned, dyn_point_epe]
labels: {depth_pearson: depth r, depth_abs_rel: depth AbsRel, corr_px_median: corr px, flow_cos_t1: flow cos t>=1,
         flow_epe_t1_unaligned: flow EPE t>=1 unal. (m), dyn_point_epe: dyn point EPE (m)}
slurm: {nodes: 1, gpus_per_node: 1, timeout_min: 240, partition: null, cpus_per_task: 8}
