# Replica, NICE-SLAM layout (1200x680, fx=fy=600), resized to 640x480 as the paper.
data:
  width: 640               # px
  height: 480              # px
