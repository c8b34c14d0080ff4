# The small-scale recipe, leave-one-out: what each change in configs/quickstart.yaml is worth
# at CPU scale (docs/small_scale.md has the measured table). Rows: the full recipe, the
# recipe without one change each, and the paper-faithful tiny model (none of them). Changes
# measured and not kept are rows of ablations/small_scale_extras.yaml.
#
#     uq4r sweep uq4r/configs/ablations/small_scale_recipe.yaml --max-parallel 2
#
# 12 variants x 2 seeds at 400 steps (fair steps; the wall clock is only a cap),
# 36 minutes on 2 cores with two runs at a time (one thread each). Paper-scale
# configs are not affected: every change is a registered component or a config value.
name: small_scale_recipe
base: quickstart
overrides:
  - train.max_steps=400
  - train.warmup_steps=40
  - train.checkpoint_every=200
variants:
  - {name: recipe, label: "full recipe (quickstart)", overrides: []}
  - name: no_hybrid
    label: "- hybrid backbone (tiny_vit, 14 px patches)"
    overrides: ["model.backbone={name: tiny_vit, embed_dim: 64, depth: 8, num_heads: 4, patch_size: 14, out_layers: [1, 3, 5, 7]}",
                "model.pyramid.factors=[4,2,1,1]"]
  - name: no_dense_depth
    label: "- dense depth head + loss (q_s depth head)"
    overrides: ["model.dense_heads.depth=null", "loss.terms.dense_depth=null", "model.heads.depth={name: depth, input: qs}",
                "loss.terms.dense_depth_images=null", "data.train.depth_images.num=0"]
  - name: no_depth_images
    label: "- extra single-view depth images"
    overrides: ["loss.terms.dense_depth_images=null", "data.train.depth_images.num=0"]
  - name: no_uniform_depth
    label: "- uniform-pixel depth queries"
    overrides: ["loss.terms.depth_uniform=null", "train.uniform_depth_queries=0"]
  - name: no_matcher
    label: "- matcher + match_nll (paper corr head; the camera head without the matcher's motion)"
    overrides: ["model.matcher=null", "model.heads.corr={name: mlp, input: qc, out_channels: 2, activation: identity}",
                "loss.terms.match_nll=null", "model.camera_head.match_motion=null"]
  - name: dense_weight_1
    label: "dense depth terms at weight 1 (not 30)"
    overrides: ["loss.terms.dense_depth.weight=1.0", "loss.terms.dense_depth_images.weight=1.0"]
  - {name: lr_5e-4, label: "peak LR 5e-4 (not 1e-3)", overrides: ["train.lr=5.0e-4"]}
  - {name: match_weight_1, label: "match_nll at weight 1 (not 3)", overrides: ["loss.terms.match_nll.weight=1.0"]}
  # the query mix: the depth term's cost shows at 400 steps; the moving-query share's flow gain
  # only at the 30-minute budget (docs/small_scale.md has both tables)
  - name: dynamic_half
    label: "1/2 of the queries on moving tracks (not 3/4)"
    overrides: ["data.train.datasets.synthetic.dynamic_query_fraction=0.5"]
  - name: query_depth_term
    label: "+ the paper's depth term on the dataset's queries"
    overrides: ["loss.terms.depth={name: depth, weight: 1.0}"]
  - name: paper_tiny
    label: "none (paper-faithful tiny, old quickstart)"
    overrides: ["model.backbone={name: tiny_vit, embed_dim: 64, depth: 8, num_heads: 4, patch_size: 14, out_layers: [1, 3, 5, 7]}",
                "model.pyramid.factors=[4,2,1,1]", "model.dense_heads.depth=null", "loss.terms.dense_depth=null",
                "model.heads.depth={name: depth, input: qs}", "loss.terms.dense_depth_images=null",
                "data.train.depth_images.num=0", "loss.terms.depth_uniform=null", "train.uniform_depth_queries=0",
                "model.query_position=true", "model.matcher=null", "loss.terms.match_nll=null",
                "model.camera_head.match_motion=null", "model.camera_head.fov_prior=null", "loss.terms.camera.robust=l1",
                "model.heads.corr={name: mlp, input: qc, out_channels: 2, activation: identity}", "train.lr=5.0e-4",
                "data.train.datasets.synthetic.dynamic_query_fraction=0.5", "loss.terms.depth={name: depth, weight: 1.0}"]
seeds: [2024, 12024]
budget_minutes: 30            # a safety cap only: max_steps ends every run
eval: {num_clips: 6, num_views: 4, height: 112, width: 112, num_tracks: 256, max_targets: 64, depth_stride: 2, object_speed: [0.15, 0.4]}
metrics: [depth_pearson, depth_abs_rel, corr_px_median, flow_cos_t1, flow_epe_t1_unaligned, dyn_point_epe]
labels: {depth_pearson: depth r, depth_abs_rel: depth AbsRel, corr_px_median: corr px, flow_cos_t1: flow cos t>=1,
         flow_epe_t1_unaligned: flow EPE t>=1 unal. (m), dyn_point_epe: dyn point EPE (m)}
slurm: {nodes: 1, gpus_per_node: 1, timeout_min: 240, partition: null, cpus_per_task: 8}
