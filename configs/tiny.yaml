# The smallest lift that exercises every stage, for tests and smoke runs (seconds on a CPU, not a useful result):
# the tiny plan (4 clips of 4 frames, 13 views) at 128x96, a few dozen training iterations.
trajectory: tiny
input:
  width: 128
  height: 96
  min_side: 32
matching:
  backend: flow
  pairs: chain
  pointmap_size: 48
  image_size: 128
  focal_from_input: true
alignment:
  iterations: 30
  voxel_size: 0.08        # a coarse point cloud: few Gaussians (about 5k), fast iterations
depth:
  backend: prior
generation:
  backend: warp
  warp_median_depth: 2.0   # less parallax per step than the default 1.0: tiny frames match more reliably
training:
  vanilla_iterations: 20
  distortion_iterations: 20
  sh_degree: 1
  sh_up_every: 20
  eval_every: 20
  checkpoint_every: 10
  holdout_every: 6
  densification: {start: 10, stop: 30, every: 10, reset_opacity_every: 1000}
  field: {spatial_resolution: 8, multires: [1], stamp_resolution: 5, features: 4, hidden: 8}
output:
  video_frames: 8
  video_fps: 8
  depth_previews: 2
evaluation:
  gt_views: 2
  refine_iterations: 20
