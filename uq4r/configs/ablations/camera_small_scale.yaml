# Cameras at CPU scale: what the camera head needs to learn translation and rotation at the
# quickstart's scale (docs/cameras.md). Rows name every
# camera-related key they change, so they hold whatever the quickstart recipe ships.
#
#     uq4r sweep uq4r/configs/ablations/camera_small_scale.yaml --max-parallel 2
#
# Equal steps (the wall clock is only a cap). Held-out clips mix the four camera motions; the
# camera keys come pooled and per motion kind ("<key>|<kind>"). Paper-scale configs are not
# affected: every change is a config value.
name: camera_small_scale
base: quickstart
overrides:
  - train.max_steps=300
  - train.warmup_steps=30
  - train.checkpoint_every=300
variants:
  # the last stop's rows (docs/cameras.md, "Last stop"): global match_motion, no readout, relu FoV
  - name: head
    label: "camera token only, L1 (the quickstart camera head before this round; VGGT's head and the paper's loss)"
    overrides: ["model.camera_head.motion_prior=null", "model.camera_head.match_motion=null", "model.camera_head.fov_prior=null", "loss.terms.camera.robust=l1"]
  - name: match_motion
    label: "+ the matcher's view-0 -> view-t displacement field (global match) in the camera token"
    overrides: ["model.camera_head.motion_prior=null", "model.camera_head.match_motion={grid: 8, hidden: 128, window: null, readout: false, detach: false}",
                "model.camera_head.fov_prior=null", "loss.terms.camera.robust=l1"]
  - name: huber
    label: "camera token only, Huber pose loss (delta 0.05)"
    overrides: ["model.camera_head.motion_prior=null", "model.camera_head.match_motion=null", "model.camera_head.fov_prior=null",
                "loss.terms.camera.robust=huber", "loss.terms.camera.huber_delta=0.05"]
  - name: match_motion_huber
    label: "match_motion (global) + Huber pose loss (delta 0.05)"
    overrides: ["model.camera_head.motion_prior=null", "model.camera_head.match_motion={grid: 8, hidden: 128, window: null, readout: false, detach: false}",
                "model.camera_head.fov_prior=null", "loss.terms.camera.robust=huber", "loss.terms.camera.huber_delta=0.05"]
  - name: match_motion_huber_t10
    label: "match_motion (global) + Huber + translation at weight 10 (as rotation's)"
    overrides: ["model.camera_head.motion_prior=null", "model.camera_head.match_motion={grid: 8, hidden: 128, window: null, readout: false, detach: false}",
                "model.camera_head.fov_prior=null", "loss.terms.camera.robust=huber", "loss.terms.camera.huber_delta=0.05",
                "loss.terms.camera.translation_weight=10.0"]
  - name: fov_exp
    label: "camera token only, L1, FoV activation exp (not relu: the relu's horizontal FoV dies at 0)"
    overrides: ["model.camera_head.motion_prior=null", "model.camera_head.match_motion=null", "model.camera_head.fov_prior=null", "loss.terms.camera.robust=l1",
                "model.camera_head.fl_act=exp"]
  - name: orbit_only
    label: "camera token only, L1, every training clip an orbit (rotation and translation in every clip)"
    overrides: ["model.camera_head.motion_prior=null", "model.camera_head.match_motion=null", "model.camera_head.fov_prior=null", "loss.terms.camera.robust=l1",
                "data.train.datasets.synthetic.camera_motion=orbit"]
  # this round (docs/cameras.md, "This round"): the displacement field inside the matcher's window (+-4 cells),
  # pooled 4 x 4, in the camera token and read out linearly as a pose change; the loss stops at the matcher's keys
  - name: readout_l1
    label: "windowed match_motion + direct pose readout, the paper's L1, relu FoV"
    overrides: ["model.camera_head.motion_prior=null", "model.camera_head.match_motion={grid: 4, hidden: 128, window: 4, readout: true, detach: true}",
                "model.camera_head.fov_prior=null", "loss.terms.camera.robust=l1"]
  - name: readout_huber
    label: "windowed match_motion + direct pose readout, Huber pose loss (delta 0.05), relu FoV"
    overrides: ["model.camera_head.motion_prior=null", "model.camera_head.match_motion={grid: 4, hidden: 128, window: 4, readout: true, detach: true}",
                "model.camera_head.fov_prior=null", "loss.terms.camera.robust=huber", "loss.terms.camera.huber_delta=0.05"]
  - name: readout_pixels
    label: "windowed match_motion + direct pose readout, pose loss in pixels only (weight 0.1), relu FoV"
    overrides: ["model.camera_head.motion_prior=null", "model.camera_head.match_motion={grid: 4, hidden: 128, window: 4, readout: true, detach: true}",
                "model.camera_head.fov_prior=null", "loss.terms.camera.robust=l1",
                "loss.terms.camera.translation_weight=0.0", "loss.terms.camera.rotation_weight=0.0",
                "loss.terms.camera.pixel_weight=0.1"]
  - name: readout_huber_t10
    label: "windowed match_motion + readout, Huber, translation at weight 10, relu FoV"
    overrides: ["model.camera_head.motion_prior=null", "model.camera_head.match_motion={grid: 4, hidden: 128, window: 4, readout: true, detach: true}",
                "model.camera_head.fov_prior=null", "loss.terms.camera.robust=huber", "loss.terms.camera.huber_delta=0.05",
                "loss.terms.camera.translation_weight=10.0"]
  - name: readout_huber_fovprior
    label: "windowed match_motion + readout, Huber, FoV = 60 + 30 tanh(raw) deg (the quickstart default of the last round)"
    overrides: ["model.camera_head.motion_prior=null", "model.camera_head.match_motion={grid: 4, hidden: 128, window: 4, readout: true, detach: true}",
                "model.camera_head.fov_prior=[60.0, 30.0]", "loss.terms.camera.robust=huber",
                "loss.terms.camera.huber_delta=0.05"]
  - name: readout_l1_fovprior
    label: "windowed match_motion + readout, the paper's L1, FoV = 60 + 30 tanh(raw) deg"
    overrides: ["model.camera_head.motion_prior=null", "model.camera_head.match_motion={grid: 4, hidden: 128, window: 4, readout: true, detach: true}",
                "model.camera_head.fov_prior=[60.0, 30.0]", "loss.terms.camera.robust=l1"]
  # the next round (docs/cameras.md, "One constant rate per clip"): every step's poses projected onto exp(k xi)
  - name: constant_rate
    label: "readout, Huber, FoV prior, poses of one constant rate per clip (the quickstart default now)"
    overrides: ["model.camera_head.motion_prior=constant_velocity",
                "model.camera_head.match_motion={grid: 4, hidden: 128, window: 4, readout: true, detach: true}",
                "model.camera_head.fov_prior=[60.0, 30.0]", "loss.terms.camera.robust=huber",
                "loss.terms.camera.huber_delta=0.05"]
  - name: constant_rate_direction
    label: "constant rate + a scale-free translation-direction part at weight 0.1"
    overrides: ["model.camera_head.motion_prior=constant_velocity",
                "model.camera_head.match_motion={grid: 4, hidden: 128, window: 4, readout: true, detach: true}",
                "model.camera_head.fov_prior=[60.0, 30.0]", "loss.terms.camera.robust=huber",
                "loss.terms.camera.huber_delta=0.05", "loss.terms.camera.direction_weight=0.1"]
  - name: constant_rate_grid8
    label: "constant rate, the field pooled 8 x 8 (192 readout inputs in place of 48)"
    overrides: ["model.camera_head.motion_prior=constant_velocity",
                "model.camera_head.match_motion={grid: 8, hidden: 128, window: 4, readout: true, detach: true}",
                "model.camera_head.fov_prior=[60.0, 30.0]", "loss.terms.camera.robust=huber",
                "loss.terms.camera.huber_delta=0.05"]
  # the round after (docs/cameras.md, "A cleaner field, a wider loss, more dolly"): each changes one thing of constant_rate
  - name: constant_rate_symmetric
    label: "constant rate, the field averaged with view t matched back in view 0 (no pull of the border inwards)"
    overrides: ["model.camera_head.motion_prior=constant_velocity",
                "model.camera_head.match_motion={grid: 4, hidden: 128, window: 4, readout: true, detach: true, symmetric: true}",
                "model.camera_head.fov_prior=[60.0, 30.0]", "loss.terms.camera.robust=huber",
                "loss.terms.camera.huber_delta=0.05"]
  - name: constant_rate_median
    label: "constant rate, the field pooled by the median (moving objects under half a region leave it)"
    overrides: ["model.camera_head.motion_prior=constant_velocity",
                "model.camera_head.match_motion={grid: 4, hidden: 128, window: 4, readout: true, detach: true, pool: median}",
                "model.camera_head.fov_prior=[60.0, 30.0]", "loss.terms.camera.robust=huber",
                "loss.terms.camera.huber_delta=0.05"]
  - name: constant_rate_symmetric_median
    label: "constant rate, symmetric field pooled by the median"
    overrides: ["model.camera_head.motion_prior=constant_velocity",
                "model.camera_head.match_motion={grid: 4, hidden: 128, window: 4, readout: true, detach: true, symmetric: true, pool: median}",
                "model.camera_head.fov_prior=[60.0, 30.0]", "loss.terms.camera.robust=huber",
                "loss.terms.camera.huber_delta=0.05"]
  - name: constant_rate_fast_dolly
    label: "constant rate, training dollies 1-3x faster (0.04-0.3 m per view; the held-out clips keep 0.04-0.1)"
    overrides: ["model.camera_head.motion_prior=constant_velocity",
                "model.camera_head.match_motion={grid: 4, hidden: 128, window: 4, readout: true, detach: true}",
                "model.camera_head.fov_prior=[60.0, 30.0]", "loss.terms.camera.robust=huber",
                "loss.terms.camera.huber_delta=0.05", "data.train.datasets.synthetic.camera_speed={dolly: [1.0, 3.0]}"]
  - name: constant_rate_delta02
    label: "constant rate, Huber delta 0.2 (a 12 deg pair's quaternion error, 0.1, in the quadratic zone)"
    overrides: ["model.camera_head.motion_prior=constant_velocity",
                "model.camera_head.match_motion={grid: 4, hidden: 128, window: 4, readout: true, detach: true}",
                "model.camera_head.fov_prior=[60.0, 30.0]", "loss.terms.camera.robust=huber",
                "loss.terms.camera.huber_delta=0.2"]
