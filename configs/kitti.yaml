# KITTI odometry (10 Hz, rectified grey 1241x376 or 1226x370, P0 from calib.txt).
# Frames keep their aspect ratio: the reader scales them to fit inside width x height, so this
# box gives 1024x310 (1226x370: 1024x309), about the pixel count of the 640x480 the tracker's
# defaults are tuned for. At 640 wide (640x194) the curve of kitti_clip2 drifted to 5.2 m ATE,
# against 0.33 m here (../shared/data/real, --no-loop --no-map).
data:
  width: 1024
  height: 480
# Driving: the learned flow (LK + the shipped head) against lk, --no-map, seeds 0-3 on the clips of
# ../shared/data/real: kitti_clip2 35.8 cm against 43.9 cm median ATE, kitti_clip1 5.4 against
# 5.6 cm (tools/bench_patchnet.py, seeds 0-2: 32 against 45 cm and 3.9 against 6.2 cm).
flow:
  kind: learned
