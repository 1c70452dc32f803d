"""The `viewcrafter` backend held to ViewCrafter's own code (Drexubery/ViewCrafter, the pinned copy in
../shared/upstream): a tiny model built by its config targets (tests/viewcrafter_tiny.py), loaded by the backend and
by upstream's `ViewCrafter.setup_diffusion`, sampled by the backend and by upstream's `ViewCrafter.run_diffusion`
from the same seed; the conditioning renders, the checks on clips and files, and a whole lift through the flow.

lvdm's DDIM sampler puts its schedule on CUDA (`register_buffer`); on this CPU the tests keep it on the model's device
(`on_cpu`), which changes no number."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from lift_core.cameras import make_c2w
from lift_core.checkpoints import CheckpointError
from lift_core.config import ViewCrafterSettings
from lift_core.generation import viewcrafter as vc
from lift_core.generation.base import ClipRequest
from tests.upstream import viewcrafter_module, viewcrafter_root
from tests.viewcrafter_tiny import random_checkpoint, write_stand_in_config

pytestmark = pytest.mark.upstream

SIZE = (64, 128)            # (h, w) the tests render at in place of the release's 576 x 1024
POINTS = (32, 64)           # (h, w) the points are rasterised at in place of 288 x 512


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> dict:
    root = viewcrafter_root()
    folder = tmp_path_factory.mktemp("viewcrafter")
    config = write_stand_in_config(root, folder / "tiny.yaml")
    return {"root": root, "config": config, "checkpoint": random_checkpoint(root, config, folder / "model.ckpt")}


@pytest.fixture
def on_cpu(monkeypatch):
    """lvdm's DDIM sampler keeps its schedule where the model is (it moves it to CUDA)."""
    import lvdm.models.samplers.ddim as ddim

    monkeypatch.setattr(ddim.DDIMSampler, "register_buffer", lambda self, name, attr: setattr(self, name, attr))


def settings_of(tiny: dict, **values) -> ViewCrafterSettings:
    return ViewCrafterSettings(**{"code_dir": str(tiny["root"]), "checkpoint": str(tiny["checkpoint"]),
                                  "config": str(tiny["config"]), "device": "cpu", "steps": 3, **values})


def upstream_viewcrafter(tiny: dict, settings: ViewCrafterSettings, frames: int):
    """Upstream's ViewCrafter object with only its diffusion model set up, by its own `setup_diffusion`, from its
    own command-line defaults (configs/infer_config.py) plus the tiny files."""
    script = viewcrafter_module("viewcrafter.py", "viewcrafter_script")
    parser = viewcrafter_module("configs/infer_config.py", "viewcrafter_infer_config").get_parser()
    opts = parser.parse_args(["--ckpt_path", str(tiny["checkpoint"]), "--config", str(tiny["config"]),
                              "--device", "cpu", "--ddim_steps", str(settings.steps), "--height", str(SIZE[0]),
                              "--width", str(SIZE[1]), "--video_length", str(frames)])
    pvd = script.ViewCrafter.__new__(script.ViewCrafter)
    pvd.opts, pvd.device = opts, opts.device
    pvd.setup_diffusion()
    return pvd, opts


def test_the_defaults_are_viewcrafters_own_inference_settings():
    opts = viewcrafter_module("configs/infer_config.py", "viewcrafter_infer_config").get_parser().parse_args([])
    s = ViewCrafterSettings()
    assert (s.steps, s.eta, s.guidance, s.guidance_rescale) == (opts.ddim_steps, opts.ddim_eta,
                                                                 opts.unconditional_guidance_scale,
                                                                 opts.guidance_rescale)
    assert (s.timestep_spacing, s.frame_stride, s.prompt, s.perframe_ae) == (opts.timestep_spacing,
                                                                           opts.frame_stride, opts.prompt,
                                                                           opts.perframe_ae)
    assert vc.frames_per_clip(s) == opts.video_length and vc.render_size(s) == (opts.height, opts.width)


