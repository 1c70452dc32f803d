"""Pydantic settings for every stage, YAML loading with errors that name file, key and allowed values, and digests.

Every settings model is frozen and forbids unknown keys; its defaults are documented beside each field. Cache keys
take the settings each stage reads by their dotted paths (`setting_leaves`, `value_at`; tasks/workspace.py), a file
setting by its content and a placement setting not at all (`setting_kind`); `settings_digest` is a whole config's
digest, the `config_digest` of a benchmark's rows.
"""

from __future__ import annotations

import functools
import hashlib
import json
import typing
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

# The pair graphs lift_core.matching.pairs builds, named as DUSt3R names its scene graphs.
PAIR_GRAPH_PATTERN = r"^(chain|star|complete|window-[1-9][0-9]*)$"


# How a setting enters the cache keys of the stages that read it (tasks/workspace.py, StageCache): one that names a
# file or folder by the digest of its content, not by its path; a placement setting (where a stage runs: a device, the
# CPU rasterizer) not at all: it is how a run ran, recorded in its report and rows (docs/architecture.md, "Cache
# keys").
NAMES_PATH = {"lift3d": "path"}
PLACEMENT = {"lift3d": "placement"}


class ConfigError(ValueError):
    """A settings file or value a user wrote is wrong; the message names the file, the key and what is allowed."""


class Settings(BaseModel):
    """Base of all settings: immutable, unknown keys rejected."""

    model_config = ConfigDict(frozen=True, extra="forbid")


# --- the input image and the run's outputs ---------------------------------------------------------------------

class InputSettings(Settings):
    """How a user's photo becomes the input view: checked, centre-cropped to the aspect of width x height, resized.
    Every stage works at this resolution (the generated frames are stored at it)."""

    width: int = Field(default=1024, ge=32, le=4096, description="working width in pixels (paper: 1024)")
    height: int = Field(default=576, ge=32, le=4096, description="working height in pixels (paper: 576)")
    min_side: int = Field(default=64, ge=16, description="photos with a shorter side are refused")
    max_side: int = Field(default=8192, ge=64, description="photos with a longer side are refused (downscale first)")


class OutputSettings(Settings):
    """What a lift run writes besides the Gaussians: the novel-view video and the depth previews."""

    video_frames: int = Field(default=72, ge=2, le=10000, description="frames of the novel-view video (one loop; a video_path has its own)")
    video_fps: int = Field(default=24, ge=1, le=120)
    video_sweep: float = Field(default=0.8, gt=0, le=1.0, description="how far towards each direction's last view "
                               "the video's loop reaches (1 = the clips' ends)")
    depth_previews: int = Field(default=6, ge=0, le=1000, description="views whose depth is written as a PNG preview")
    video_path: str | None = Field(json_schema_extra=NAMES_PATH, default=None, description="a camera-path JSON (the trajectory file format, its "
                                   "clips' frames in file order, or a nerfstudio camera-path export) the video follows "
                                   "instead of the loop, poses relative to the input view in the plan's units")


# --- stage 1: articulated trajectory -----------------------------------------------------------------------------

DirectionName = Literal["left", "right", "up", "down"]
OPPOSITE: dict[str, str] = {"left": "right", "right": "left", "up": "down", "down": "up"}


class DirectionSettings(Settings):
    """One direction of the articulated trajectory and how the camera moves along it."""

    name: DirectionName
    motion: Literal["orbit", "translate"] = Field(
        description="orbit: rotate about a pivot `pivot_distance` ahead of the anchor (yaw for left/right, pitch for "
        "up/down), the camera keeps looking at the pivot; translate: move sideways without rotating"
    )
    step: float = Field(gt=0, description="motion per frame: degrees for orbit, scene units for translate")
    start: float = Field(
        default=0.0,
        ge=0,
        description="value of frame 0 in the published camera files (MotionCtrl RT); the plan's geometry is relative "
        "to the anchor, so frame k moves k * step from it whatever the start",
    )
    pivot_distance: float = Field(default=0.8, gt=0, description="orbit pivot distance ahead of the anchor camera")
    elevation: float = Field(default=0.0, ge=-90, le=90, description="left/right orbit: degrees the axis it turns "
                             "about leans back from the camera's vertical, through the pivot (ViewCrafter's "
                             "`elevation`: the input camera looks that far down onto an upright scene)")


