# The built-in synthetic sequences rendered by `mgslam synth` (TUM layout, 15 Hz, 640x480).
frontend:
  init_min_parallax: 6.0   # px of median flow needed to initialize
