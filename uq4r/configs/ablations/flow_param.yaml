# Paper ablation table, block "Flow parameterization": Cartesian vector (dx, dy, dz) vs
# direction + magnitude (the reference), scored by WorldTrack flow tau@0.1 m (up) and flow EPE (down).
#
# Default: tiny scale on the synthetic generator, sized for 2 CPU cores (2 variants x 3 seeds,
# each ~4-5 min of training + ~15 s of evaluation, sequential):
#     uq4r sweep uq4r/configs/ablations/flow_param.yaml
# Paper scale (75k iterations, one GPU, batch 1, 504 px, DA3-Giant; "matched half-schedule" of
# the supplementary) -- a GPU user passes:
#     uq4r sweep uq4r/configs/ablations/flow_param.yaml sweep.base=base sweep.overrides=[train.max_steps=75000] \
#         sweep.seeds=[2024] sweep.budget_minutes=null sweep.eval.num_clips=32 sweep.eval.num_views=8 \
#         sweep.eval.height=504 sweep.eval.width=504 [--executor slurm]
# (add your real training datasets with data.train.* overrides; the synthetic generator is the default).
name: flow_param
base: quickstart            # the tiny model with the small-scale recipe (docs/small_scale.md)
overrides:                  # tiny scale: applied to every variant
  - model.backbone.depth=4
  - model.decoder.num_blocks=2
  - data.train.datasets.synthetic.height=56
  - data.train.datasets.synthetic.width=56
  - data.train.datasets.synthetic.num_views=3
  - data.train.datasets.synthetic.num_queries=256
  - train.max_steps=400
  - train.warmup_steps=40
  - train.checkpoint_every=50
  - train.log_every=10
axes:
  flow:
    cartesian: [model.heads.flow.param.name=cartesian]
    dir_mag: []             # reference: base.yaml's dir_mag head
# Training streams are a pure function of (seed + step): seeds 10k apart never share a sample.
seeds: [2024, 12024, 22024]
budget_minutes: 15          # safety cap per run: max_steps (~3.5 min on 2 idle cores) must end training, else variants differ in steps
eval: {num_clips: 4, num_views: 4, height: 56, width: 56, num_tracks: 256, max_targets: 64}
metrics: [flow_tau, flow_epe, flow_tau_t1, flow_epe_t1]  # tau@0.1 m (fraction), EPE in metres after median scale
labels: {cartesian: "Cartesian vector (dx, dy, dz)", dir_mag: Direction + magnitude (ref.), flow_tau: Flow tau, flow_epe: Flow EPE, flow_tau_t1: Flow tau (t>=1), flow_epe_t1: Flow EPE (t>=1)}
slurm: {nodes: 1, gpus_per_node: 1, timeout_min: 1440, partition: null, cpus_per_task: 8}
