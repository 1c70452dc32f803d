# The distortion-field ablation on synthetic truth (`lift3d bench splat --synthetic SEED`; docs/ablation.md): its
# training settings. The benchmark sets the iteration budget (half vanilla, half with the field by default), densifies
# until the field stage and draws the input view as often as the published code does. The field trains a few hundred
# iterations here instead of the paper's 14 000, so at ten times the paper's learning rates (at 1x it learns only a
# stamp-independent offset in 400 iterations).
training:
  sh_degree: 0
  eval_every: 1000000000
  checkpoint_every: 1000000000
  lr_field_planes: 0.016
  lr_field_mlp: 0.0016
  densification: {start: 100, every: 100, reset_opacity_every: 1000000000}
  field: {spatial_resolution: 32, multires: [1, 2], stamp_resolution: 9, features: 16, hidden: 32}
