# KITTI odometry (10 Hz, rectified grey 1241x376 or 1226x370, P0 from calib.txt).
# Frames keep their aspect ratio inside width x height: 1024x310 (1226x370: 1024x309), about the
# pixel count of 640x480 that the tracker's defaults suit.
data:
  width: 1024               # px
  height: 480               # px
# No window edge from a patch's host into a camera turned more than 25 degrees from it: the patch
# flow moves a patch rigidly and cannot follow its perspective change in a turn.
frontend:
  max_edge_rotation: 25.0   # degrees
