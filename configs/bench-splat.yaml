# Vanilla 3DGS on real photographs with their true cameras (`lift3d bench splat --colmap DIR`; docs/performance.md):
# its training settings. The benchmark sets the iteration cap (unbounded by default: the time budget ends the run) and
# densifies until it.
training:
  distortion_iterations: 0
  use_distortion_field: false
  sh_degree: 0
  eval_every: 100
  checkpoint_every: 1000000000
  densification: {start: 200, every: 100, reset_opacity_every: 1000000000}
