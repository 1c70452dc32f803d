# "LiftImage3D-ViewCrafter" (the paper's table of video models): the `paper` run with ViewCrafter generating 25 frames
# a clip along the same articulated directions, from renders of the anchor's points; matching stays the paper's
# (MASt3R at 448, `paper`'s). docs/paper-settings.md gives the source of every value that differs from `paper`; a test
# keeps the two in step. Needs ViewCrafter's code folder and model.ckpt (ViewCrafter_25), a MASt3R checkpoint and a GPU.
base: paper
trajectory: viewcrafter  # the official tree of clips (2 levels, 16 clips), 25 frames each ("the LVDM produces 25
                         # frames at a time"), in ViewCrafter's own parameterisation: 24-degree orbits about the
                         # centre pixel's depth, translations of 0.2 of it (lift_core/config.py, docs/generation.md)
generation:
  backend: viewcrafter   # set viewcrafter.code_dir (a clone of ViewCrafter) and viewcrafter.checkpoint (model.ckpt)
  depth_unit: centre     # plan units: the input view's centre-pixel depth, as ViewCrafter measures its paths
  viewcrafter:
    model: ViewCrafter_25
    steps: 50
    eta: 1.0
    guidance: 7.5
    guidance_rescale: 0.7
    timestep_spacing: uniform_trailing
    frame_stride: 10
    device: cuda
