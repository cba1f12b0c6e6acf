# TUM RGB-D (30 Hz, 640x480, intrinsics from the freiburg1/2/3 part of the folder name).
# The defaults suit it; nothing to override.