class TrajectorySettings(Settings):
    """The articulated trajectory: a tree of clips, one per direction per level (docs/architecture.md, Stages).

    In YAML either a preset name (`trajectory: official`) or a mapping, optionally starting from a preset
    (`trajectory: {preset: official, frames_per_clip: 8}`). Presets are listed in `TRAJECTORY_PRESETS`.
    """

    directions: tuple[DirectionSettings, ...] = Field(default=(), max_length=4, description="the directions of "
                                                      "the planned clips (at least one unless `file` is set)")
    file: str | None = Field(json_schema_extra=NAMES_PATH, default=None, description="a camera-path JSON of your own clips (docs/conventions.md, "
                             "'Camera paths'; `lift3d plan --json --poses` writes one) or a nerfstudio camera-path "
                             "export; replaces the planned directions")
    frames_per_clip: int = Field(default=16, ge=2, le=128, description="frames per clip, frame 0 being its anchor "
                                 "(a nerfstudio camera path is cut into clips of this many frames)")
    levels: int = Field(default=2, ge=1, le=4, description="levels of chained clips (paper and published code: 2)")
    skip_backtracking: bool = Field(default=True, description="skip a clip that undoes its parent (left then right)")

    @model_validator(mode="before")
    @classmethod
    def _expand_preset(cls, data: Any) -> Any:
        if isinstance(data, str):
            data = {"preset": data}
        if isinstance(data, dict) and "preset" in data:
            data = dict(data)
            name = data.pop("preset")
            if name not in TRAJECTORY_PRESETS:
                raise ValueError(f"unknown trajectory preset {name!r}; allowed: {', '.join(sorted(TRAJECTORY_PRESETS))}")
            data = {**TRAJECTORY_PRESETS[name], **data}
        return data

    @model_validator(mode="after")
    def _unique_directions(self) -> "TrajectorySettings":
        names = [d.name for d in self.directions]
        if len(set(names)) != len(names):
            raise ValueError(f"directions must be distinct, got {names}")
        if not names and not self.file:
            raise ValueError("give at least one direction, a preset (official, small, tiny, viewcrafter) or a camera-path file")
        return self


_OFFICIAL_DIRECTIONS = (
    {"name": "left", "motion": "orbit", "step": 5.625, "pivot_distance": 0.8},
    {"name": "right", "motion": "orbit", "step": 5.625, "pivot_distance": 0.8},
    {"name": "up", "motion": "translate", "start": 0.2, "step": 0.0875},
    {"name": "down", "motion": "translate", "start": 0.2, "step": 0.0875},
)

# The official plan's four directions in ViewCrafter's parameterisation (configs/infer_config.py), the project's reading
# for the `viewcrafter` generator with `generation.depth_unit: centre` (the paper does not give ViewCrafter's paths):
# plan units are the input view's centre-pixel depth; the orbits turn 24 degrees (within its phi range of +-45, below
# its example paths' 30 and 40) about a pivot at that depth (center_scale 1) with its default elevation of 5 degrees;
# the translations end 0.2 of that depth away (its pans reach 100 to 200 pixels of that depth: 0.2 to 0.45 of it at a
# 60-degree field of view). 24 degrees and 0.2 keep at least half of every frame's pixels reached by the anchor's
# points on the synthetic scene (tests/benchmarks/bench_viewcrafter_conditioning.py, docs/generation.md).
_VIEWCRAFTER_DIRECTIONS = (
    {"name": "left", "motion": "orbit", "step": 1.0, "pivot_distance": 1.0, "elevation": 5.0},
    {"name": "right", "motion": "orbit", "step": 1.0, "pivot_distance": 1.0, "elevation": 5.0},
    {"name": "up", "motion": "translate", "step": 0.2 / 24},
    {"name": "down", "motion": "translate", "step": 0.2 / 24},
)

TRAJECTORY_PRESETS: dict[str, dict[str, Any]] = {
    # The published code's plan: 16 frames a clip, 2 levels, back-tracking skipped -> 16 clips, 241 views.
    "official": {"directions": _OFFICIAL_DIRECTIONS, "frames_per_clip": 16, "levels": 2, "skip_backtracking": True},
    # The official plan scaled down (same per-frame steps) for CPU registration benchmarks: 16 clips, 113 views.
    "small": {"directions": _OFFICIAL_DIRECTIONS, "frames_per_clip": 8, "levels": 2, "skip_backtracking": True},
    # 4 clips of 4 frames, one level: 13 views; for demos and fast tests.
    "tiny": {"directions": _OFFICIAL_DIRECTIONS, "frames_per_clip": 4, "levels": 1, "skip_backtracking": True},
    # The official tree (2 levels, back-tracking skipped: 16 clips) of 25-frame clips in ViewCrafter's ranges, above.
    "viewcrafter": {"directions": _VIEWCRAFTER_DIRECTIONS, "frames_per_clip": 25, "levels": 2,
                    "skip_backtracking": True},
}


# --- synthetic ground truth --------------------------------------------------------------------------------------

class SceneSettings(Settings):
    """A procedural ground-truth scene: a textured room with boxes and spheres, all drawn from one seed."""

    seed: int = Field(default=0, ge=0, description="scene number: geometry, colours and textures follow from it")
    num_objects: int = Field(default=6, ge=0, le=32, description="boxes and spheres standing in the room")
    room_half_extent: float = Field(default=5.0, gt=1.0, description="half width of the room around the input camera")
    texture_scale: float = Field(default=1.0, gt=0, description="multiplies every texture frequency")


class RenderSettings(Settings):
    """Resolution and lens of rendered (synthetic) views."""

    width: int = Field(default=256, ge=16, le=4096)
    height: int = Field(default=256, ge=16, le=4096)
    fov_x_deg: float = Field(default=60.0, gt=5, lt=170, description="horizontal field of view")
    supersample: int = Field(default=2, ge=1, le=4, description="RGB samples per pixel side (box-filtered)")


