# rosejax package defaults. A user config names only what it changes, and may start with
#   inherit_from: other.yaml        (a path relative to the file that names it)
# Command lines override single values: --set tracking.tau_sil=0.8 --set data.size=[320,240]
data:
  size: [320, 240]        # working resolution [width, height]; outputs are at the input resolution
  fps: null               # image folders / frame-index timestamps: frames per second (null: 30)
  calibration: auto       # auto: calibration file if present, else estimated; published; or a path
  max_diff: 0.02          # s, depth / GT association to RGB frames
prior:
  depth: flow             # flow: two-view triangulation; sensor: the dataset's depth (RGB-D mode); files: SEQ/depth_prior
tracking:
  levels: [2, 1]
  iters: [40, 60]
  lr_rotation: 0.002
  lr_translation: 0.002
  lr_exposure: 0.01
  tau_sil: 0.9
  w_color: 0.9
  w_depth: 0.1
  w_sem: 0.0
  tol: 1.0e-5
mapping:
  lr_means: 0.0002
  lr_log_scales: 0.005
  lr_quats: 0.001
  lr_opacity_logits: 0.05
  lr_colors: 0.005
  lr_features: 0.001
  w_depth: 0.2
  prune_opacity: 0.005
  prune_relative_size: 0.2
