# EuRoC MAV (20 Hz, 752x480 grayscale, radial-tangential distortion; resized to 640x480).
data:
  stride: 1                # use every k-th frame
frontend:
  init_min_parallax: 6.0   # px of median flow needed to initialize
