# mgslam defaults: every key a config file or --set names must exist here.
# Dataset presets (tum.yaml, euroc.yaml, ...) override a few of these; docs/experiments.md gives
# the measurements behind the values.

data:
  width: 640            # px, frames are resized to width x height (KITTI: fitted inside the box)
  height: 480           # px
  stride: 1             # use every k-th frame
  max_frames: 0         # frames to track at most (0: all)
  max_skipped: 0.5      # the run ends (one line) once more than this share of frames could
                        # not be read whole (each is skipped and listed in summary.json)

frontend:
  patches_per_frame: 96     # patches sampled in each new frame
  optimization_window: 10   # frames whose poses the front-end window optimizes
  patch_lifetime: 13        # frames a patch is measured into after its host frame
  reference_rate: 0.0       # Hz the two frame counts above are meant for; faster video scales
                            # them up to span the same time, at most 4x (0: fixed counts)
  backward_frames: 0        # earlier frames each new frame's patches are also measured into
  keyframe_threshold: 25.0  # px of mean flow (at full resolution) below which a frame is dropped
  keyframe_rotation_weight: 1.0  # share of that flow measured with rotation, the rest without
  motion_damping: 0.5       # damping of the constant-velocity motion model (0-1)
  init_frames: 8            # frames the two-view start looks ahead (up to 4x), then slides on
  init_min_parallax: 8.0    # px of median flow needed to initialize
  iterations: 1             # flow-and-solve rounds per frame
  relocalize_after: 3       # lost frames in a row before tracking starts a new segment
  coarse_patches: 192       # patches aligned frame to frame to locate each new frame (PnP)
  min_pnp_inliers: 20       # PnP inliers below which a frame is lost
  sampler: random           # patch centres: random | render (where the map renders worst) | auto
  border: 8                 # px margin kept free of patch centres
  max_edge_rotation: 0.0    # degrees a target camera may be turned from a patch's host for an
                            # edge between them (0: no limit)
  nonkeyframe_iterations: 3 # Gauss-Newton steps of the final pass that refines each dropped
                            # frame's pose against the final keyframes and depths (0: off)

flow:
  kind: learned             # patch flow: lk | learned (LK refined by the shipped head) | dpvo
  weights: ""               # checkpoint for learned or dpvo ("": the shipped head)
  head: lk_head             # shipped LK-head weights, by name
  head_sigma: 0.5           # px; the head's weight per axis is p * s^2 / (s^2 + variance)
  head_2d: false            # give the factors one weight per image axis instead of one per edge
  lk_window: 13             # px, Lucas-Kanade window of the host-to-target refinement
  lk_levels: 1              # pyramid levels of that refinement (the coarse alignment uses 3)
  fb_threshold: 1.0         # px of forward-backward error at which an edge's confidence halves
  photo_threshold: 20.0     # grey levels of patch error at which an edge's confidence halves

backend:
  kind: isam2               # isam2 (incremental) | batch (Levenberg-Marquardt from scratch)
  huber: 1.5                # px at 640 px width, scaled with the width; 0: no robust loss
  relinearize_threshold: 0.05         # pose change (rad, map units) that relinearizes a batch
  depth_relinearize_threshold: 0.05   # inverse-depth change that relinearizes a batch
  loop_relinearize_threshold: 0.2     # relative-pose change that does so after a loop closure
  relinearize_skip: 10      # iSAM2 updates between its own relinearization checks
  pose_prior_sigma: 1.0e-4  # rad / map units, the gauge prior on the first pose
  scale_prior_sigma: 1.0e-3 # map units, the prior fixing the distance to the second keyframe
  depth_prior_sigma: 2.0    # inverse-depth units, a weak prior that bounds unobserved patches

loop:
  enabled: true             # close loops
  descriptor: clip          # clip | gradient (weight-free orientation histograms)
  clip_model: ViT-B-32      # open_clip model name
  clip_pretrained: laion2b_s34b_b79k   # open_clip tag or a local checkpoint file
  tau_sim: 0.9              # cosine similarity of CLIP embeddings for a candidate
  tau_sim_fallback: 0.7     # the same for the gradient descriptor
  tau_flow: 80.0            # px at 640 px width (scaled): largest median flow of a candidate
  r_recent: 30              # keyframes just before the new one that are never candidates
  min_inliers: 30           # essential-matrix RANSAC inliers (pycolmap) to accept a loop
  max_error: 2.0            # px at 640 px width: RANSAC / Sampson threshold
  max_candidates: 3         # best candidates verified per keyframe
  cooldown: 3               # keyframes after a verified loop that are not searched
  max_loops: 3              # verified candidates of a keyframe that become loop batches
  remeasure_edges: 6000     # frozen edges measured anew at the corrected poses after a loop
  remeasure_threshold: 1.5  # px a frozen batch's reprojection must move to be measured anew
  batch_size: 8             # keyframes embedded together (loops apply a batch later)
  iterations: 1             # relinearize-and-solve rounds of the global optimization per loop