class DistortionSettings(Settings):
    """LVDM-like per-frame corruptions injected by the oracle generator; all zero at the input view's stamp (0, 0).

    Magnitudes grow linearly with the frame's stamp distance |(t_i, t_j)| from the input view.
    """

    displacement_px: float = Field(default=0.0, ge=0, description="peak displacement in pixels at stamp distance 1")
    displacement_cells: int = Field(default=3, ge=1, le=32, description="smoothness: grid cells across the image")
    coherence: Literal["per-frame", "stamp", "scene"] = Field(
        default="per-frame", description="per-frame: an independent displacement field for every frame; stamp: one "
        "field per stamp axis over the image, combined as t_i * A + t_j * B, so neighbouring frames distort alike; "
        "scene: the same two fields over the input view's image, read where the surface a pixel shows lies in the "
        "input view, so the distortion stays on the content as the camera moves (as an LVDM's does)"
    )
    color_shift: float = Field(default=0.0, ge=0, le=0.5, description="std of per-channel gain/offset at distance 1")
    blur_sigma_px: float = Field(default=0.0, ge=0, le=10, description="Gaussian blur sigma at distance 1")
    seed: int = Field(default=0, ge=0)


class MotionCtrlSettings(Settings):
    """MotionCtrl-SVD (the paper's generator). Defaults follow MotionCtrl's SVD demo (main/inference/motionctrl_cmcm.py,
    TencentARC/MotionCtrl, branch svd); the `paper` preset takes the published LiftImage3D run's values
    (docs/paper-settings.md)."""

    base_dir: str | None = Field(json_schema_extra=NAMES_PATH, default=None, description="local diffusers folder of stable-video-diffusion-img2vid")
    checkpoint: str | None = Field(json_schema_extra=NAMES_PATH, default=None, description="motionctrl_svd.ckpt (sgm layout)")
    unet_dir: str | None = Field(json_schema_extra=NAMES_PATH, default=None, description="or: a diffusers-format MotionCtrl UNet folder")
    allow_pickle: bool = Field(default=False, description="allow a pickled checkpoint (trusted files only)")
    width: int | None = Field(default=None, ge=64, le=4096, multiple_of=64, description="width MotionCtrl generates "
                              "at; null: the anchor's width rounded down to a multiple of 64, as MotionCtrl does. The "
                              "anchor is resized to it, never cropped, and the frames back; a size of another aspect "
                              "ratio than the anchor's (beyond 2 %) is refused (MotionCtrl would see it squashed)")
    height: int | None = Field(default=None, ge=64, le=4096, multiple_of=64, description="height, as width")
    steps: int = Field(default=25, ge=1, le=500, description="denoising steps")
    min_guidance: float = Field(default=1.0, ge=0, description="classifier-free guidance on the first frame")
    max_guidance: float = Field(default=2.5, ge=0, description="guidance on the last frame (linear in between)")
    fps: int = Field(default=6, ge=1, le=60, description="the fps_id the UNet is conditioned on, as MotionCtrl's "
                     "`fps_id` (diffusers' pipeline subtracts one from its `fps`, so it is passed fps + 1)")
    motion_bucket_id: int = Field(default=127, ge=0, le=1023)
    cond_aug: float = Field(default=0.02, ge=0, le=1, description="noise added to the conditioning image")
    speed: float = Field(default=1.0, gt=0, description="multiplies the camera files' translations (with [3, 1, 4]) "
                         "before they are made relative, as MotionCtrl's get_RT does (a clip of T < 16 frames is the "
                         "middle T of a 16-frame path there; docs/generation.md)")
    decode_chunk: int = Field(default=1, ge=1, description="frames the VAE decodes at once (MotionCtrl's "
                              "`decoding_t`; its temporal decoder sees only the frames of one chunk)")
    dtype: Literal["auto", "float16", "float32"] = Field(default="auto", description="precision; auto: MotionCtrl's "
                                                         "own, on CUDA float32 weights with the UNet under float16 "
                                                         "autocast and the VAE in float32, float32 elsewhere; "
                                                         "float16: half-precision weights (half the memory; the base "
                                                         "folder's `fp16` variant files when it has them)")
    device: str = Field(json_schema_extra=PLACEMENT, default="cuda")


