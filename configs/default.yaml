# mgslam defaults. Every key a user config or --set override names must exist here.
# Dataset presets (tum.yaml, euroc.yaml, ...) override a few of these.

data:
  width: 640            # input resolution after resizing (the paper's 640x480)
  height: 480
  stride: 1             # use every k-th frame
  max_frames: 0         # 0: all frames
  max_skipped: 0.5      # the run ends (one line) once more than this share of frames could
                        # not be read whole (each is skipped and listed in summary.json)

frontend:
  patches_per_frame: 96     # DPVO default
  optimization_window: 10   # frames whose poses the front-end window optimizes
  patch_lifetime: 13        # frames a patch is connected forward
  reference_rate: 0.0       # >0: Hz the two counts above are for; faster video scales them up to
                            # span the same time (15: fr1/rpy at 31 Hz 21 and 27). Off: synthetic
                            # 20-31 Hz renders gain 20-45 % with 15, real fr1/rpy does not (seeds
                            # 0-19 no loop 4.33 / 4.27 cm, seeds 0-7 with loops 3.23 / 3.47) and
                            # tracks at 0.6 of the frame rate
  backward_frames: 0        # previous frames each new frame's patches are measured into (DPVO's backward edges)
  keyframe_threshold: 25.0  # px mean flow below which a frame is dropped (DPVO: 15 at 1/4 res)
  keyframe_rotation_weight: 1.0  # share of the whole flow in that motion, the rest translation-only (DPVO: 0.5)
  motion_damping: 0.5       # damped linear motion model
  init_frames: 8            # the two-view start waits up to 4x this many frames, then slides on
  init_min_parallax: 8.0    # px median flow needed to initialize
  iterations: 1             # flow/optimization rounds per frame (2: +60 % time, no better)
  relocalize_after: 3       # lost frames in a row before tracking starts a new segment
  coarse_patches: 192       # patches aligned frame to frame to locate each new frame (PnP)
  min_pnp_inliers: 20       # fewer PnP inliers than this and the frame is lost
  sampler: random           # random | render | auto (render where mapping is on)
  border: 8                 # px margin kept free of patch centres
  max_edge_rotation: 0.0    # degrees a target camera may be turned from a patch's host for an edge (0: any)

flow:
  # learned (LK + the shipped head) against lk, back to back (docs/results/flow-lk-learned.json,
  # --no-loop --no-map, seeds 0-4): lower median ATE on every sequence, the held-out rooms
  # loop40 2.04 / 3.37 and line41 0.52 / 0.60 cm, kitti_clip1 3.06 / 4.98, kitti_clip2 11.90 /
  # 16.12, fr1/rpy 4.33 / 4.51; 0.97 of lk's frame rate; the three-lap loop with loop closure
  # 0.45 against 0.64 cm
  kind: learned             # lk | learned (LK + the shipped head) | dpvo
  weights: ""               # checkpoint for learned/dpvo (learned: default the shipped head)
  head: lk_head             # learned: shipped LK-head weights by name (patchnet: the network)
  head_sigma: 0.5           # px; LK-head weight per axis p * s^2 / (s^2 + variance)
  head_2d: false            # LK-head: per-axis weights into the factors (scalar measured better)
  lk_window: 13             # Lucas-Kanade window (px) of the host-to-target refinement
  lk_levels: 1              # pyramid levels of the refinement (coarse alignment uses 3)
  fb_threshold: 1.0         # px forward-backward error at which confidence halves
  photo_threshold: 20.0     # grey levels of patch error at which confidence halves

backend:
  kind: isam2               # isam2 | batch
  huber: 1.5                # px at 640 px width, scaled with it (1024: 2.4); 0 disables the robust loss
                            # (unscaled 1.5 px on KITTI at 1024 px: kitti_clip2 36 cm, kitti_clip1 5.4 cm
                            # against 25 and 3.5 cm, medians of seeds 0-3, --no-map --no-loop)
  relinearize_threshold: 0.05         # pose change (rad, map units) that relinearizes a batch
  depth_relinearize_threshold: 0.05   # the same for inverse depths
  loop_relinearize_threshold: 0.2     # relative-pose change that does so after a loop closure
  relinearize_skip: 10
  pose_prior_sigma: 1.0e-4
  scale_prior_sigma: 1.0e-3
  depth_prior_sigma: 2.0    # weak prior on each inverse depth (keeps unobserved patches bounded)

