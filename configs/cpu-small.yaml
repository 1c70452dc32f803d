# Runs in minutes on a 2-core CPU with the weight-free backends: the official plan's per-frame steps,
# 6 frames a clip, 2 levels (16 clips, 81 views), 256x256 frames.
trajectory:
  preset: small
  frames_per_clip: 6
render:
  width: 256
  height: 256
  supersample: 1
matching:
  backend: flow          # weight-free stand-in for MASt3R
  pairs: chain           # the paper's chain pairs: views - 1 matcher calls
  pointmap_size: 64
  image_size: 256
alignment:
  iterations: 200
depth:
  backend: prior         # weight-free WEAK prior; use onnx/transformers with a Depth Anything V2 checkpoint
  calibration: paper
generation:
  backend: warp          # weight-free stand-in: depth-based forward splatting + inpainting
