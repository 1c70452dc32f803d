"""MotionCtrl-SVD with a tiny random SVD pipeline on the CPU: camera-control wiring, the conditioning geometry, the
precision, checkpoint conversion and loading. tests/test_motionctrl_upstream.py holds it to MotionCtrl's own code."""

import argparse
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from lift_core.checkpoints import CheckpointError
from lift_core.config import MotionCtrlSettings, TrajectorySettings
from lift_core.generation.base import clip_request
from lift_core.generation.motionctrl import (
    MotionCtrlError,
    MotionCtrlGenerator,
    Precision,
    _CameraPoses,
    add_camera_control,
    conditioning_image,
    diffusers_to_sgm,
    generation_size,
    load_pipeline,
    load_state_dict,
    motionctrl_rt,
    precision_of,
    save_unet,
    sgm_to_diffusers,
)
from lift_core.trajectory import plan_trajectory
from tests.motionctrl_tiny import tiny_pipeline as _tiny_pipeline
from tests.upstream import require_module

upstream = pytest.mark.upstream          # the tests that build diffusers' and transformers' networks


def tiny_pipeline(seed=0):
    require_module("diffusers")
    return _tiny_pipeline(seed)


SETTINGS = MotionCtrlSettings(steps=2, device="cpu", decode_chunk=4)
PLAN = plan_trajectory(TrajectorySettings.model_validate({"preset": "official", "frames_per_clip": 4}))
# 130 x 70 generates at 128 x 64: MotionCtrl's rounding down to multiples of 64.
ANCHOR = (np.random.default_rng(0).random((70, 130, 3)) * 255).astype(np.uint8)


def request(clip="left/up"):
    return clip_request(PLAN, PLAN.clip(clip), ANCHOR, np.eye(3), seed=5)


def plain_svd_frames(pipe):
    """What plain SVD produces for the same call (frames 1.., uint8, at the anchor's size)."""
    pipe.unet._motionctrl_camera = _CameraPoses()
    try:
        return MotionCtrlGenerator(pipe, SETTINGS).generate(request())
    finally:
        del pipe.unet._motionctrl_camera


@upstream
def test_every_temporal_block_gets_a_cc_projection():
    from diffusers.models.attention import TemporalBasicTransformerBlock

    pipe = tiny_pipeline()
    blocks = [m for m in pipe.unet.modules() if isinstance(m, TemporalBasicTransformerBlock)]
    assert add_camera_control(pipe.unet) == len(blocks) == 6          # 2 down, 1 middle, 3 up
    for block in blocks:
        assert block.cc_projection.in_features == block.cc_projection.out_features + 12


@upstream
def test_identity_projection_equals_plain_svd_and_perturbed_differs():
    pipe = tiny_pipeline()
    plain = plain_svd_frames(pipe)
    add_camera_control(pipe.unet)
    gen = MotionCtrlGenerator(pipe, SETTINGS)
    frames = gen.generate(request())
    assert frames.shape == (4, 70, 130, 3) and frames.dtype == np.uint8
    assert np.array_equal(frames[0], ANCHOR)
    assert np.array_equal(frames, plain)
    torch.manual_seed(1)
    for m in pipe.unet.modules():
        if hasattr(m, "cc_projection"):
            with torch.no_grad():
                m.cc_projection.weight[:, -12:] = torch.randn_like(m.cc_projection.weight[:, -12:])
    assert np.abs(gen.generate(request()).astype(int) - plain).mean() > 0.5


@upstream
def test_rt_reaches_every_block_repeated_for_guidance():
    pipe = tiny_pipeline()
    add_camera_control(pipe.unet)
    seen = {}

    def record(name):
        def hook(module, inputs, output):
            seen.setdefault(name, inputs[0][..., -12:].clone())   # returns None: the output is left alone
        return hook

    for name, m in pipe.unet.named_modules():
        if name.endswith("cc_projection"):
            m.register_forward_hook(record(name))
    MotionCtrlGenerator(pipe, SETTINGS).generate(request())
    assert len(seen) == 6
    rt = torch.from_numpy(motionctrl_rt(PLAN.clip_c2w(PLAN.clip("left/up")), 1.0))
    for features in seen.values():
        assert features.shape[1:] == (4, 12)
        assert torch.allclose(features, rt.expand_as(features), atol=1e-6)


