# Correspondence at CPU scale: the paper's corr head (an MLP regressing the target position from
# q_c) against heads that start from a position the model already has: the query's own uv
# (the head predicts the 2D displacement) and an explicit soft-argmax match in view t (whole
# view or a window around uv), with the paper's kernel, an L1-like kernel, or a cross-entropy on
# the match logits (match_nll). Rows name every corr-related key, so they hold whatever the
# quickstart recipe ships.
# docs/small_scale_history.md has the measured table.
#
#     uq4r sweep uq4r/configs/ablations/correspondence.yaml --max-parallel 2
#
# 8 variants x 2 seeds at 400 steps (fair steps; the wall clock is only a cap). Paper-scale
# configs are not affected: every change is a registered component or a config value.
name: correspondence
base: quickstart
overrides:
  - train.max_steps=400
  - train.warmup_steps=40
  - train.checkpoint_every=200
variants:
  - {name: mlp_corr, label: "corr head regresses the position (paper)", overrides: ["model.matcher=null", "model.camera_head.match_motion=null", "model.heads.corr={name: mlp, input: qc, out_channels: 2, activation: identity}", "loss.terms.match_nll=null"]}
  - {name: corr_offset, label: "corr = uv + displacement head", overrides: ["model.matcher=null", "model.camera_head.match_motion=null", "model.heads.corr={name: corr_offset, input: qc_uv}", "loss.terms.match_nll=null"]}
  - name: global_match
    label: "+ global soft-argmax match (stride 4), corr = match + residual"
    overrides: ["model.matcher={name: global_match, level: 1}", "model.heads.corr={name: corr_from_match, input: qc_match}", "loss.terms.match_nll=null"]
  - name: local_match
    label: "+ windowed soft-argmax match (stride 4, +-4 level px around uv), corr = match + residual"
    overrides: ["model.matcher={name: global_match, level: 1, window: 4}", "model.heads.corr={name: corr_from_match, input: qc_match}", "loss.terms.match_nll=null"]
  - name: local_match_l1
    label: "windowed match + correspondence kernel alpha 1 (Charbonnier, mean-seeking) instead of 0.5"
    overrides: ["model.matcher={name: global_match, level: 1, window: 4}", "model.heads.corr={name: corr_from_match, input: qc_match}",
                "loss.terms.correspondence.alpha=1.0", "loss.terms.match_nll=null"]
  - name: local_match_nll
    label: "windowed match + cross-entropy on its logits at the true cell (match_nll, weight 1)"
    overrides: ["model.matcher={name: global_match, level: 1, window: 4}", "model.heads.corr={name: corr_from_match, input: qc_match}",
                "loss.terms.match_nll={name: match_nll, weight: 1.0}"]
  - name: local_match_nll_w025
    label: "windowed match + match_nll weight 0.25"
    overrides: ["model.matcher={name: global_match, level: 1, window: 4}", "model.heads.corr={name: corr_from_match, input: qc_match}",
                "loss.terms.match_nll={name: match_nll, weight: 0.25}"]
  - name: mlp_l1
    label: "paper corr head + correspondence kernel alpha 1"
    overrides: ["model.matcher=null", "model.camera_head.match_motion=null", "model.heads.corr={name: mlp, input: qc, out_channels: 2, activation: identity}",
                "loss.terms.correspondence.alpha=1.0", "loss.terms.match_nll=null"]
seeds: [2024, 12024]
budget_minutes: 30            # a safety cap only: max_steps ends every run
eval: {num_clips: 6, num_views: 4, height: 112, width: 112, num_tracks: 256, max_targets: 64, depth_stride: 2, object_speed: [0.15, 0.4]}
metrics: [depth_pearson, depth_abs_rel, corr_px_median, flow_cos_t1, flow_epe_t1_unaligned, dyn_point_epe]
labels: {depth_pearson: depth r, depth_abs_rel: depth AbsRel, corr_px_median: corr px, flow_cos_t1: flow cos t>=1,
         flow_epe_t1_unaligned: flow EPE t>=1 unal. (m), dyn_point_epe: dyn point EPE (m)}
slurm: {nodes: 1, gpus_per_node: 1, timeout_min: 240, partition: null, cpus_per_task: 8}