def test_the_model_config_is_upstreams_with_the_encoders_built_without_downloads():
    root = viewcrafter_root()
    for model, size in (("ViewCrafter_25", [72, 128]), ("ViewCrafter_25_512", [40, 64])):
        config = vc.model_config(ViewCrafterSettings(code_dir=str(root), model=model))
        assert list(config.params.image_size) == size          # the latents of the release's renders
        assert config.params.unet_config.params.use_checkpoint is False
        assert config.params.cond_stage_config.params.version is None
        assert config.params.img_cond_stage_config.params.version is None
        assert config.params.cond_stage_config.params.layer == "penultimate"      # the rest as upstream has it


def test_loading_gives_the_model_upstreams_setup_diffusion_gives(tiny, on_cpu):
    settings = settings_of(tiny)
    _, model = vc.load_model(settings)
    pvd, _ = upstream_viewcrafter(tiny, settings, 25)
    ours, theirs = model.state_dict(), pvd.diffusion.state_dict()
    assert ours.keys() == theirs.keys()
    assert all(torch.equal(ours[k], theirs[k]) for k in ours)
    assert model.perframe_ae is pvd.diffusion.perframe_ae is True


@pytest.mark.parametrize("frames", [25, 16])
def test_sampling_equals_upstreams_run_diffusion_from_the_same_seed(tiny, on_cpu, frames):
    settings = settings_of(tiny)
    code, model = vc.load_model(settings)
    generator = vc.ViewCrafterGenerator(code, model, settings, depth_of=None)
    pvd, opts = upstream_viewcrafter(tiny, settings, frames)
    renders = torch.rand((frames, *SIZE, 3), generator=torch.Generator().manual_seed(1))
    steps = []
    ours = generator.sample(renders, seed=7, on_step=lambda done, total: steps.append((done, total)))
    torch.manual_seed(7)
    theirs = pvd.run_diffusion(renders)
    assert ours.shape == theirs.shape == (frames, *SIZE, 3)
    assert (ours - theirs).abs().max() < 1e-3
    assert ours.std() > 0.05                                 # not a constant
    assert steps == [(k, 3) for k in (1, 2, 3)]
    other = generator.sample(renders, seed=8)                # the seed matters, and so do the renders
    assert (other - ours).abs().max() > 1e-2
    assert (generator.sample(renders.flip(2), seed=7) - ours).abs().max() > 1e-2


def plane_request(frames: int, size=(48, 80)) -> ClipRequest:
    rng = np.random.default_rng(0)
    anchor = rng.integers(0, 255, size=(*size, 3), dtype=np.uint8)
    K = np.array([[60.0, 0, size[1] / 2], [0, 60.0, size[0] / 2], [0, 0, 1]])
    c2w = np.stack([make_c2w(np.eye(3), [0.02 * k, 0, 0]) for k in range(frames)])
    return ClipRequest(anchor=anchor, K=K, c2w=c2w, anchor_c2w=np.eye(4), stamps=np.zeros((frames, 2)), seed=3,
                       clip_id="right")


def test_a_clip_is_the_anchor_then_frames_from_renders_at_the_release_size(tiny, on_cpu, monkeypatch):
    monkeypatch.setitem(vc.MODELS, "ViewCrafter_25", ("inference_pvd_1024.yaml", 25, SIZE, POINTS))
    settings = settings_of(tiny, steps=2, points="depth")
    generator = vc.ViewCrafterGenerator(*vc.load_model(settings), settings,
                                        depth_of=lambda image: np.full(image.shape[:2], 0.96, np.float32))
    seen = []
    sample = generator.sample
    monkeypatch.setattr(generator, "sample", lambda renders, seed, on_step=None: seen.append(renders) or
                        sample(renders, seed, on_step))
    request = plane_request(25)
    frames = generator.generate(request)
    assert frames.shape == (25, 48, 80, 3) and frames.dtype == np.uint8
    assert np.array_equal(frames[0], request.anchor)
    renders = seen[0].numpy()
    assert renders.shape == (25, *SIZE, 3)
    # A plane 0.96 ahead seen from 0.02 k to the right, rasterised at 32 x 64 (focal 60 x 64 / 80 = 48): the anchor's
    # points move 48 x 0.02 k / 0.96 = k pixels left, onto pixel centres, and the right edge opens a hole of 2 k
    # columns at the release's 128.
    assert np.abs(renders[0] - vc._resize(request.anchor, SIZE) / 255.0).max() < 1e-6
    assert (renders[24][:, -40:] == 0).all(axis=-1).mean() > 0.9
    assert (renders[24][:, :-56] == 0).all(axis=-1).mean() < 0.01
    points = vc._resize(request.anchor, POINTS).astype(np.float32) / 255.0
    expected = torch.nn.functional.interpolate(torch.from_numpy(points[:, 1:40]).permute(2, 0, 1)[None],
                                               scale_factor=2, mode="bilinear", align_corners=False)
    assert np.abs(renders[1][2:-2, 2:76] - expected[0].permute(1, 2, 0).numpy()[2:-2, 2:76]).max() < 1e-5


