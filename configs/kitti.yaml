# KITTI odometry (10 Hz, rectified grey 1241x376 or 1226x370, P0 from calib.txt).
# Frames keep their aspect ratio: the reader scales them to fit inside width x height, so this
# box gives 1024x310 (1226x370: 1024x309), about the pixel count of the 640x480 the tracker's
# defaults are tuned for. At 640 wide (640x194) the curve of kitti_clip2 drifted to 5.2 m ATE,
# against 0.33 m here (../shared/data/real, --no-loop --no-map).
data:
  width: 1024
  height: 480
# Driving: the learned flow (the default, LK + the shipped head) against lk, --no-map, seeds 0-3 on
# the clips of ../shared/data/real, before the edge-rotation limit below: kitti_clip2 35.8 cm
# against 43.9 cm median ATE, kitti_clip1 5.4 against 5.6 cm (with the limit:
# docs/results/flow-lk-learned.json).
# Turns: no window edge between a patch's host and a target camera turned more than 25 degrees
# from it (the patch flow moves a patch rigidly and cannot follow its perspective change; on
# kitti_clip2's curve, 2-2.7 degrees a frame, edges otherwise span up to 13 frames, 35 degrees).
# Median ATE, seeds 0-3, loop closure on (`mgslam run SEQ --no-map --seed S --set
# frontend.max_edge_rotation=X`): kitti_clip2 8.79 cm (7.95 9.50 8.07 21.86) against 25.38 cm
# (24.46 26.31 22.87 28.34) without the limit; 18: 41.45, 22: 12.62, 28: 16.09, 32: 19.84 cm.
# kitti_clip1 (nearly straight) is unchanged at every limit (3.52 cm, the same trajectories).
# Shortening every patch's life instead (frontend.patch_lifetime 10) gave 11.59 cm on clip2 but
# 5.88 against 3.52 cm on clip1.
frontend:
  max_edge_rotation: 25.0