def test_plan_command_prints_the_rows_the_generator_feeds(capsys):
    import json

    from flows.cli import main

    assert main(["plan", "--preset", "official", "--motionctrl-rt", "--speed", "1.6", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["clips"] == 16 and len(out["rt"]) == 16 and out["speed"] == 1.6
    official = plan_trajectory(TrajectorySettings.model_validate("official"))
    for clip in official.clips:
        rows = np.array(out["rt"][clip.id])
        assert rows.shape == (16, 12)
        assert np.array_equal(rows, motionctrl_rt(official.clip_c2w(clip), 1.6).astype(np.float64))
    assert main(["plan", "--preset", "official", "--speed", "2", "--json"]) == 2


@upstream
def test_unet_is_conditioned_on_motionctrls_fps_id_not_diffusers_fps_minus_one():
    pipe = tiny_pipeline()
    add_camera_control(pipe.unet)
    seen = []
    pipe.unet.register_forward_pre_hook(lambda m, a, kw: seen.append(kw["added_time_ids"].clone()), with_kwargs=True)
    settings = SETTINGS.model_copy(update={"fps": 10, "motion_bucket_id": 100, "cond_aug": 0.1, "steps": 1})
    MotionCtrlGenerator(pipe, settings).generate(request())
    assert seen and all(torch.allclose(ids, torch.tensor([10.0, 100.0, 0.1])) for ids in seen for ids in ids)


@upstream
def test_each_denoising_step_is_reported_and_a_raising_callback_stops_the_clip():
    pipe = tiny_pipeline()
    add_camera_control(pipe.unet)
    settings = SETTINGS.model_copy(update={"steps": 3})
    steps, calls = [], []
    pipe.unet.register_forward_pre_hook(lambda m, a: calls.append(1))
    frames = MotionCtrlGenerator(pipe, settings).generate(
        clip_request(PLAN, PLAN.clip("left/up"), ANCHOR, np.eye(3), seed=5, on_step=lambda k, n: steps.append((k, n))))
    assert steps == [(1, 3), (2, 3), (3, 3)] and frames.shape == (4, 70, 130, 3)
    assert pipe.unet._motionctrl_camera.rt is None

    class Stop(Exception):
        pass

    def stop_after_one(k, n):
        raise Stop

    calls.clear()
    with pytest.raises(Stop):
        MotionCtrlGenerator(pipe, settings).generate(
            clip_request(PLAN, PLAN.clip("left/up"), ANCHOR, np.eye(3), seed=5, on_step=stop_after_one))
    assert len(calls) == 1 and pipe.unet._motionctrl_camera.rt is None      # one UNet call, the camera cleared


def test_generation_size_follows_the_anchor_rounded_to_64_and_refuses_another_aspect():
    assert generation_size((768, 1024), SETTINGS) == (1024, 768)
    assert generation_size((683, 1024), SETTINGS) == (1024, 640)          # MotionCtrl's "not divisible by 64" resize
    sized = SETTINGS.model_copy(update={"width": 512, "height": 384})
    assert generation_size((768, 1024), sized) == (512, 384)
    with pytest.raises(MotionCtrlError, match="another aspect ratio.*set both to null"):
        generation_size((576, 1024), sized)
    with pytest.raises(MotionCtrlError, match="both generation.motionctrl.width and height"):
        generation_size((576, 1024), SETTINGS.model_copy(update={"width": 512}))
    with pytest.raises(MotionCtrlError, match="at least 64 pixels"):
        generation_size((48, 80), SETTINGS)


def test_conditioning_image_is_a_whole_image_resize_never_a_crop():
    from PIL import Image

    rng = np.random.default_rng(1)
    big = (rng.random((100, 200, 3)) * 255).astype(np.uint8)
    sized = SETTINGS.model_copy(update={"width": 128, "height": 64})
    expected = Image.fromarray(big).resize((128, 64), Image.BILINEAR)         # MotionCtrl's --transform resize
    assert np.array_equal(np.asarray(conditioning_image(big, sized)), np.asarray(expected))
    odd = conditioning_image(ANCHOR, SETTINGS)                                 # null sizes: MotionCtrl's own rounding
    assert odd.size == (128, 64)
    assert np.array_equal(np.asarray(odd), np.asarray(Image.fromarray(ANCHOR).resize((128, 64), Image.BICUBIC)))
    on_grid = ANCHOR[:64, :128]
    assert np.array_equal(np.asarray(conditioning_image(on_grid, SETTINGS)), on_grid)


class EchoPipeline:
    """A stand-in pipeline whose every frame is its conditioning image, as a perfect generator renders a static scene
    (no camera motion): `sample` hands the image on as its latents and `decode_latents` gives them back."""

    def __init__(self):
        self.unet = SimpleNamespace(_motionctrl_camera=_CameraPoses())
        self.vae = SimpleNamespace(dtype=torch.float32)

    def __call__(self, image, num_frames, output_type, **kwargs):
        assert output_type == "latent"
        x = torch.from_numpy(np.array(image)).permute(2, 0, 1).float() / 127.5 - 1.0
        return SimpleNamespace(frames=x[None, None].repeat(1, num_frames, 1, 1, 1))

    def decode_latents(self, latents, num_frames, decode_chunk_size):
        return latents.permute(0, 2, 1, 3, 4)                                 # [B, C, T, H, W], as diffusers'


def ramp_scale(frame: np.ndarray, reference: np.ndarray, channel: int, axis: int) -> float:
    """How much larger `frame` shows a linear ramp (in `channel`, along image `axis`) than `reference` does, from the
    ramps' slopes over the central 80 %."""
    def slope(image):
        profile = image[..., channel].astype(np.float64).mean(axis=1 - axis)
        n = len(profile)
        x = np.arange(n)[n // 10: n - n // 10]
        return np.polyfit(x, profile[x], 1)[0]
    return slope(reference) / slope(frame)


@pytest.mark.parametrize("size", [(1024, 683), (128, 96), (1024, 576)])
def test_frame_one_of_a_static_scene_lines_up_with_frame_zero(size):
    W, H = size
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    anchor = np.stack([255 * u / (W - 1), 255 * v / (H - 1), np.full((H, W), 128.0)], axis=-1).round().astype(np.uint8)
    plan = plan_trajectory(TrajectorySettings.model_validate("tiny"))
    frames = MotionCtrlGenerator(EchoPipeline(), SETTINGS).generate(
        clip_request(plan, plan.clip("right"), anchor, np.eye(3), seed=0))
    assert frames.shape == (4, H, W, 3) and np.array_equal(frames[0], anchor)
    assert abs(ramp_scale(frames[1], frames[0], 0, 1) - 1.0) < 0.005         # horizontal scale
    assert abs(ramp_scale(frames[1], frames[0], 1, 0) - 1.0) < 0.005         # vertical scale
    centre = (slice(H // 4, 3 * H // 4), slice(W // 4, 3 * W // 4))
    assert np.abs(frames[1][centre].astype(int) - anchor[centre]).mean() < 1.0     # and no shift


@upstream
def test_sgm_checkpoint_round_trip_and_known_names():
    pipe = tiny_pipeline()
    add_camera_control(pipe.unet)
    sgm = diffusers_to_sgm(pipe.unet)
    assert "model.diffusion_model.input_blocks.1.1.time_stack.0.cc_projection.weight" in sgm
    assert "model.diffusion_model.input_blocks.0.0.weight" in sgm
    assert "model.diffusion_model.middle_block.1.time_pos_embed.0.weight" in sgm
    assert "model.diffusion_model.input_blocks.3.0.op.weight" in sgm             # downsampler after two resnets
    assert "model.diffusion_model.output_blocks.2.1.conv.weight" in sgm          # upsampler after a plain up block
    assert "model.diffusion_model.input_blocks.1.0.time_stack.in_layers.2.weight" in sgm
    back = sgm_to_diffusers({**sgm, "first_stage_model.decoder.conv_in.weight": torch.zeros(1)}, pipe.unet)
    state = pipe.unet.state_dict()
    assert set(back) == set(state) and all(torch.equal(back[k], state[k]) for k in state)
    broken = dict(sgm)
    del broken["model.diffusion_model.out.2.weight"]
    broken["model.diffusion_model.input_blocks.9.9.bogus"] = torch.zeros(1)
    with pytest.raises(MotionCtrlError, match=r"unknown keys \['input_blocks.9.9.bogus'\].*missing keys \['out.2.weight'\]"):
        sgm_to_diffusers(broken, pipe.unet)


def test_pickled_checkpoints_are_refused_unless_allowed(tmp_path):
    path = tmp_path / "motionctrl_svd.ckpt"
    torch.save({"state_dict": {"w": torch.ones(2)}, "args": argparse.Namespace(lr=1)}, path)
    with pytest.raises(CheckpointError, match="allow_pickle: true"):
        load_state_dict(path, allow_pickle=False)
    assert torch.equal(load_state_dict(path, allow_pickle=True)["w"], torch.ones(2))


@upstream
def test_load_pipeline_from_a_base_folder_and_an_sgm_checkpoint(tmp_path):
    pipe = tiny_pipeline()
    pipe.save_pretrained(tmp_path / "svd")
    trained = tiny_pipeline(seed=3)
    add_camera_control(trained.unet)
    torch.save({"state_dict": diffusers_to_sgm(trained.unet)}, tmp_path / "motionctrl_svd.ckpt")
    settings = SETTINGS.model_copy(update={"base_dir": str(tmp_path / "svd"),
                                           "checkpoint": str(tmp_path / "motionctrl_svd.ckpt")})
    loaded = load_pipeline(settings)
    for k, v in trained.unet.state_dict().items():
        assert torch.equal(loaded.unet.state_dict()[k], v)
    assert MotionCtrlGenerator(loaded, settings).generate(request()).shape == (4, 70, 130, 3)
    with pytest.raises(MotionCtrlError, match="does not exist"):
        load_pipeline(settings.model_copy(update={"checkpoint": str(tmp_path / "absent.ckpt")}))
    with pytest.raises(MotionCtrlError, match="not a diffusers pipeline folder"):
        load_pipeline(settings.model_copy(update={"base_dir": str(tmp_path)}))


@upstream
def test_weights_without_camera_control_are_refused(tmp_path):
    pipe = tiny_pipeline()
    pipe.save_pretrained(tmp_path / "svd")
    plain_svd = diffusers_to_sgm(tiny_pipeline(seed=3).unet)             # a plain SVD UNet in the sgm layout
    torch.save({"state_dict": plain_svd}, tmp_path / "svd.ckpt")
    settings = SETTINGS.model_copy(update={"base_dir": str(tmp_path / "svd"), "checkpoint": str(tmp_path / "svd.ckpt")})
    with pytest.raises(MotionCtrlError, match=r"no camera-control weights for 12 cc_projection keys.*plain SVD"):
        load_pipeline(settings)
    controlled = tiny_pipeline(seed=4)
    add_camera_control(controlled.unet)
    save_unet(controlled, tmp_path / "unet")
    (tmp_path / "unet" / "cc_projection.safetensors").unlink()
    with pytest.raises(MotionCtrlError, match="no camera-control weights for 12 cc_projection keys"):
        load_pipeline(settings.model_copy(update={"unet_dir": str(tmp_path / "unet")}))


def test_precision_is_motionctrls_by_default_and_float16_saves_memory():
    assert precision_of(SETTINGS) == Precision(torch.float32, None)
    on_cuda = SETTINGS.model_copy(update={"device": "cuda:0"})
    assert precision_of(on_cuda) == Precision(torch.float32, torch.float16)       # MotionCtrl's autocast
    assert precision_of(on_cuda.model_copy(update={"dtype": "float16"})) == Precision(torch.float16, None)
    assert precision_of(on_cuda.model_copy(update={"dtype": "float32"})) == Precision(torch.float32, None)


@upstream
def test_under_autocast_the_unet_runs_in_half_precision_and_the_vae_decodes_outside_it():
    """The CUDA default's code path, with the CPU's autocast dtype (bfloat16) standing in for float16."""
    pipe = tiny_pipeline()
    add_camera_control(pipe.unet)
    generator = MotionCtrlGenerator(pipe, SETTINGS)
    generator.precision = Precision(torch.float32, torch.bfloat16)
    seen = {}

    def record(name):
        def hook(module, inputs, output=None):      # returns None: inputs and outputs are left alone
            seen.setdefault(name, (torch.is_autocast_enabled("cpu"), (inputs[0] if output is None else output).dtype))
        return hook

    pipe.unet.conv_in.register_forward_hook(record("unet"))
    pipe.vae.decoder.register_forward_pre_hook(record("decoder"))
    image = conditioning_image(ANCHOR, SETTINGS)
    rt = torch.from_numpy(motionctrl_rt(PLAN.clip_c2w(PLAN.clip("left")), 1.0))[None]
    latents = generator.sample(image, rt, seed=0)
    frames = generator.decode(latents)
    assert seen == {"unet": (True, torch.bfloat16), "decoder": (False, torch.float32)}
    assert latents.dtype == torch.float32 and frames.shape == (4, 64, 128, 3) and frames.dtype == np.uint8
    assert pipe.unet.forward.__func__ is type(pipe.unet).forward                  # the autocast wrapper is gone


@upstream
def test_float16_weights_load_from_the_fp16_variant(tmp_path):
    pipe = tiny_pipeline()
    pipe.save_pretrained(tmp_path / "svd", variant="fp16")
    trained = tiny_pipeline(seed=3)
    add_camera_control(trained.unet)
    torch.save({"state_dict": diffusers_to_sgm(trained.unet)}, tmp_path / "motionctrl_svd.ckpt")
    settings = SETTINGS.model_copy(update={"base_dir": str(tmp_path / "svd"), "dtype": "float16",
                                           "checkpoint": str(tmp_path / "motionctrl_svd.ckpt")})
    loaded = load_pipeline(settings)
    assert loaded.unet.dtype == torch.float16 and loaded.vae.dtype == torch.float16
    for k, v in trained.unet.state_dict().items():
        assert torch.equal(loaded.unet.state_dict()[k], v.half())