seeds: [2024, 12024]
budget_minutes: 60            # a safety cap only: max_steps ends every run
eval: {num_clips: 12, num_views: 4, height: 112, width: 112, num_tracks: 256, max_targets: 64, depth_stride: 2, object_speed: [0.15, 0.4]}
metrics: [auc@30, ate, rpe_trans, rpe_rot, "auc@30|orbit", "ate|orbit", "rpe_trans|orbit", "rpe_rot|orbit", "auc@30|dolly",
          depth_pearson, corr_px_median]
higher_is_better: [auc@30, "auc@30|orbit", "auc@30|dolly", depth_pearson]
lower_is_better: [ate, rpe_trans, rpe_rot, "ate|orbit", "rpe_trans|orbit", "rpe_rot|orbit", corr_px_median]
labels: {auc@30: AUC@30, ate: ATE, rpe_trans: RPE_t, rpe_rot: RPE_r (deg), "auc@30|orbit": AUC@30 orbit,
         "ate|orbit": ATE orbit, "rpe_trans|orbit": RPE_t orbit, "rpe_rot|orbit": RPE_r orbit, "auc@30|dolly": AUC@30 dolly,
         depth_pearson: depth r, corr_px_median: corr px}
slurm: {nodes: 1, gpus_per_node: 1, timeout_min: 240, partition: null, cpus_per_task: 8}