loop:
  enabled: true
  descriptor: clip          # clip | gradient (weight-free orientation histograms; the fallback)
  clip_model: ViT-B-32
  clip_pretrained: laion2b_s34b_b79k   # open_clip tag or a local checkpoint file
  tau_sim: 0.9              # cosine similarity of CLIP embeddings for a candidate
  tau_sim_fallback: 0.7     # the same for the gradient descriptor
  tau_flow: 80.0            # px (at 640 px width, scaled with it): median flow of a candidate
  r_recent: 30              # keyframes just before the new one that are never candidates
  min_inliers: 30           # essential-matrix RANSAC inliers (pycolmap) to accept a loop
  max_error: 2.0            # px (at 640 px width): RANSAC / Sampson threshold
  max_candidates: 3         # best candidates verified per keyframe
  cooldown: 3               # keyframes after a verified loop that are not searched
  max_loops: 3              # verified candidates of a keyframe that become loop batches
  remeasure_edges: 6000     # after a loop: frozen edges measured anew at the corrected poses (0: none)
  remeasure_threshold: 1.5  # px a frozen batch's reprojection must move to be measured anew
  batch_size: 8             # keyframes embedded together
  iterations: 1             # relinearize-and-solve rounds of the global optimization per loop

mapping:
  enabled: true
  window: 7
  iterations: 3             # window training steps per keyframe (CPU: each step renders once)
  final_iterations: 100     # refinement steps over all keyframes after tracking (final_seconds 0)
  ssim_weight: 0.2
  scale_threshold: 0.05      # scales above this (x median scene depth) get the L2 penalty
  scale_weight: 1.0
  prune_opacity: 0.005
  # learning rates: 3x SplaTAM's for quaternions and opacities; means (relative to the median
  # scene depth) and colours 12-15x SplaTAM's, scales 30x, since a CPU affords far fewer steps
  # (synthetic loop, 100-150 final steps at 1/2 resolution: 3x the former 4-5x rates +1.2 dB
  # non-keyframe PSNR, 5x +0.1 dB more)
  lr_means: 6.0e-4
  lr_quats: 0.003
  lr_scales: 0.03
  lr_opacity: 0.15
  lr_colours: 0.03
  train_downscale: 4        # window training renders at 1/k resolution (CPU time)
  final_seconds: 28.0       # final refinement budget in seconds (0: final_iterations steps)
  final_downscale: 2        # coarse phase of the final refinement at 1/k resolution ...
  final_fine_fraction: 0.2  # ... then this last fraction of the budget at full resolution (on
                            # the C++ compositor, dense, 150 frames: 25.46 / 25.48 dB against
                            # 25.16 / 24.67 with 0, back to back)
  final_lr_start: 2.0       # the final refinement's learning rates decay exponentially from
  final_lr_end: 0.5         # ... these multiples of the lr_* above (built-in loop, 150 frames,
                            # 150 steps: +0.8 dB non-keyframe PSNR against constant rates)
  mode: dense               # paper: Gaussians from the keyframes' patches only; dense: + grid seeds
  seed_stride: 8            # px grid of extra Gaussians where the map renders badly (0: patches only)
  seed_downscale: 8         # ... judged by one render at 1/k resolution per keyframe
  seed_alpha: 0.9           # ... i.e. where rendered alpha is below this
  seed_error: 0.25          # ... or the mean L1 colour error is above this (gross errors only)
  seed_depth_ratio: 0.0     # >0: seed depths linear between patches only where their depths
                            # differ less than this ratio, else nearest (0: always linear;
                            # 1.25 measured no better on the synthetic loop)
  sampler_cells_x: 8        # render-guided sampling: grid cells across the image
  sampler_cells_y: 6
  sampler_radius: 8         # px suppressed around each chosen centre
  sampler_downscale: 8      # the sampler renders at 1/k resolution (one render a frame)
  threads: 1                # torch threads of the mapper's training on a CPU (0: torch's default;
                            # 2 beside the tracker on 2 cores: ~10x slower steps, threads spin)
  final_threads: 0          # torch threads of the final refinement on a CPU, which runs after
                            # tracking (0: torch's default, every core; 1 on 2 cores: 1.5x the
                            # time a step at 1/2 resolution)

run:
  seed: 0
  threads: 0                # 0: torch/numpy defaults
  device: auto              # auto | cpu | cuda: mapper, rasterizer and patch network (auto: CUDA if present)
