# Runs in minutes on a 2-core CPU with the weight-free backends: the official plan's per-frame steps,
# 6 frames a clip, 2 levels (16 clips, 81 views), 256x256 frames.
trajectory:
  preset: small
  frames_per_clip: 6
render:
  width: 256
  height: 256
  supersample: 1
