# ScanNet export (colour 1296x968), resized to 640x480.
data:
  width: 640               # px
  height: 480              # px
