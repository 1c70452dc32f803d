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
    diffusers_to_sgm,
    load_pipeline,
    load_state_dict,
    motionctrl_rt,
    sgm_to_diffusers,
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


SETTINGS = MotionCtrlSettings(width=64, height=64, steps=2, device="cpu", decode_chunk=4)
PLAN = plan_trajectory(TrajectorySettings.model_validate({"preset": "official", "frames_per_clip": 4}))
ANCHOR = (np.random.default_rng(0).random((48, 80, 3)) * 255).astype(np.uint8)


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
    assert frames.shape == (4, 48, 80, 3) and frames.dtype == np.uint8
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


def test_rt_rows_scale_translation_like_motionctrl():
    c2w = PLAN.clip_c2w(PLAN.clip("up"))
    rt = motionctrl_rt(c2w, speed=2.0)
    assert np.allclose(rt[0], [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0])
    # Camera k moved up (-y) by 0.0875 k; the w2c translation is +0.0875 k in y, scaled by 1 * speed.
    assert rt[3, 7] == pytest.approx(3 * 0.0875 * 2.0, rel=1e-6)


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
    assert MotionCtrlGenerator(loaded, settings).generate(request()).shape == (4, 48, 80, 3)
    with pytest.raises(MotionCtrlError, match="does not exist"):
        load_pipeline(settings.model_copy(update={"checkpoint": str(tmp_path / "absent.ckpt")}))
    with pytest.raises(MotionCtrlError, match="not a diffusers pipeline folder"):
        load_pipeline(settings.model_copy(update={"base_dir": str(tmp_path)}))