mapping:
  enabled: true             # build the Gaussian map
  window: 7                 # keyframes in the mapper's training window
  iterations: 3             # window training steps per keyframe
  final_iterations: 100     # refinement steps over all keyframes when final_seconds is 0
  ssim_weight: 0.2          # share of SSIM in the photometric loss (the rest L1)
  scale_threshold: 0.05     # Gaussian scale (x median scene depth) above which it is penalized
  scale_weight: 1.0         # weight of that L2 penalty
  prune_opacity: 0.005      # Gaussians below this opacity are removed
  keyframe_overlap: 1.0     # a keyframe joins the mapping window when less than this share of the
                            # last mapping keyframe's patches falls inside it (1: every keyframe)
  keyframe_translation: 0.1 # ... or it moved more than this (x median scene depth) from it
  exposure: none            # per-keyframe affine exposure of the renders: none | image | channel
  exposure_prior: 0.01      # weight of the pull of log-gains and biases towards identity
  lr_exposure: 0.01         # learning rate of the exposures
  refine_poses: false       # refine keyframe poses by the photometric loss (tracker's as prior)
  pose_prior: 0.1           # weight of the pull of corrections (rad; x scene depth) towards zero
  lr_rotation: 2.0e-4       # rad per step of the pose corrections
  lr_translation: 2.0e-4    # per step, x median scene depth
  densify_every: 50         # steps between clone / split / prune rounds (0: none) ...
  densify_until: 0.6        # ... over this first share of a refinement's budget (0: none)
  densify_grad: 1.0e-3      # mean view-space gradient (normalized image units) that densifies
  clone_scale: 0.01         # Gaussians smaller than this (x scene depth) are cloned, larger split
  prune_scale: 0.5          # Gaussians larger than this (x scene depth) are removed
  max_gaussians: 300000     # cap on the map's Gaussian count
  max_anisotropy: 10.0      # largest / smallest scale above which the needle penalty applies
  anisotropy_weight: 0.01   # weight of that penalty
  lr_means: 6.0e-4          # learning rate of the means (x median scene depth)
  lr_quats: 0.003           # learning rate of the rotations
  lr_scales: 0.03           # learning rate of the log-scales
  lr_opacity: 0.15          # learning rate of the opacities
  lr_colours: 0.03          # learning rate of the colours
  train_downscale: 4        # window training renders at 1/k resolution
  final_seconds: 28.0       # s, budget of the final refinement after tracking (0: step count)
  final_downscale: 2        # its coarse phase renders at 1/k resolution ...
  final_fine_fraction: 0.2  # ... then this last share of the budget at full resolution
  final_lr_start: 2.0       # its learning rates decay exponentially from this multiple ...
  final_lr_end: 0.5         # ... to this multiple of the lr_* above
  refine_lr_start: 0.5      # mgslam map: the same from this multiple (its map starts without
  refine_lr_end: 0.1        # optimizer state) to this one
  mode: dense               # paper: Gaussians from the keyframes' patches only; dense: + seeds
                            # (the paper also had no densification: densify_until 0)
  seed_stride: 8            # px grid of extra Gaussians where the map renders badly (0: none)
  seed_downscale: 8         # ... judged by one render at 1/k resolution per keyframe
  seed_alpha: 0.9           # ... where the rendered opacity is below this
  seed_error: 0.25          # ... or the mean L1 colour error is above this
  seed_depth_ratio: 0.0     # >0: seed depths interpolated only between patches whose depths
                            # differ less than this ratio, else the nearest (0: always)
  sampler_cells_x: 8        # render-guided sampling: grid cells across the image
  sampler_cells_y: 6        # ... and down it
  sampler_radius: 8         # px suppressed around each chosen centre
  sampler_downscale: 8      # the sampler renders at 1/k resolution (once a frame)
  threads: 1                # torch threads of the window training on a CPU (0: torch's default)
  final_threads: 0          # torch threads of the final refinement on a CPU (0: every core)

run:
  seed: 0                   # random seed (patch sampling, map initialization)
  threads: 0                # torch / numpy threads (0: their defaults)
  device: auto              # mapper, rasterizer and patch network: auto (CUDA if present) | cpu | cuda
