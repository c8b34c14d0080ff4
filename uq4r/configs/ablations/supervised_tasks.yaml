# Paper ablation table, block "Supervised tasks": dynamic points + scene flow only, then
# + 2D correspondence, then + local depth (the reference), scored on dynamic points
# (APD up, EPE down; the paper's "Point tau" has no counterpart in uq4r.eval yet, so the
# all-points APD / EPE stand beside them). The camera loss stays on in every row.
#
# Default: tiny scale on the synthetic generator (3 variants x 2 seeds, ~4-5 min each on 2 CPU cores):
#     uq4r sweep uq4r/configs/ablations/supervised_tasks.yaml
# Paper scale (75k iterations on one GPU, 504 px, DA3-Giant) -- a GPU user passes:
#     uq4r sweep uq4r/configs/ablations/supervised_tasks.yaml sweep.base=base \
#         sweep.overrides=[train.max_steps=75000] sweep.seeds=[2024] sweep.budget_minutes=null \
#         sweep.eval.num_clips=32 sweep.eval.num_views=8 sweep.eval.height=504 sweep.eval.width=504
name: supervised_tasks
base: quickstart
overrides:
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
  # the paper's depth term (the "local depth" this block toggles) and query mix: quickstart drops
  # the term and puts 3/4 of the queries on moving tracks (docs/small_scale.md)
  - "loss.terms.depth={name: depth, weight: 1.0}"
  - data.train.datasets.synthetic.dynamic_query_fraction=0.5
variants:
  - name: points_flow
    label: Dynamic points + scene flow
    overrides: [loss.terms.correspondence.weight=0.0, loss.terms.depth.weight=0.0]
  - name: plus_corr
    label: + 2D correspondence
    overrides: [loss.terms.depth.weight=0.0]
  - name: plus_depth
    label: + local depth (ref.)
    overrides: []
seeds: [2024, 12024]
budget_minutes: 15          # safety cap per run: max_steps (~3.5 min on 2 idle cores) must end training, else variants differ in steps
eval: {num_clips: 4, num_views: 4, height: 56, width: 56, num_tracks: 256, max_targets: 64}
metrics: [dyn_point_apd, dyn_point_epe, point_apd, point_epe]
labels: {dyn_point_apd: APD (dyn.), dyn_point_epe: Point EPE (dyn.), point_apd: APD (all), point_epe: Point EPE (all)}
slurm: {nodes: 1, gpus_per_node: 1, timeout_min: 1440, partition: null, cpus_per_task: 8}
