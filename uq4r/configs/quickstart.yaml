# `uq4r quickstart`: the tiny model with the small-scale recipe (docs/small_scale.md).
# Each change below is a registered component or a config value, measured leave-one-out by
# `uq4r sweep uq4r/configs/ablations/small_scale_recipe.yaml`; paper-scale configs keep
# base.yaml's values.
_base_: uq4r_tiny
name: quickstart
model:
  backbone:                     # conv stem (strides 2/4/8) + ViT on stride-8 tokens + top-down path
    name: hybrid_vit
    stem_dims: [24, 32, 64]
    embed_dim: 64
    depth: 6
    num_heads: 4
    out_dim: 64
  pyramid: {factors: [1, 1, 1, 1]}  # the hybrid backbone returns strides 2/4/8/8 already
  query_position: false         # no Fourier uv on q_s: it made "image centre = near" the cheapest depth fit
  dense_heads:
    depth: {name: dense_depth}  # per-pixel depth on the stride-2 level, supervised on every pixel
  heads:
    depth: {name: depth_from_dense, input: qs_dense}  # query depth = the dense map at (uv, s) + a q_s residual
    corr: {name: corr_from_match, input: qc_match}    # correspondence = the matcher's soft-argmax + a q_c residual
  # soft-argmax matching of the source feature in view t's stride-4 level, +-4 level px around uv; its
  # update joins q_c. The paper's corr head (an MLP on q_c) did not beat "no 2D motion" at this scale.
  matcher: {name: global_match, level: 1, window: 4}
  # model.refiner {name: local_correlation} is not part of it: no gain in the leave-one-out sweep
  camera_head:
    # the matcher's view-0 -> view-t displacement field, within its own +-4-cell window, pooled 4 x 4, into the
    # camera token and read out linearly as each view's pose change; the camera loss stops at the matcher's keys.
    # Without it the head outputs one constant pose (docs/cameras.md)
    match_motion: {grid: 4, hidden: 128, window: 4, readout: true, detach: true}
    fov_prior: [60.0, 30.0]     # FoV = 60 deg + 30 deg * tanh(raw): relu's horizontal FoV died at 0 (docs/cameras.md)
    # each clip's poses are exp(k xi) for one rate xi read from the images: per-view poses were right on average
    # but uneven (orbit ATE 0.069 -> 0.003 at 8 minutes, docs/cameras.md)
    motion_prior: constant_velocity
loss:
  terms:
    # no depth term on the dataset's queries (3/4 of them on moving objects, below): query depth is
    # supervised on uniform pixels and on the dense map only. With it, depth r fell 0.844 -> 0.807 at
    # 30 minutes when the queries moved onto objects; without it 0.866 (docs/small_scale.md)
    depth: null
    flow_direction: {weight: 10.0}
    depth_uniform: {name: depth_silog, queries: uniform, weight: 1.0}  # scale-invariant log depth on uniform pixels
    # ... and on every pixel of the dense map, at weight 30: at weight 1 its gradient on the backbone was
    # 10-50x smaller than the point / flow terms' (diag/grad_norm), so AdamW's shared steps followed them
    dense_depth: {name: dense_depth_silog, weight: 30.0}
    # cross-entropy of the match at the true cell; weight 3 (with the LR below): corr 3.07 -> 2.59 px and
    # flow cos 0.56 -> 0.61 at 400 steps for depth r 0.63 -> 0.60 (ablations/learning_rate.yaml)
    match_nll: {name: match_nll, weight: 3.0}
    dense_depth_images: {name: dense_depth_silog, queries: images, weight: 30.0}  # ... on data.train.depth_images
    # Huber (not L1) on the clip-normalized relative poses: with half the clips not translating and half not
    # rotating, L1's optimum (the conditional median) is "no motion" (docs/cameras.md). Delta 0.2, not 0.05:
    # an orbit's 8-12 deg pairs (quaternion errors ~0.1) fell in the L1 zone, and the head read a third of
    # their rotation; 8 minutes: orbit AUC@30 0.10 -> 0.27, dolly 0.08 -> 0.18 (docs/cameras.md)
    camera: {robust: huber, huber_delta: 0.2}
data:
  train:
    datasets:
      # Generator regime: objects 3.5x faster than the generator's default (0.04-0.12 m/frame),
      # so that their motion is visible to a model of this size: median 7.7 px of object motion per
      # frame at 112 px (2.3 px at the default speed; 30 generator clips, docs/small_scale.md).
      # The held-out clips of quickstart follow it; the default-speed figures are in README.
      # 3/4 of each clip's queries on moving tracks (uq4r_tiny: 1/2): flow learns from more moving
      # queries per step; 30-minute flow EPE 0.62x -> 0.57-0.58x zero motion (docs/small_scale.md)
      synthetic: {object_speed: [0.15, 0.4], dynamic_query_fraction: 0.75}
    # single views of other scenes per step for the dense depth loss: scene diversity per step
    # (ablations/depth_images.yaml); one view has no motion, so no object_speed; seeds apart from the clips'
    depth_images:
      num: 4
      dataset: {name: synthetic, num_clips: 100000, num_views: 1, height: 112, width: 112, num_queries: 16, seed: 3000000}
train:
  # peak LR 1e-3 (uq4r_tiny: 5e-4): at 400 steps depth r 0.52 -> 0.63, corr 3.51 -> 3.07 px, flow unchanged;
  # 2e-3 costs flow (cos 0.51); ablations/learning_rate.yaml
  lr: 1.0e-3
  uniform_depth_queries: 1024   # pixel-centre depth queries per clip, spread over every view
  grad_norm_every: 100          # per-term gradient norms on the backbone in the logs