class ViewCrafterSettings(Settings):
    """ViewCrafter (Drexubery/ViewCrafter), the paper's second generator: a video diffusion model conditioned on
    point-cloud renders along the camera path instead of poses. Defaults are ViewCrafter's own inference settings
    (configs/infer_config.py; docs/generation.md)."""

    code_dir: str | None = Field(json_schema_extra=NAMES_PATH, default=None, description="a clone of github.com/Drexubery/ViewCrafter (its `lvdm` "
                                 "and `utils` packages and `configs/`; no package ships them), with its "
                                 "requirements installed")
    checkpoint: str | None = Field(json_schema_extra=NAMES_PATH, default=None, description="the release's model.ckpt (Lightning layout; it holds "
                                   "the OpenCLIP encoders too, so nothing else is loaded)")
    model: Literal["ViewCrafter_25", "ViewCrafter_16", "ViewCrafter_25_512"] = Field(
        default="ViewCrafter_25", description="which release the checkpoint is: ViewCrafter_25 (576 x 1024, 25 "
        "frames), ViewCrafter_16 (576 x 1024, 16 frames), ViewCrafter_25_512 (320 x 512, 25 frames); picks the "
        "config, the frames a clip must have and the render size")
    config: str | None = Field(json_schema_extra=NAMES_PATH, default=None, description="the model's yaml; null: the code folder's "
                               "configs/inference_pvd_1024.yaml or inference_pvd_512.yaml, by `model`")
    allow_pickle: bool = Field(default=False, description="allow a checkpoint holding pickled objects beyond tensors "
                               "(Lightning checkpoints may; trusted files only)")
    points: Literal["dust3r", "depth"] = Field(
        default="dust3r", description="the anchor's point cloud the renders are made of: dust3r: as ViewCrafter "
        "builds it, DUSt3R on the anchor and a copy of it, globally aligned, with DUSt3R's own focal length and "
        "principal point (needs dust3r_checkpoint); depth: the run's depth backend's map unprojected with the "
        "input's K, pixels without depth put as far as the farthest (no DUSt3R)")
    dust3r_checkpoint: str | None = Field(json_schema_extra=NAMES_PATH, default=None, description="points dust3r: "
                                          "ViewCrafter's DUSt3R_ViTLarge_BaseDecoder_512_dpt.pth (or a model "
                                          "folder), loaded through naver's dust3r as the matcher loads it")
    steps: int = Field(default=50, ge=1, le=1000, description="DDIM steps")
    eta: float = Field(default=1.0, ge=0, description="DDIM eta")
    guidance: float = Field(default=7.5, ge=0, description="classifier-free guidance scale")
    guidance_rescale: float = Field(default=0.7, ge=0, le=1, description="guidance rescale (zero-terminal-SNR fix)")
    timestep_spacing: Literal["uniform", "uniform_trailing", "quad"] = Field(default="uniform_trailing")
    frame_stride: int = Field(default=10, ge=1, description="the frame stride the UNet is conditioned on (fixed at "
                              "10 by ViewCrafter)")
    prompt: str = Field(default="Rotating view of a scene", description="the text prompt (fixed by ViewCrafter)")
    perframe_ae: bool = Field(default=True, description="encode and decode one frame at a time (ViewCrafter's "
                              "setting for the 576 x 1024 model: less GPU memory)")
    device: str = Field(json_schema_extra=PLACEMENT, default="cuda", description="a CUDA device: lvdm's DDIM sampler keeps its schedule on the "
                        "current CUDA device")


class GenerationSettings(Settings):
    """Frame generation along the trajectory (stage 1)."""

    backend: Literal["warp", "frames", "motionctrl", "viewcrafter", "oracle"] = Field(
        default="warp", description="warp: weight-free depth-based forward splatting + inpainting; frames: your own "
        "clips (a folder or video per clip); motionctrl: MotionCtrl-SVD (local weights, GPU); viewcrafter: "
        "ViewCrafter on point-cloud renders of the anchor (its code folder and local weights, GPU); oracle: "
        "synthetic ground truth (tests, benchmarks)"
    )
    motionctrl: MotionCtrlSettings = Field(default_factory=MotionCtrlSettings)
    viewcrafter: ViewCrafterSettings = Field(default_factory=ViewCrafterSettings)
    frames_dir: str | None = Field(json_schema_extra=NAMES_PATH, default=None, description="frames: folder holding one sub-folder or video per clip")
    fov_x_deg: float = Field(default=60.0, gt=5, lt=170, description="horizontal field of view assumed for the input "
                             "image when its focal length is unknown")
    depth_unit: Literal["median", "centre"] = Field(
        default="median", description="warp, viewcrafter: what one unit of the plan is in the input view's relative "
        "depth map before its points are rendered along the clips: median: its median depth is warp_median_depth "
        "units; centre: its depth at the centre pixel (H//2, W//2) is one unit, ViewCrafter's (its orbits pivot at "
        "that depth times center_scale, its pans move in units of it; the `viewcrafter` trajectory preset is in it)")
    warp_median_depth: float = Field(default=1.0, gt=0, description="warp, viewcrafter, with depth_unit median: the "
                                     "anchor's relative depth map is scaled so its median is this many scene units "
                                     "(the official plan's orbit pivot is 0.8 ahead)")
    anchor_depth: Literal["input", "median"] = Field(
        default="input", description="warp, viewcrafter: the depth of a later anchor (a first-level clip's last frame): "
        "its relative depth scaled to agree with the input view's points seen from its camera (input: every clip "
        "renders in the input's scale, the one the plan's poses are in), or to median warp_median_depth as the "
        "input's (median: each anchor a scale of its own)")
    seed: int = Field(default=0, ge=0)


# --- stage 2: matching and alignment ------------------------------------------------------------------------

