"""MotionCtrl-SVD with a tiny random SVD pipeline on the CPU: camera control wiring, checkpoint conversion, loading."""

import argparse

import numpy as np
import pytest
import torch

diffusers = pytest.importorskip("diffusers")

from lift_core.config import MotionCtrlSettings, TrajectorySettings  # noqa: E402
from lift_core.generation.base import clip_request  # noqa: E402
from lift_core.generation.motionctrl import (  # noqa: E402
    MotionCtrlError,
    MotionCtrlGenerator,
    add_camera_control,
    conditioning_image,
    diffusers_to_sgm,
    generation_size,
    load_pipeline,
    load_state_dict,
    motionctrl_rt,
    save_unet,
    sgm_to_diffusers,
    weights_dtype,
)
from lift_core.trajectory import plan_trajectory  # noqa: E402


def tiny_pipeline(seed=0):
    from diffusers import (
        AutoencoderKLTemporalDecoder,
        EulerDiscreteScheduler,
        StableVideoDiffusionPipeline,
        UNetSpatioTemporalConditionModel,
    )
    from transformers import CLIPImageProcessor, CLIPVisionConfig, CLIPVisionModelWithProjection

    torch.manual_seed(seed)
    unet = UNetSpatioTemporalConditionModel(
        sample_size=8, in_channels=8, out_channels=4, block_out_channels=(32, 64), layers_per_block=1,
        down_block_types=("CrossAttnDownBlockSpatioTemporal", "DownBlockSpatioTemporal"),
        up_block_types=("UpBlockSpatioTemporal", "CrossAttnUpBlockSpatioTemporal"), addition_time_embed_dim=8,
        projection_class_embeddings_input_dim=24, cross_attention_dim=32, num_attention_heads=(2, 4), num_frames=4)
    vae = AutoencoderKLTemporalDecoder(block_out_channels=(32, 32), layers_per_block=1,
                                       down_block_types=("DownEncoderBlock2D", "DownEncoderBlock2D"))
    encoder = CLIPVisionModelWithProjection(CLIPVisionConfig(hidden_size=32, projection_dim=32, num_hidden_layers=2,
                                                             num_attention_heads=2, image_size=224, patch_size=56,
                                                             intermediate_size=37))
    scheduler = EulerDiscreteScheduler(beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear",
                                       prediction_type="v_prediction", use_karras_sigmas=True, steps_offset=1,
                                       timestep_spacing="leading", interpolation_type="linear")
    return StableVideoDiffusionPipeline(vae=vae, image_encoder=encoder, unet=unet, scheduler=scheduler,
                                        feature_extractor=CLIPImageProcessor(crop_size=224, size=224))


SETTINGS = MotionCtrlSettings(steps=2, device="cpu", decode_chunk=4)
PLAN = plan_trajectory(TrajectorySettings.model_validate({"preset": "official", "frames_per_clip": 4}))
# 130 x 70 generates at 128 x 64: MotionCtrl's rounding down to multiples of 64.
ANCHOR = (np.random.default_rng(0).random((70, 130, 3)) * 255).astype(np.uint8)


def request(clip="left/up"):
    return clip_request(PLAN, PLAN.clip(clip), ANCHOR, np.eye(3), seed=5)


def plain_svd_frames(pipe):
    """What plain SVD produces for the same call (frames 1.., uint8, at the anchor's size)."""
    from lift_core.generation import motionctrl

    class Plain(MotionCtrlGenerator):
        def __init__(self, pipe, settings):
            self.pipe, self.settings = pipe, settings

    pipe.unet._motionctrl_camera = motionctrl._CameraPoses()
    try:
        return Plain(pipe, SETTINGS).generate(request())
    finally:
        del pipe.unet._motionctrl_camera


def test_every_temporal_block_gets_a_cc_projection():
    from diffusers.models.attention import TemporalBasicTransformerBlock

    pipe = tiny_pipeline()
    blocks = [m for m in pipe.unet.modules() if isinstance(m, TemporalBasicTransformerBlock)]
    assert add_camera_control(pipe.unet) == len(blocks) == 4
    for block in blocks:
        assert block.cc_projection.in_features == block.cc_projection.out_features + 12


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
    assert len(seen) == 4
    rt = torch.from_numpy(motionctrl_rt(PLAN.clip_c2w(PLAN.clip("left/up")), 1.0))
    for features in seen.values():
        assert features.shape[1:] == (4, 12)
        assert torch.allclose(features, rt.expand_as(features), atol=1e-6)


# The last frame's relative translation that MotionCtrl's get_RT (main/inference/motionctrl_cmcm.py, branch svd) feeds
# the UNet for the published LiftImage3D camera files (motionctrlsvd/examples/camera_poses/test_camera_*.json): the
# files' absolute w2c translations scaled by [3, 1, 4] * speed first, made relative to frame 0 after.
UPSTREAM_LAST_TRANSLATION = {
    ("right", 1.0): (-4.0803, 0.0, 2.8863), ("right", 1.6): (-6.5284, 0.0, 4.6182),    # Round-RI_90
    ("left", 1.0): (4.0803, 0.0, 2.8863), ("left", 1.6): (6.5284, 0.0, 4.6182),        # Round-RI_f90
    ("up", 1.0): (0.0, 1.3125, 0.0), ("up", 1.6): (0.0, 2.1, 0.0),                      # U
    ("down", 1.0): (0.0, -1.3125, 0.0), ("down", 1.6): (0.0, -2.1, 0.0),                # D
}
# Frame 15 of test_camera_Round-RI_90.json (frame 0 is [I | (0, 0, 1.7)]): its rotation is the relative one.
UPSTREAM_ROUND_RI_90_R15 = np.array([[0.0980171, 0, 0.9951847], [0, 1, 0], [-0.9951847, 0, 0.0980171]])