def test_a_clip_of_another_length_than_the_release_makes_is_refused_naming_both(tiny, on_cpu):
    settings = settings_of(tiny)
    generator = vc.ViewCrafterGenerator(*vc.load_model(settings), settings, depth_of=None)
    with pytest.raises(vc.ViewCrafterError, match=r"ViewCrafter_25 makes 25 frames.*'right'.*has 16.*"
                                                   r"frames_per_clip: 25"):
        generator.generate(plane_request(16))


def test_missing_or_wrong_files_are_errors_naming_the_setting(tiny, tmp_path, on_cpu):
    with pytest.raises(vc.ViewCrafterError, match="code_dir is not set"):
        vc.load_model(ViewCrafterSettings(checkpoint=str(tiny["checkpoint"])))
    with pytest.raises(vc.ViewCrafterError, match="code_dir .* is not a clone of ViewCrafter"):
        vc.load_model(ViewCrafterSettings(code_dir=str(tmp_path), checkpoint=str(tiny["checkpoint"])))
    with pytest.raises(CheckpointError, match="generation.viewcrafter.checkpoint = .*model.ckpt: no such file"):
        vc.load_model(settings_of(tiny, checkpoint=str(tmp_path / "model.ckpt")))
    with pytest.raises(vc.ViewCrafterError, match="config: no such file"):
        vc.load_model(settings_of(tiny, config=str(tmp_path / "tiny.yaml")))
    other = torch.load(tiny["checkpoint"], weights_only=True)["state_dict"]
    other.pop(next(iter(other)))
    torch.save({"state_dict": other}, tmp_path / "short.ckpt")
    with pytest.raises(vc.ViewCrafterError, match="1 weights missing"):
        vc.load_model(settings_of(tiny, checkpoint=str(tmp_path / "short.ckpt")))


def test_a_pickled_checkpoint_is_refused_unless_allowed(tiny, tmp_path, on_cpu):
    state = torch.load(tiny["checkpoint"], weights_only=True)
    torch.save({**state, "hyper_parameters": argparse.Namespace(lr=1e-5)}, tmp_path / "pickled.ckpt")
    with pytest.raises(CheckpointError, match="allow_pickle"):
        vc.load_model(settings_of(tiny, checkpoint=str(tmp_path / "pickled.ckpt")))
    _, model = vc.load_model(settings_of(tiny, checkpoint=str(tmp_path / "pickled.ckpt"), allow_pickle=True))
    assert torch.equal(next(iter(model.state_dict().values())), next(iter(state["state_dict"].values())))


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without CUDA")
def test_a_device_the_ddim_sampler_does_not_keep_its_schedule_on_is_refused(tiny):
    with pytest.raises(vc.ViewCrafterError, match="device cpu: lvdm's DDIM sampler"):
        vc.load_model(settings_of(tiny))