class MatchingSettings(Settings):
    """Pointmap matching: which backend, on which pair graph, at which pointmap resolution."""

    backend: Literal["flow", "mast3r", "dust3r", "vggt", "oracle"] = Field(
        default="flow", description="flow: weight-free optical flow + essential matrix + triangulation; mast3r: the "
        "paper's matcher (optional install, local checkpoint); dust3r: DUSt3R, or a MonST3R checkpoint of its "
        "architecture (same install, local checkpoint); vggt: VGGT registers chunks of frames in one forward "
        "pass each, no pair graph or global alignment (optional install, local checkpoint; docs/registration.md); "
        "oracle: synthetic ground truth (tests)"
    )
    pairs: str = Field(default="chain", pattern=PAIR_GRAPH_PATTERN,
                       description="pair graph: chain (paper), star (published code), window-K, complete")
    pointmap_size: int = Field(default=64, ge=16, le=1024, description="longest side of the pointmaps, pixels")
    image_size: int = Field(default=512, ge=64, le=4096, description="longest side the matcher sees (flow, mast3r, "
                            "dust3r)")
    focal_prior_px: float | None = Field(
        default=None, gt=0, description="flow: focal length in pixels of the input size; None = self-calibrate"
    )
    focal_from_input: bool = Field(
        default=False, description="flow, in a lift: take the focal the input view is assumed to have "
        "(generation.fov_x_deg) as the prior instead of self-calibrating (small generated motions hide the focal)"
    )
    symmetrize: bool = Field(default=False, description="match every pair both ways, (i, j) and (j, i), as dust3r's "
                             "make_pairs(symmetrize=True) and the published code do: twice the matcher calls")
    min_conf: float | None = Field(default=None, description="points at or below this confidence are unusable "
                                   "(confidence 0), in the matcher's space: mast3r's, dust3r's and vggt's is the "
                                   "log of their raw confidence 1 + exp(x), and null means log(3), upstream's "
                                   "min_conf_thr = 3; flow and oracle give [0, 1], and null means 0")
    checkpoint: str | None = Field(json_schema_extra=NAMES_PATH, default=None, description="mast3r, dust3r: the released .pth or a model folder; "
                                   "vggt: VGGT-1B's model.pt, a .safetensors file or a Hugging Face model folder")
    vggt_chunk: int = Field(default=100, ge=2, le=1000, description="vggt: frames per forward pass (VGGT-1B needs "
                            "about 21 GB of GPU memory for 100 frames and 41 GB for 200)")
    vggt_overlap: int = Field(default=16, ge=1, le=999, description="vggt: frames each chunk shares with the one "
                              "before it; the chunks are aligned on them (Procrustes with scale)")
    allow_pickle: bool = Field(default=False, description="mast3r, dust3r: allow a checkpoint holding pickled objects "
                               "beyond its model arguments (only for trusted files)")
    device: str = Field(json_schema_extra=PLACEMENT, default="cpu", description="torch device of learned matchers")

    @model_validator(mode="after")
    def _overlap_below_chunk(self) -> "MatchingSettings":
        if self.vggt_overlap >= self.vggt_chunk:
            raise ValueError(f"vggt_overlap ({self.vggt_overlap}) must be smaller than vggt_chunk ({self.vggt_chunk})")
        return self


class AlignmentSettings(Settings):
    """Focal, chaining and global alignment (paper: 400 iterations)."""

    iterations: int = Field(default=400, ge=0, le=100000, description="global alignment iterations (0 = chaining only)")
    lr: float = Field(default=0.01, gt=0, le=1.0, description="Adam learning rate (scene normalised to unit depth)")
    optimize_depth: bool = Field(default=True, description="optimise a depth per pixel (else one depth scale per view)")
    min_conf: float = Field(default=0.2, ge=0, description="points below this confidence are ignored")
    voxel_size: float = Field(default=0.01, gt=0, description="point cloud voxel, as a fraction of the median depth")
    seed: int = Field(default=0, ge=0)


# --- stage 3: monocular depth and calibration --------------------------------------------------------------

class DepthSettings(Settings):
    """Monocular depth (Depth Anything V2 in the paper) and its calibration to the coarse depth from matching."""

    backend: Literal["prior", "onnx", "transformers", "oracle"] = Field(
        default="prior", description="prior: weight-free weak geometric guess; onnx: an exported Depth Anything V2 "
        ".onnx; transformers: a local Depth Anything V2 model folder; oracle: ground truth (tests)"
    )
    checkpoint: str | None = Field(json_schema_extra=NAMES_PATH, default=None, description="onnx: an .onnx graph exported with dynamic height and "
                                   "width; transformers: a model folder or upstream's depth_anything_v2_vit*.pth")
    input_size: int = Field(default=518, ge=14, le=4096, description="short side fed to the model, at least this and "
                            "rounded to a multiple of 14 (Depth Anything V2: 518)")
    metric_max_depth: float | None = Field(default=None, gt=0, description="the checkpoint is one of Depth Anything "
                                           "V2's metric models, predicting depth in metres up to this value (20: "
                                           "Hypersim, indoor; 80: Virtual KITTI, outdoor), calibrated as depth; null: "
                                           "a relative model predicting disparity (the paper's). A transformers "
                                           "folder's config says which it is")
    device: str = Field(json_schema_extra=PLACEMENT, default="cpu")
    calibration: Literal["paper", "published"] = Field(
        default="paper", description="paper: median scale/shift in disparity space; published: disparity fitted "
        "linearly to depth as the published code does (wrong for wide depth ranges)"
    )
    min_conf: float = Field(default=0.2, ge=0, description="coarse-depth confidence needed to take part in the fit")


# --- stage 4: distortion-aware splatting -------------------------------------------------------------------

