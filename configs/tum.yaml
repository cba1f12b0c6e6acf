# TUM RGB-D (30 Hz, 640x480, intrinsics from the freiburg1/2/3 part of the folder name).
# The defaults suit it (the fr1/xyz motion: 0.34 cm ATE on its synthetic render); nothing to override.
# Not set here: frontend.max_edge_rotation 25 (see configs/kitti.yaml) lowered fr1/rpy's ATE with loop
# closure (seeds 0-3 median 3.96 -> 3.06 cm) but raised it without (4.17 -> 4.31) and doubled it on the
# built-in loop run by path, a TUM-layout render (seed 0, --no-loop --no-map: 0.97 -> 2.14 cm).
