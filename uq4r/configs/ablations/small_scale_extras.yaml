# Small-scale changes measured and not kept in the recipe (configs/quickstart.yaml), each a row
# on top of the full recipe: the local-correlation refiner, M_t from the stride-4 level, the
# paper's Fourier uv on q_s, the matcher on its own conv features, the dense depth terms at
# weight 100, and three flow / optimizer changes tried on today's recipe (a weaker static-magnitude
# penalty, a log-magnitude term, AdamW beta2 0.95) and the flow head's depth-change cue with and
# without its gradient. docs/small_scale_history.md has the measured rows.
#
#     uq4r sweep uq4r/configs/ablations/small_scale_extras.yaml --max-parallel 2
#
# 11 variants x 2 seeds at 400 steps, about 40 minutes on 2 cores with two runs at a time.
name: small_scale_extras
base: quickstart
overrides:
  - train.max_steps=400
  - train.warmup_steps=40
  - train.checkpoint_every=200
variants:
  - {name: recipe, label: "full recipe (quickstart)", overrides: []}
  - name: plus_refiner
    label: "+ local-correlation refiner (on the paper corr head: it refines from q_c alone)"
    overrides: ["model.refiner={name: local_correlation}", "model.matcher=null", "model.camera_head.match_motion=null", "loss.terms.match_nll=null",
                "model.heads.corr={name: mlp, input: qc, out_channels: 2, activation: identity}"]
  - {name: target_stride4, label: "+ M_t from the stride-4 level", overrides: ["model.target_level=1"]}
  - {name: query_position, label: "+ Fourier uv on q_s (paper default)", overrides: ["model.query_position=true"]}
  - name: own_features
    label: "+ matcher on its own conv features (32 channels), backbone level detached"
    overrides: ["model.matcher.own_features=32", "model.matcher.backbone_grad=0.0"]
  - name: dense_weight_100
    label: "dense depth terms at weight 100 (not 30)"
    overrides: ["loss.terms.dense_depth.weight=100.0", "loss.terms.dense_depth_images.weight=100.0"]
  - {name: lambda_stat_01, label: "static-magnitude penalty lambda_stat 0.1 (not 1)", overrides: ["loss.terms.flow_direction.lambda_stat=0.1"]}
  - name: flow_magnitude
    label: "+ flow_magnitude: log-magnitude L1 on moving queries, weight 5"
    overrides: ["loss.terms.flow_magnitude={name: flow_magnitude, weight: 5.0}"]
  - {name: beta2_095, label: "AdamW betas (0.9, 0.95)", overrides: ["train.betas=[0.9,0.95]"]}
  - name: depth_cue
    label: "flow head + depth-change cue (flow_depth_cue, detached)"
    overrides: ["model.heads.flow.name=flow_depth_cue", "model.heads.flow.input=qc_depth_cue"]
  - name: depth_cue_grad
    label: "flow head + depth-change cue, flow gradient into depth and match"
    overrides: ["model.heads.flow.name=flow_depth_cue", "model.heads.flow.input=qc_depth_cue", "model.heads.flow.detach=false"]
seeds: [2024, 12024]
budget_minutes: 30            # a safety cap only: max_steps ends every run
eval: {num_clips: 6, num_views: 4, height: 112, width: 112, num_tracks: 256, max_targets: 64, depth_stride: 2, object_speed: [0.15, 0.4]}
metrics: [depth_pearson, depth_abs_rel, corr_px_median, flow_cos_t1, flow_epe_t1_unaligned, dyn_point_epe, flow_cos_t1_lateral, flow_axial_r_t1]
labels: {depth_pearson: depth r, depth_abs_rel: depth AbsRel, corr_px_median: corr px, flow_cos_t1: flow cos t>=1,
         flow_epe_t1_unaligned: flow EPE t>=1 unal. (m), dyn_point_epe: dyn point EPE (m),
         flow_cos_t1_lateral: lateral flow cos, flow_axial_r_t1: axial flow r}
slurm: {nodes: 1, gpus_per_node: 1, timeout_min: 240, partition: null, cpus_per_task: 8}