class DistortionFieldSettings(Settings):
    """The distortion field: K-Planes over (x, y, z, t_i, t_j), a tiny MLP and offset heads (paper, section 3.3)."""

    layout: Literal["paper", "published"] = Field(
        default="paper", description="paper: 9 planes (xy, xz, yz and each spatial axis with t_i and with t_j); "
        "published: the published code's 10, adding the t_i-t_j plane"
    )
    spatial_resolution: int = Field(default=64, ge=2, le=1024, description="base resolution of the spatial axes")
    multires: tuple[int, ...] = Field(default=(1, 2), min_length=1, description="spatial resolution multipliers")
    stamp_resolution: int = Field(default=25, ge=2, le=1024, description="resolution of the stamp axes")
    features: int = Field(default=32, ge=1, le=256, description="features per plane")
    hidden: int = Field(default=64, ge=4, le=1024, description="width of the MLP")
    input_anchored: bool = Field(default=False, description="offsets relative to the input stamp, F(x, t) - F(x, 0): "
                                 "exactly zero at the input view. Not the paper's field (L_distort only pulls them "
                                 "towards zero there); a diagnostic variant of the ablation benchmark")


class DensificationSettings(Settings):
    """Adaptive density control of 3DGS (Kerbl et al. 2023); defaults are the paper's for 30k iterations."""

    start: int = Field(default=500, ge=0, description="first iteration that densifies")
    stop: int = Field(default=15000, ge=0, description="last iteration that densifies")
    every: int = Field(default=100, ge=1, description="densify every this many iterations")
    grad_threshold: float = Field(default=0.0002, gt=0, description="mean screen-space gradient norm that densifies")
    percent_dense: float = Field(default=0.01, gt=0, description="clone below, split above this fraction of the "
                                 "scene extent (largest scale)")
    split_into: int = Field(default=2, ge=2, le=8, description="Gaussians a split one becomes")
    min_opacity: float = Field(default=0.005, ge=0, lt=1, description="prune below this opacity")
    reset_opacity_every: int = Field(default=3000, ge=1, description="reset opacities to reset_opacity_to this often "
                                     "(during densification; unlike gsplat 1.5.3's DefaultStrategy, it does happen)")
    reset_opacity_to: float = Field(default=0.01, gt=0, lt=1)
    max_screen_radius: float = Field(default=20.0, gt=0, description="after the first opacity reset, prune Gaussians "
                                     "whose screen radius exceeds this many pixels")


class TrainingSettings(Settings):
    """Distortion-aware 3DGS training: a vanilla stage, then one with the distortion field (paper: 3k + 14k)."""

    vanilla_iterations: int = Field(default=3000, ge=0, description="stage 1: canonical Gaussians only")
    distortion_iterations: int = Field(default=14000, ge=0, description="stage 2: with the distortion field")
    lr_means: float = Field(default=1.6e-4, gt=0, description="times the scene extent (3DGS)")
    lr_means_final: float = Field(default=1.6e-6, gt=0, description="position learning rate at the last iteration "
                                  "(times the scene extent): decayed exponentially from lr_means, as 3DGS does")
    lr_scales: float = Field(default=5e-3, gt=0)
    lr_quats: float = Field(default=1e-3, gt=0)
    lr_opacity: float = Field(default=5e-2, gt=0)
    lr_sh: float = Field(default=2.5e-3, gt=0, description="DC; higher degrees get a twentieth")
    lr_field_planes: float = Field(default=1.6e-3, gt=0)
    lr_field_mlp: float = Field(default=1.6e-4, gt=0)
    lr_field_final: float = Field(default=0.2, gt=0, le=1, description="the field's learning rates at the last "
                                  "iteration, as a fraction of lr_field_planes and lr_field_mlp: decayed exponentially "
                                  "over the distortion stage (the published code's 4DGS schedule, tenfold over 20k "
                                  "steps, stopped after its 14k: 0.2)")
    lambda_dssim: float = Field(default=0.2, ge=0, le=1, description="RGB loss = (1 - l) L1 + l D-SSIM")
    w_lpips: float = Field(default=0.0, ge=0, description="LPIPS weight (needs the LPIPS weights)")
    w_depth: float = Field(default=0.1, ge=0, description="L1 against the calibrated depth, relative to its mean")
    w_tv: float = Field(default=1e-3, ge=0, description="plane total variation and stamp smoothness")
    w_distort: float = Field(default=0.01, ge=0, description="L_distort: offsets at the input stamp pulled to zero")
    input_view_weight: float = Field(default=3.0, ge=1, description="how often the input view is drawn against "
                                     "any other view: each epoch holds every view once and the input view this many "
                                     "times (a fractional part is the chance of one more copy)")
    batch_views: int = Field(default=1, ge=1, description="views rendered per iteration, their losses averaged "
                             "(3DGS: 1; the published LiftImage3D code: 2)")
    sh_degree: int = Field(default=3, ge=0, le=3)
    sh_up_every: int = Field(default=1000, ge=1, description="raise the SH degree every this many iterations")
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    eval_every: int = Field(default=500, ge=1)
    holdout_every: int = Field(default=0, ge=0, description="lift: every k-th generated view is held out of training "
                               "and scored in the log (0 = train on all views)")
    checkpoint_every: int = Field(default=500, ge=1)
    seed: int = Field(default=0, ge=0)
    device: Literal["auto", "cpu", "cuda"] = Field(json_schema_extra=PLACEMENT, 
        default="auto", description="where training runs: cpu (a CPU tile rasterizer, `rasterizer`) or cuda (gsplat, the "
        "`cuda` extra); auto: cuda when torch sees a GPU and gsplat imports, else cpu")
    rasterizer: Literal["auto", "native", "torch"] = Field(json_schema_extra=PLACEMENT, 
        default="auto", description="the CPU rasterizer: native (compiled projection, binning and compositing, needs numba), torch (pure "
        "torch); auto: native when numba imports, else torch. On CUDA gsplat is used")
    use_distortion_field: bool = Field(default=True, description="ablation: False trains vanilla 3DGS throughout")
    use_l_distort: bool = Field(default=True, description="ablation: False drops L_distort")
    one_axis_stamp: bool = Field(default=False, description="ablation: stamps collapse to one axis (t_i = frame "
                                 "order, t_j = 0)")
    use_depth: bool = Field(default=True, description="ablation: False drops the depth loss")
    densification: DensificationSettings = Field(default_factory=DensificationSettings)
    field: DistortionFieldSettings = Field(default_factory=DistortionFieldSettings)


