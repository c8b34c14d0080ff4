# How far the matcher searches in view t, on the small-scale recipe at a fixed step budget.
# The recipe (configs/quickstart.yaml) searches +-4 cells of the stride-4 level (+-16 px at
# 112 px) around the source uv; on the fast regime's held-out clips 18 % of the visible tracks
# at t = 3 move farther than that (docs/small_scale_history.md, "What limits the flow EPE"). Every row
# names the window, so the table does not depend on what the base holds.
#
#     uq4r sweep uq4r/configs/ablations/match_window.yaml --max-parallel 2
#
# 3 variants x 2 seeds at 400 steps, about 16 minutes on 2 cores with two runs at a time
# (a wider window costs step time: 437 / 602 / 504 ms per step at window 4 / 8 / whole view).
name: match_window
base: quickstart
overrides:
  - train.max_steps=400
  - train.warmup_steps=40
  - train.checkpoint_every=200
variants:
  - {name: w4, label: "window +-4 cells (recipe)", overrides: ["model.matcher.window=4"]}
  - {name: w6, label: "window +-6 cells", overrides: ["model.matcher.window=6"]}
  - {name: global, label: "whole view (no window)", overrides: ["model.matcher.window=null"]}
seeds: [2024, 12024]
budget_minutes: 30            # a safety cap only: max_steps ends every run
eval: {num_clips: 6, num_views: 4, height: 112, width: 112, num_tracks: 256, max_targets: 64, depth_stride: 2, object_speed: [0.15, 0.4]}
metrics: [depth_pearson, depth_abs_rel, corr_px_median, flow_cos_t1, flow_epe_t1_unaligned, dyn_point_epe]
labels: {depth_pearson: depth r, depth_abs_rel: depth AbsRel, corr_px_median: corr px, flow_cos_t1: flow cos t>=1,
         flow_epe_t1_unaligned: flow EPE t>=1 unal. (m), dyn_point_epe: dyn point EPE (m)}
slurm: {nodes: 1, gpus_per_node: 1, timeout_min: 240, partition: null, cpus_per_task: 8}