@pytest.mark.slow
def test_a_tiny_lift_with_viewcrafter_through_the_flow(tiny, on_cpu, monkeypatch, photo, tmp_path):
    from flows.lift import LiftOptions, lift

    # The tiny plan's 4-frame clips at the tiny preset's 128 x 96, in place of the release's 25 at 576 x 1024; the
    # points rasterised at 192 x 256, where a disc of 0.01 NDC is 0.96 pixels (1.44 at the release's 288 x 512), so
    # that the renders, which go on as the frames below, have few holes.
    monkeypatch.setitem(vc.MODELS, "ViewCrafter_25", ("inference_pvd_1024.yaml", 4, (96, 128), (192, 256)))
    # The random tiny model's frames are noise no matcher can register: upstream's sampling runs for every clip, and
    # the renders it was conditioned on go on as the frames.
    sampled = []
    sample = vc.ViewCrafterGenerator.sample

    def sample_then_renders(self, renders, seed, on_step=None):
        sampled.append(sample(self, renders, seed, on_step).shape)
        return renders * 2.0 - 1.0

    monkeypatch.setattr(vc.ViewCrafterGenerator, "sample", sample_then_renders)
    overrides = ["generation.backend=viewcrafter", f"generation.viewcrafter.code_dir={tiny['root']}",
                 f"generation.viewcrafter.checkpoint={tiny['checkpoint']}",
                 f"generation.viewcrafter.config={tiny['config']}", "generation.viewcrafter.steps=2",
                 "generation.viewcrafter.points=depth",
                 "generation.viewcrafter.device=cpu"]
    state = lift(str(photo), LiftOptions(config="tiny", set=overrides, workspace=str(tmp_path / "ws"),
                                         out=str(tmp_path / "run")), return_state=True)
    assert state.is_completed(), state.message
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert report["backends"]["generation"] == {**report["backends"]["generation"], "backend": "viewcrafter",
                                                "weight_free": False, "stand_in": False}
    assert report["counts"]["gaussians"] > 0
    assert sampled == [(4, 96, 128, 3)] * report["counts"]["clips"]


def upstream_path(phi: list[float], theta: list[float], r: list[float]) -> np.ndarray:
    """The c2w [25, 4, 4] (OpenCV, relative to the input camera) of ViewCrafter's `generate_traj_txt` for these lines,
    about its pivot at depth 1 (`world_point_to_obj`, r = 1: the centre pixel's depth, center_scale 1) with its
    default elevation of 5 degrees."""
    pvd = viewcrafter_module("utils/pvd_utils.py", "viewcrafter_pvd_utils")
    pvd.PerspectiveCameras = lambda **cameras: cameras              # what PyTorch3D would be handed
    anchor, _ = pvd.world_point_to_obj(poses=torch.eye(4)[None], points=torch.zeros(1, 1, 1, 3), k=0, r=1.0,
                                       elevation=5.0, device="cpu")
    cameras, views = pvd.generate_traj_txt(anchor, 576, 1024, torch.tensor([[800.0]]), torch.tensor([[512.0, 288.0]]),
                                           phi, theta, r, 25, "cpu")
    w2c = torch.eye(4).repeat(views, 1, 1)
    w2c[:, :3, :3], w2c[:, :3, 3] = cameras["R"].permute(0, 2, 1), cameras["T"]
    c2w = torch.linalg.inv(w2c)
    c2w[:, :3, :2] *= -1                                             # PyTorch3D's left-up-forward back to OpenCV's
    return (torch.linalg.inv(anchor[0]) @ c2w).double().numpy()


@pytest.mark.parametrize("name", ["left", "loop1", "loop2", "wave1", "zoomin1"])
def test_viewcrafters_trajectory_files_give_the_cameras_its_generate_traj_txt_gives(name, tmp_path):
    from lift_core.config import TrajectorySettings
    from lift_core.trajectory import plan_from_camera_path, read_camera_path

    text = (viewcrafter_root() / "test" / "trajs" / f"{name}.txt").read_text()
    theirs = upstream_path(*([float(v) for v in line.split()] for line in text.splitlines()[:3]))
    (tmp_path / f"{name}.txt").write_text(text)
    document = read_camera_path(tmp_path / f"{name}.txt", frames_per_clip=25)
    ours = np.asarray(document["clips"][0]["poses"])
    assert ours.shape == (25, 4, 4)
    np.testing.assert_allclose(ours, theirs, atol=2e-5)
    np.testing.assert_allclose(ours[0], np.eye(4), atol=1e-12)
    assert np.abs(ours[-1] - ours[0]).max() > 0.05 or name.startswith("loop")     # the camera moved
    plan = plan_from_camera_path(document, TrajectorySettings(file=str(tmp_path / f"{name}.txt"), frames_per_clip=25))
    assert plan.num_views == 25