# --- evaluation ----------------------------------------------------------------------------------------------------

class EvaluationSettings(Settings):
    """The single-view protocol on a dataset scene (docs/evaluation.md): which views, how the reconstruction is put
    into the dataset's frame, how the ground-truth poses are refined, what is scored."""

    view_rule: Literal["nearest", "orbit"] = Field(
        default="nearest", description="how the views are chosen: nearest (camera centres: the input nearest their "
        "mean, the ground truth nearest the input; forward-facing scenes such as LLFF) or orbit (directions from the "
        "point nearest every optical axis: the input nearest their mean direction, the first view by name when "
        "the views surround the object, the ground truth by angle from the input; object-centred scenes such as DTU or a 360-degree "
        "Tanks and Temples scene)")
    input_view: str = Field(default="center", description="'center': the middle view by `view_rule`; otherwise an "
                            "image name of the scene")
    gt_views: int = Field(default=3, ge=1, le=64, description="ground-truth views: the input's K nearest by "
                          "`view_rule`")
    known_focal: bool = Field(default=True, description="the lift takes the input view's focal from the dataset "
                              "(generation.fov_x_deg is set from it); False keeps the config's assumed field of view")
    scale_source: Literal["auto", "depth", "points", "triangulation"] = Field(
        default="auto", description="what fixes the reconstruction's scale: the dataset's depth of the input view, "
        "its sparse points, or two-view triangulation with the nearest view (auto: the first one available)")
    refine_iterations: int = Field(default=500, ge=0, description="test-pose refinement: Adam steps per view (0: off)")
    refine_patience: int = Field(default=30, ge=0, description="stop a view's refinement once its lowest loss is "
                                 "this many steps old (0: run every step); the steps run are those of the full "
                                 "schedule (the learning rates decay over refine_iterations), so it only cuts the end "
                                 "short. 30: no view of fountain-P11 or dtu-scan24 ends with a higher loss than the "
                                 "full 200 steps give it (docs/evaluation.md)")
    refine_lr_rotation: float = Field(default=2e-3, gt=0, description="radians, cosine-decayed to 0")
    refine_lr_translation: float = Field(default=2e-3, gt=0, description="times the median depth of the Gaussians in "
                                         "front of the input camera (`bench splat --refine-poses`: of each "
                                         "held-out camera), cosine-decayed")
    lpips_nets: tuple[Literal["alex", "vgg"], ...] = Field(default=("alex", "vgg"), description="LPIPS backbones "
                                                           "scored when their weights are installed")


# --- the whole configuration ---------------------------------------------------------------------------------------

class LiftConfig(Settings):
    """All settings of one lift run; each field is one stage's settings, digested separately for caching."""

    name: str = Field(default="custom", description="preset name, for reports")
    trajectory: TrajectorySettings = Field(default_factory=lambda: TrajectorySettings.model_validate("official"))
    render: RenderSettings = Field(default_factory=RenderSettings)
    scene: SceneSettings = Field(default_factory=SceneSettings)
    distortion: DistortionSettings = Field(default_factory=DistortionSettings)
    generation: GenerationSettings = Field(default_factory=GenerationSettings)
    matching: MatchingSettings = Field(default_factory=MatchingSettings)
    alignment: AlignmentSettings = Field(default_factory=AlignmentSettings)
    depth: DepthSettings = Field(default_factory=DepthSettings)
    training: TrainingSettings = Field(default_factory=TrainingSettings)
    input: InputSettings = Field(default_factory=InputSettings)
    output: OutputSettings = Field(default_factory=OutputSettings)
    evaluation: EvaluationSettings = Field(default_factory=EvaluationSettings)


CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def preset_names() -> list[str]:
    """Return the names of the YAML presets shipped in configs/."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def _describe(error: dict[str, Any], model: type[BaseModel]) -> str:
    key = ".".join(str(p) for p in error["loc"])
    message = error["msg"].removeprefix("Value error, ")
    if not key:
        return message
    if error["type"] == "extra_forbidden":
        parent = model
        for part in error["loc"][:-1]:
            field = parent.model_fields.get(str(part)) if isinstance(part, str) else None
            ann = getattr(field, "annotation", None) if field else None
            parent = ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None
            if parent is None:
                break
        allowed = f"; allowed keys: {', '.join(parent.model_fields)}" if parent is not None else ""
        return f"unknown key '{key}'{allowed}"
    return f"key '{key}': {message} (got {error.get('input')!r})"


def validate_settings(model: type[BaseModel], data: Any, source: str) -> BaseModel:
    """Validate `data` as `model`; on failure raise ConfigError naming `source`, each bad key and what is allowed."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        lines = [_describe(e, model) for e in exc.errors()]
        raise ConfigError(f"{source}: invalid settings\n  " + "\n  ".join(lines)) from None


def _config_data(source: str | Path, seen: tuple[Path, ...] = ()) -> tuple[dict, Path]:
    """The settings mapping of a YAML file or preset and its path; a file naming `base: <preset or file>` is that
    config with the file's settings laid over it (mappings merged key by key, anything else replaced)."""
    path = Path(source)
    if not path.suffix:
        path = CONFIG_DIR / f"{source}.yaml"
        if not path.is_file():
            raise ConfigError(f"unknown config preset {str(source)!r}; allowed: {', '.join(preset_names())}, or a YAML path")
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found; pass an existing YAML file or a preset name")
    if path.resolve() in seen:
        raise ConfigError(f"{path}: its `base` chain comes back to it; a config cannot be its own base")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of stage names to settings")
    base = data.pop("base", None)
    if base is not None:
        under, _ = _config_data(path.parent / base if Path(str(base)).suffix else base, seen + (path.resolve(),))
        data = _laid_over(under, data)
    return data, path


def _laid_over(under: dict, over: dict) -> dict:
    out = dict(under)
    for key, value in over.items():
        out[key] = _laid_over(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


# The presets in configs/ that are settings for a lift, smallest first (ablation and bench-splat configure
# benchmarks' training instead).
LIFT_PRESETS = ("tiny", "cpu-small", "paper", "paper-viewcrafter")


def load_config(source: str | Path) -> LiftConfig:
    """Return the LiftConfig of a YAML file path or of a preset name in configs/ (e.g. `cpu-small`)."""
    data, path = _config_data(source)
    data.setdefault("name", path.stem)
    return validate_settings(LiftConfig, data, str(path))


def with_overrides(config: LiftConfig, assignments: list[str] | tuple[str, ...]) -> LiftConfig:
    """Return `config` with `key.path=value` assignments applied (values parsed as YAML: numbers, booleans, lists);
    raise ConfigError naming the assignment when it is malformed or the result is invalid."""
    data = config.model_dump(mode="json")
    for assignment in assignments:
        key, sep, raw = assignment.partition("=")
        parts = key.strip().split(".")
        if not sep or not all(parts):
            raise ConfigError(f"--set {assignment!r}: expected key=value, e.g. training.vanilla_iterations=200")
        node = data
        for depth, part in enumerate(parts[:-1]):
            if not isinstance(node.get(part), dict):
                where = ".".join(parts[:depth + 1])
                raise ConfigError(f"--set {assignment!r}: '{where}' is not a settings section; sections: "
                                  f"{', '.join(k for k, v in node.items() if isinstance(v, dict))}")
            node = node[part]
        try:
            node[parts[-1]] = yaml.safe_load(raw)
        except yaml.YAMLError as exc:
            raise ConfigError(f"--set {assignment!r}: the value is not valid YAML: {exc}") from None
    return validate_settings(LiftConfig, data, "--set " + " ".join(assignments))


def settings_digest(settings: BaseModel) -> str:
    """Return a stable 16-hex-digit digest of a settings object (its class name and canonical JSON values)."""
    payload = json.dumps(
        {"type": type(settings).__name__, "values": settings.model_dump(mode="json")},
        sort_keys=True,
        separators=(",", ":"),
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def _settings_model(annotation: Any) -> type[Settings] | None:
    """The settings model a field holds: its annotation, or the element type of a tuple of settings."""
    if isinstance(annotation, type) and issubclass(annotation, Settings):
        return annotation
    args = typing.get_args(annotation)
    return args[0] if args and isinstance(args[0], type) and issubclass(args[0], Settings) else None


@functools.cache
def setting_leaves(model: type[Settings] = LiftConfig, prefix: str = "") -> dict[str, Any]:
    """Every setting of `model` by its dotted path (`training.densification.every`), with its pydantic field: a
    section's fields, not the section; a tuple of settings (trajectory.directions) is one setting."""
    leaves = {}
    for name, field in model.model_fields.items():
        sub = field.annotation if isinstance(field.annotation, type) else None
        if sub is not None and issubclass(sub, Settings):
            leaves.update(setting_leaves(sub, f"{prefix}{name}."))
        else:
            leaves[f"{prefix}{name}"] = field
    return leaves


def setting_kind(path: str) -> str | None:
    """"path" for a setting that names a file or folder, "placement" for one that says where a stage runs, None for
    any other (NAMES_PATH, PLACEMENT)."""
    extra = setting_leaves()[path].json_schema_extra
    return extra.get("lift3d") if isinstance(extra, dict) else None


def value_at(data: dict, path: str) -> Any:
    """The value at dotted `path` of a config's `model_dump(mode="json")`."""
    for part in path.split("."):
        data = data[part]
    return data
