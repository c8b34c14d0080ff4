# Peak learning rate and the matching term's weight of the small-scale recipe at a fixed step
# budget. The recipe (configs/quickstart.yaml) takes LR 1e-3 and match_nll weight 3; every row
# names both, so the table does not depend on what the base holds. docs/small_scale_history.md has the
# measured table (the "previous recipe" row is dense_depth_weight.yaml's w30 row, same seeds).
#
#     uq4r sweep uq4r/configs/ablations/learning_rate.yaml --max-parallel 2
#
# 6 variants x 2 seeds at 400 steps, about 27 minutes on 2 cores with two runs at a time.
name: learning_rate
base: quickstart
overrides:
  - train.max_steps=400
  - train.warmup_steps=40
  - train.checkpoint_every=200
variants:
  - {name: lr5e-4, label: "LR 5e-4, match_nll 1 (previous recipe)", overrides: ["train.lr=5.0e-4", "loss.terms.match_nll.weight=1.0"]}
  - {name: lr1e-3, label: "LR 1e-3, match_nll 1", overrides: ["train.lr=1.0e-3", "loss.terms.match_nll.weight=1.0"]}
  - {name: lr2e-3, label: "LR 2e-3, match_nll 1", overrides: ["train.lr=2.0e-3", "loss.terms.match_nll.weight=1.0"]}
  - {name: match3, label: "LR 5e-4, match_nll 3", overrides: ["train.lr=5.0e-4", "loss.terms.match_nll.weight=3.0"]}
  - {name: recipe, label: "LR 1e-3, match_nll 3 (recipe)", overrides: ["train.lr=1.0e-3", "loss.terms.match_nll.weight=3.0"]}
  - {name: bb2, label: "LR 1e-3, match_nll 1, backbone LR 2e-3", overrides: ["train.lr=1.0e-3", "loss.terms.match_nll.weight=1.0", "train.backbone_lr_mult=2.0"]}
seeds: [2024, 12024]
budget_minutes: 30            # a safety cap only: max_steps ends every run
eval: {num_clips: 6, num_views: 4, height: 112, width: 112, num_tracks: 256, max_targets: 64, depth_stride: 2, object_speed: [0.15, 0.4]}
metrics: [depth_pearson, depth_abs_rel, corr_px_median, flow_cos_t1, flow_epe_t1_unaligned, dyn_point_epe]
labels: {depth_pearson: depth r, depth_abs_rel: depth AbsRel, corr_px_median: corr px, flow_cos_t1: flow cos t>=1,
         flow_epe_t1_unaligned: flow EPE t>=1 unal. (m), dyn_point_epe: dyn point EPE (m)}
slurm: {nodes: 1, gpus_per_node: 1, timeout_min: 240, partition: null, cpus_per_task: 8}