@pytest.mark.parametrize("direction,speed", sorted(UPSTREAM_LAST_TRANSLATION))
def test_rt_rows_equal_motionctrl_get_rt_on_the_published_camera_files(direction, speed):
    official = plan_trajectory(TrajectorySettings.model_validate("official"))
    for clip_id in (direction, "left/" + direction if direction != "right" else "up/right"):
        rt = motionctrl_rt(official.clip_c2w(official.clip(clip_id)), speed).reshape(16, 3, 4)
        assert np.allclose(rt[0], np.eye(3, 4), atol=1e-7)
        assert np.allclose(rt[15, :, 3], UPSTREAM_LAST_TRANSLATION[direction, speed], atol=1e-4)
    if direction == "right":
        assert np.allclose(rt[15, :, :3], UPSTREAM_ROUND_RI_90_R15, atol=1e-6)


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
    assert np.allclose(np.array(out["rt"]["right"])[15, [3, 7, 11]], UPSTREAM_LAST_TRANSLATION["right", 1.6],
                       atol=1e-4)
    assert main(["plan", "--preset", "official", "--speed", "2", "--json"]) == 2


def test_unet_is_conditioned_on_motionctrls_fps_id_not_diffusers_fps_minus_one():
    pipe = tiny_pipeline()
    add_camera_control(pipe.unet)
    seen = []
    pipe.unet.register_forward_pre_hook(lambda m, a, kw: seen.append(kw["added_time_ids"].clone()), with_kwargs=True)
    settings = SETTINGS.model_copy(update={"fps": 10, "motion_bucket_id": 100, "cond_aug": 0.1, "steps": 1})
    MotionCtrlGenerator(pipe, settings).generate(request())
    assert seen and all(torch.allclose(ids, torch.tensor([10.0, 100.0, 0.1])) for ids in seen for ids in ids)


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


def test_conditioning_image_is_motionctrls_cover_resize_centre_crop_and_round_down():
    from PIL import Image

    rng = np.random.default_rng(1)
    wide = (rng.random((64, 96, 3)) * 255).astype(np.uint8)
    # Covering 64 x 64 needs no resize: the centre crop keeps columns 16..79.
    assert np.array_equal(np.asarray(conditioning_image(wide, 64, 64)), wide[:, 16:80])
    # Same aspect: a bilinear resize; a size off the 64 grid is then resized (bicubic) to the multiple below.
    big = (rng.random((100, 200, 3)) * 255).astype(np.uint8)
    expected = Image.fromarray(big).resize((128, 64), Image.BILINEAR)
    assert np.array_equal(np.asarray(conditioning_image(big, 128, 64)), np.asarray(expected))
    odd = conditioning_image(ANCHOR, 130, 70)
    assert odd.size == (128, 64)
    assert np.array_equal(np.asarray(odd), np.asarray(Image.fromarray(ANCHOR).resize((128, 64), Image.BICUBIC)))


def test_sgm_checkpoint_round_trip_and_known_names():
    pipe = tiny_pipeline()
    add_camera_control(pipe.unet)
    sgm = diffusers_to_sgm(pipe.unet)
    assert "model.diffusion_model.input_blocks.1.1.time_stack.0.cc_projection.weight" in sgm
    assert "model.diffusion_model.input_blocks.0.0.weight" in sgm
    assert "model.diffusion_model.middle_block.1.time_pos_embed.0.weight" in sgm
    assert "model.diffusion_model.input_blocks.2.0.op.weight" in sgm
    assert "model.diffusion_model.output_blocks.1.1.conv.weight" in sgm          # upsampler after a plain up block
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
    with pytest.raises(MotionCtrlError, match="allow_pickle: true"):
        load_state_dict(path, allow_pickle=False)
    assert torch.equal(load_state_dict(path, allow_pickle=True)["w"], torch.ones(2))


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


def test_weights_without_camera_control_are_refused(tmp_path):
    pipe = tiny_pipeline()
    pipe.save_pretrained(tmp_path / "svd")
    plain_svd = diffusers_to_sgm(tiny_pipeline(seed=3).unet)             # a plain SVD UNet in the sgm layout
    torch.save({"state_dict": plain_svd}, tmp_path / "svd.ckpt")
    settings = SETTINGS.model_copy(update={"base_dir": str(tmp_path / "svd"), "checkpoint": str(tmp_path / "svd.ckpt")})
    with pytest.raises(MotionCtrlError, match=r"no camera-control weights for 8 cc_projection keys.*plain SVD"):
        load_pipeline(settings)
    controlled = tiny_pipeline(seed=4)
    add_camera_control(controlled.unet)
    save_unet(controlled, tmp_path / "unet")
    (tmp_path / "unet" / "cc_projection.safetensors").unlink()
    with pytest.raises(MotionCtrlError, match="no camera-control weights for 8 cc_projection keys"):
        load_pipeline(settings.model_copy(update={"unet_dir": str(tmp_path / "unet")}))


def test_float16_weights_load_from_the_fp16_variant(tmp_path):
    assert weights_dtype(SETTINGS) == torch.float32
    assert weights_dtype(SETTINGS.model_copy(update={"device": "cuda"})) == torch.float16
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
