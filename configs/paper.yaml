# The paper's settings (LiftImage3D, CVPR 2025, and its published code): the official articulated plan
# (4 directions, 16 frames a clip, 2 levels, back-tracking skipped: 16 clips, 241 views) at MotionCtrl-SVD's
# 1024x576 resolution.
trajectory: official
render:
  width: 1024
  height: 576
  fov_x_deg: 60.0
  supersample: 2
matching:
  backend: mast3r        # needs MASt3R installed; set checkpoint to your local MASt3R file or folder
  checkpoint: null
  allow_pickle: false    # the released .pth is pickled: set true only for a file you trust
  pairs: chain
  image_size: 512
  pointmap_size: 128
alignment:
  iterations: 400        # the paper's global alignment
depth:
  backend: onnx          # Depth Anything V2 exported to ONNX; set checkpoint to the .onnx file
  checkpoint: null
  input_size: 518
  calibration: paper
generation:
  backend: motionctrl    # MotionCtrl-SVD; set base_dir (diffusers SVD folder) and checkpoint (motionctrl_svd.ckpt)
  motionctrl:
    base_dir: null
    checkpoint: null
    width: 1024
    height: 576
    steps: 25
    min_guidance: 1.0
    max_guidance: 2.5
    fps: 10
    motion_bucket_id: 127
    cond_aug: 0.02
    speed: 1.0
    device: cuda
training:                # the defaults are the paper's (3k vanilla + 14k distortion-aware iterations, its losses)
  batch_views: 2         # the published code renders 2 views an iteration
  input_view_weight: 51  # and appends 50 copies of the input view to its 241: drawn 51 times an epoch
