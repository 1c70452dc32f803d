# The paper's settings (LiftImage3D, CVPR 2025, and its published code): the official articulated plan
# (4 directions, 16 frames a clip, 2 levels, back-tracking skipped: 16 clips, 241 views) at MotionCtrl-SVD's
# 1024x576 resolution.
trajectory: official
render:
  width: 1024
  height: 576
  fov_x_deg: 60.0
  supersample: 2