@pytest.mark.parametrize("direction, phi", [("left", -24.0), ("right", 24.0)])
def test_the_viewcrafter_plans_orbits_are_viewcrafters_own_about_the_centre_pixels_depth(direction, phi):
    """The `viewcrafter` trajectory preset's first-level orbits (plan units: the centre pixel's depth, with
    `generation.depth_unit: centre`) are the cameras ViewCrafter makes for phi 0 to -+24 degrees, theta and r 0."""
    from lift_core.config import TrajectorySettings
    from lift_core.trajectory import plan_trajectory

    plan = plan_trajectory(TrajectorySettings.model_validate("viewcrafter"))
    ours = plan.clip_c2w(plan.clip(direction))
    np.testing.assert_allclose(ours, upstream_path([0.0, phi], [0.0, 0.0], [0.0, 0.0]), atol=2e-5)
    assert np.linalg.norm(ours[-1][:3, 3]) > 0.3            # 24 degrees about a pivot 1 ahead: 0.42 away


def test_viewcrafters_packages_are_its_own_even_beside_another_utils(tiny, monkeypatch, tmp_path):
    import sys
    import types

    import utils.diffusion_utils

    # ViewCrafter's `utils` has no __init__.py; dust3r's folder, on the path once mast3r is imported, has a regular
    # `utils` package that a plain import would find first.
    assert Path(utils.diffusion_utils.__file__).parent == tiny["root"].resolve() / "utils"
    assert vc.import_code(str(tiny["root"])) is utils.diffusion_utils
    other = types.ModuleType("utils")
    other.__file__ = str(tmp_path / "utils" / "__init__.py")
    monkeypatch.setitem(sys.modules, "utils", other)
    with pytest.raises(vc.ViewCrafterError, match="another `utils` package .* already imported"):
        vc.import_code(str(tiny["root"]))


@pytest.fixture(scope="module")
def tiny_dust3r():
    """A tiny random DUSt3R of the released architecture (tests/published.py), in eval mode, its points bent onto a
    camera's rays (`tests.upstream.points_onto_rays`: random weights put every point behind the camera)."""
    from lift_core.matching.mast3r import NETWORKS, model_arguments
    from tests.published import DUST3R_TINY
    from tests.upstream import import_upstream, points_onto_rays

    network = getattr(import_upstream("dust3r.model"), NETWORKS["dust3r"].class_name)
    torch.manual_seed(0)
    return points_onto_rays(network(**model_arguments(DUST3R_TINY, NETWORKS["dust3r"].class_name)).eval())


