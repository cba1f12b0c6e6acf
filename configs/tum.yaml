# TUM RGB-D (30 Hz, 640x480, intrinsics from the freiburg1/2/3 part of the folder name).
# Handheld turns: no window edge between a patch's host and a target camera turned more than 25
# degrees from it (the patch flow moves a patch rigidly and cannot follow its perspective change;
# see configs/kitti.yaml). fr1/rpy first half (../shared/data/real), seeds 0-3, `mgslam run SEQ
# --no-map --seed S --set frontend.max_edge_rotation=X`, ATE with loop closure: no limit 4.29
# 4.58 3.63 3.48 (median 3.96 cm); 20: 3.64; 25: 3.04 2.98 3.08 4.42 (3.06); 30: 3.30 3.64 2.54
# 3.54 (3.42). Without loop closure 25 gives 4.30 against 4.17 cm. Slow TUM motion turns less
# than this within a patch's life (fr1/xyz's synthetic render: 0.12 cm either way).
frontend:
  max_edge_rotation: 25.0
