# The paper's settings (LiftImage3D, CVPR 2025) and, where the paper is silent, its published code's: the official
# articulated plan (4 directions, 16 frames a clip, 2 levels, back-tracking skipped: 16 clips, 241 views) through
# MotionCtrl-SVD, MASt3R and Depth Anything V2. docs/paper-settings.md gives the source of every value and says where
# paper and published code disagree; a test keeps the two in step. Needs the real checkpoints and a GPU.
trajectory: official
input:
  width: 1024            # MotionCtrl-SVD's training resolution; the published code runs at the photo's own size
  height: 576
generation:
  backend: motionctrl    # set base_dir (diffusers SVD folder) and checkpoint (motionctrl_svd.ckpt)
  seed: 42
  motionctrl:
    base_dir: null
    checkpoint: null
    width: null          # the frames' size rounded down to multiples of 64, as MotionCtrl does
    height: null
    steps: 50
    min_guidance: 1.0
    max_guidance: 2.5
    fps: 10
    motion_bucket_id: 100
    cond_aug: 0.1
    speed: 1.6
    decode_chunk: 1
    device: cuda
matching:
  backend: mast3r        # needs naver's mast3r code (docs/registration.md); set checkpoint to your MASt3R .pth
  checkpoint: null
  pairs: chain
  symmetrize: true
  image_size: 448
  pointmap_size: 128
  device: cuda
alignment:
  iterations: 400
  lr: 0.01
depth:
  backend: transformers  # set checkpoint to depth_anything_v2_vitl.pth (or a transformers folder)
  checkpoint: null
  input_size: 512
  calibration: paper
  device: cuda
training:
  device: cuda
  batch_views: 2
  input_view_weight: 51
  densification:
    stop: 13000          # the published code densifies until 10 000 of each stage: 3 000 + 10 000 here
    min_opacity: 0.0025
  field:
    multires: [1, 2, 4]
    stamp_resolution: 64
    features: 16
    hidden: 128
