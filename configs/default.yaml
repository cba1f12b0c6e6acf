# mgslam defaults. Every key a user config or --set override names must exist here.
# Dataset presets (tum.yaml, euroc.yaml, ...) override a few of these.

data:
  width: 640            # input resolution after resizing (the paper's 640x480)
  height: 480
  stride: 1             # use every k-th frame
  max_frames: 0         # 0: all frames

frontend:
  patches_per_frame: 96     # DPVO default
  patch_size: 3
  optimization_window: 10   # frames whose poses the front-end window optimizes
  removal_window: 22        # DPVO removal window
  patch_lifetime: 13        # frames a patch is connected forward
  keyframe_threshold: 15.0  # px mean flow below which a frame is dropped
  motion_damping: 0.5       # damped linear motion model
  init_frames: 8            # frames collected before initialization
  init_min_parallax: 8.0    # px median flow needed to initialize
  iterations: 2             # flow/optimization rounds per frame
  sampler: random           # random | render
  border: 8                 # px margin kept free of patch centres

flow:
  kind: lk                  # lk | learned | dpvo
  weights: ""               # checkpoint for learned/dpvo
  lk_window: 15             # Lucas-Kanade window (px) of the host-to-target refinement
  lk_levels: 1              # pyramid levels of the refinement (coarse alignment uses 3)
  fb_threshold: 1.0         # px forward-backward error at which confidence halves
  photo_threshold: 20.0     # grey levels of patch error at which confidence halves

backend:
  kind: isam2               # isam2 | batch
  huber: 1.5                # px; 0 disables the robust loss
  relinearize_threshold: 0.01         # pose tangent change that triggers relinearization
  depth_relinearize_threshold: 0.01   # the same for inverse depths
  relinearize_skip: 10
  pose_prior_sigma: 1.0e-4
  scale_prior_sigma: 1.0e-3
  depth_prior_sigma: 2.0    # weak prior on each inverse depth (keeps unobserved patches bounded)

loop:
  enabled: true
  clip_model: ViT-B-32
  clip_pretrained: laion2b_s34b_b79k
  tau_sim: 0.9
  tau_flow: 40.0
  r_recent: 30
  min_inliers: 30

mapping:
  enabled: true
  window: 7
  iterations: 30
  final_iterations: 300
  ssim_weight: 0.2
  scale_threshold: 0.05
  scale_weight: 1.0
  prune_opacity: 0.005

run:
  seed: 0
  threads: 0                # 0: torch/numpy defaults
