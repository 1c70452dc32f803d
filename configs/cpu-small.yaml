# The main job on a 2-core CPU with the weight-free backends, in under 10 minutes: the small plan's per-frame steps,
# 6 frames a clip, 2 levels (16 clips, 81 views) at 240x160, 350 vanilla + 250 distortion-aware iterations on the
# native CPU rasterizer (docs/performance.md).
# Every backend here is a weight-free stand-in (see report.md): the result shows the pipeline, not the paper's quality.
trajectory:
  preset: small
  frames_per_clip: 6
input:
  width: 240
  height: 160
render:
  width: 256
  height: 256
  supersample: 1
matching:
  backend: flow          # weight-free stand-in for MASt3R
  pairs: chain           # the paper's chain pairs: views - 1 matcher calls
  pointmap_size: 64
  image_size: 240
  focal_from_input: true # the generated motions are too small to self-calibrate the focal from
alignment:
  iterations: 200
  voxel_size: 0.08        # a coarse point cloud keeps the Gaussians (and the CPU training) small
depth:
  backend: prior         # weight-free WEAK prior; use onnx/transformers with a Depth Anything V2 checkpoint
  calibration: paper
generation:
  backend: warp          # weight-free stand-in: depth-based forward splatting + inpainting
  warp_median_depth: 5.0   # the weak prior puts the bottom rows near: keep their parallax moderate
training:
  vanilla_iterations: 350
  distortion_iterations: 250
  sh_degree: 1
  sh_up_every: 250
  eval_every: 100
  checkpoint_every: 50
  holdout_every: 10
  densification: {start: 100, stop: 450, every: 50, reset_opacity_every: 100000}
  field: {spatial_resolution: 32, multires: [1, 2], stamp_resolution: 9, features: 16, hidden: 32}
output:
  video_frames: 48
  video_fps: 16
  depth_previews: 6
evaluation:
  refine_iterations: 200   # test-pose refinement costs about a training iteration a step on a CPU (protocol: ~500)