def textured(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 255, size=(h // 8, w // 8, 3), dtype=np.uint8)
    return np.ascontiguousarray(np.kron(coarse, np.ones((8, 8, 1), np.uint8)))


def test_the_anchors_dust3r_cloud_is_the_one_upstreams_run_dust3r_aligns(tiny_dust3r):
    """ViewCrafter's own `run_dust3r` (the pinned viewcrafter.py; dust3r's functions from naver's installed package,
    which its vendored copy only extends) on the reference and the copy `load_initial_images` makes, with its own
    command-line defaults, gives the points, focal length and principal point the backend renders."""
    import copy

    from lift_core.generation.anchor_cloud import ALIGNMENT, dust3r_cloud, dust3r_view
    from tests.upstream import import_upstream

    script = viewcrafter_module("viewcrafter.py", "viewcrafter_script_dust3r")
    cloud_opt = import_upstream("dust3r.cloud_opt")
    script.make_pairs = import_upstream("dust3r.image_pairs").make_pairs
    script.inference = import_upstream("dust3r.inference").inference
    script.global_aligner, script.GlobalAlignerMode = cloud_opt.global_aligner, cloud_opt.GlobalAlignerMode
    opts = viewcrafter_module("configs/infer_config.py", "viewcrafter_infer_config").get_parser().parse_args(
        ["--device", "cpu"])
    assert ALIGNMENT == {"init": "mst", "niter": opts.niter, "schedule": opts.schedule, "lr": opts.lr}
    assert opts.dpt_trd == 1.0                  # its depth clip at max x dpt_trd, which the backend leaves out

    image = textured(48, 64)
    images = [dust3r_view(image, 0)]
    images = [images[0], copy.deepcopy(images[0])]            # load_initial_images, for a single image
    images[1]["idx"] = 1
    upstream = argparse.Namespace(dust3r=tiny_dust3r, device="cpu", opts=opts)
    script.ViewCrafter.run_dust3r(upstream, input_images=images)
    scene = upstream.scene
    with torch.no_grad():
        c2w = scene.get_im_poses()[-1].double().numpy()
        theirs = (scene.get_pts3d()[-1].double().numpy() - c2w[:3, 3]) @ c2w[:3, :3]      # in the last camera
        focal, pp = float(scene.get_focals()[-1]), scene.get_principal_points()[-1].double().numpy()

    ours = dust3r_cloud(tiny_dust3r, image, "cpu")
    np.testing.assert_allclose(ours.points, theirs, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ours.K, [[focal, 0, pp[0]], [0, focal, pp[1]], [0, 0, 1]], rtol=1e-6)
    assert np.array_equal(ours.colours, image) and ours.points.shape == (48, 64, 3)
    assert ours.depth.std() > 1e-3 * ours.depth.mean()        # not a plane: the network's own points


def test_dust3r_clouds_are_measured_in_the_plans_unit_and_a_later_anchor_in_the_inputs_scale(tiny, tiny_dust3r,
                                                                                              on_cpu):
    from lift_core.depth.calibration import relative_depth
    from lift_core.generation.anchor_cloud import dust3r_cloud

    settings = settings_of(tiny)
    assert settings.points == "dust3r"                        # ViewCrafter's own cloud is the default
    generator = vc.ViewCrafterGenerator(*vc.load_model(settings), settings, dust3r=tiny_dust3r,
                                        in_unit=lambda z: relative_depth(z, "depth", "centre"))
    image, K = textured(48, 64), np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    first = generator.cloud(image, K, image, np.eye(4))
    raw = dust3r_cloud(tiny_dust3r, image, "cpu")
    assert first.depth[24, 32] == pytest.approx(1.0, rel=1e-6)                # the centre pixel's depth is the unit
    np.testing.assert_allclose(first.points, raw.points / raw.depth[24, 32], rtol=1e-5)
    np.testing.assert_allclose(first.K, raw.K)
    # A later anchor 0.05 to the right: its own cloud, scaled by the median ratio to the input's points seen from it.
    later, pose = textured(48, 64, seed=1), make_c2w(np.eye(3), [0.05, 0, 0])
    placed = generator.cloud(later, K, image, pose)
    own = dust3r_cloud(tiny_dust3r, later, "cpu")
    own = own.scaled(1.0 / own.depth[24, 32])
    seen = vc.seen_depth(first.depth, first.K, np.linalg.inv(pose), own.K, (48, 64))
    both = seen > 0
    np.testing.assert_allclose(placed.points, own.points * np.median(seen[both] / own.depth[both]), rtol=1e-5)


def test_without_a_dust3r_checkpoint_the_error_names_the_setting_and_the_other_source(tmp_path):
    with pytest.raises(vc.ViewCrafterError, match="dust3r_checkpoint is not set.*points: depth"):
        vc.load_dust3r(ViewCrafterSettings())
    with pytest.raises(vc.ViewCrafterError, match="dust3r_checkpoint .*does not exist"):
        vc.load_dust3r(ViewCrafterSettings(dust3r_checkpoint=str(tmp_path / "none.pth")))
