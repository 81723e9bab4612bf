# rosejax package defaults. A user config names only what it changes, and may start with
#   inherit_from: other.yaml        (a path relative to the file that names it)
# Command lines override single values: --set tracking.tau_sil=0.8 --set data.size=[320,240]
# Pixel quantities (keyframes.flow_px) are for a 320-pixel-wide image and scale with data.size.
data:
  size: [320, 240]        # working resolution [width, height]; outputs are at the input resolution
  fps: null               # image folders / frame-index timestamps: frames per second (null: 30)
  calibration: auto       # auto: calibration file if present, else self-calibrated; none: always self-calibrate; published; or a path
  max_diff: 0.02          # s, depth / GT association to RGB frames
prior:
  depth: flow             # flow: two-view triangulation (monocular); sensor: the dataset's depth (RGB-D); files: SEQ/depth_prior
init:
  calib_frames: 60        # frames at the start used to self-calibrate the focal length
  calib_max_width: 640    # self-calibration runs at min(native, this) width
  max_gap: 200            # the initialisation pair is searched within this many frames (slow starts: M3DGR needs 73)
flow:
  preset: medium          # OpenCV DIS preset: ultrafast, fast, medium
keyframes:
  flow_px: 10.0           # new keyframe when the median flow from the last one exceeds this
  max_gap: 30             # ... or after this many frames
  ring_size: 8            # keyframes kept in the state for mapping (newest + random older ones)
tracking:
  every_frame: false      # photometric tracking of every frame (else: keyframes and PnP failures; see README)
  levels: [2]             # pyramid downsampling factors, coarse to fine (e.g. [2, 1])
  iters: [10]             # Adam iterations per level (upper bounds: early stop on small updates)
  lr_rotation: 0.001
  lr_translation: 0.001
  lr_exposure: 0.01
  tau_sil: 0.9
  w_color: 0.9
  w_depth: 0.1
  w_sem: 0.0
  tol: 1.0e-5
mapping:
  iters: 30               # Adam iterations per keyframe
  init_iters: 150         # ... on the first keyframe
  seed_stride: 2          # at most one new Gaussian per 2x2 pixels
  densify_tau: 0.5
  densify_depth_ratio: 0.8
  seed_min_confidence: 0.2
  newest_fraction: 0.5
  lr_means: 0.0002
  lr_log_scales: 0.005
  lr_quats: 0.001
  lr_opacity_logits: 0.05
  lr_colors: 0.005
  lr_features: 0.001
  w_depth: 0.2
  prune_opacity: 0.005
  prune_relative_size: 0.2
ba:
  enabled: true           # final bundle adjustment of the keyframe poses on flow tracks
  with_depth_prior: false # also in RGB-D / depth-prior mode (it ignores the depth: worse there)
  span: 3                 # each keyframe is matched to the next 3 (direct flows)
  focal: false            # also refine f (self-calibrated only); on teddy it moved f from -0.7 % to +5.2 %
refine:
  iters: 150              # photometric refinement iterations over all keyframes (0: off)
  poses: false            # measured on TUM teddy: pose/focal refinement through the renderer
  focal: false            # made ATE and focal worse at this map quality (see the issue note)
  lr_rotation: 0.0002
  lr_translation: 0.0002
  lr_focal: 0.0002
mesh:
  voxel: 0.02             # TSDF voxel as a fraction of the median keyframe depth
  enabled: true
