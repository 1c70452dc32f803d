"""Frame generation: the articulated runner, the weight-free warp generator and the user's own clips."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from flows.cli import main
from lift_core.config import LiftConfig, RenderSettings, SceneSettings, TrajectorySettings
from lift_core.generation import run_plan
from lift_core.generation.base import clip_request
from lift_core.generation.frames import FramesError, FramesGenerator
from lift_core.generation.warp import WarpGenerator
from lift_core.synthetic import default_intrinsics, make_scene, render
from lift_core.trajectory import plan_trajectory

RS = RenderSettings(width=256, height=256, supersample=2)


class CountingGenerator:
    """Records every request and returns the anchor repeated: enough to check what the runner asks for."""

    name = "counting"
    weight_free = True

    def __init__(self):
        self.requests = []

    def generate(self, request):
        self.requests.append(request)
        return np.repeat(request.anchor[None], len(request.c2w), axis=0)


def test_runner_on_the_official_plan_calls_once_per_clip_with_the_right_anchors():
    plan = plan_trajectory(TrajectorySettings.model_validate("official"))
    image = np.random.default_rng(0).integers(0, 255, (8, 8, 3), dtype=np.uint8)
    gen = CountingGenerator()
    run_plan(gen, plan, image, np.eye(3), seed=0)
    assert len(gen.requests) == 16
    for request, clip in zip(gen.requests, plan.clips):
        assert request.clip_id == clip.id
        assert np.allclose(request.c2w[0], np.eye(4)) and len(request.c2w) == 16
        assert np.allclose(request.anchor_c2w, plan.c2w[clip.anchor])
    assert len({r.seed for r in gen.requests}) == 16       # each clip its own seed


@pytest.fixture(scope="module")
def scene_and_view():
    scene = make_scene(SceneSettings(seed=1))
    K = default_intrinsics(RS)
    return scene, K, render(scene, np.eye(4), K, RS)


def test_warp_matches_the_true_render_where_no_inpainting_was_needed(scene_and_view):
    scene, K, view = scene_and_view
    plan = plan_trajectory(TrajectorySettings.model_validate("tiny"))
    gen = WarpGenerator(lambda anchor: view.depth)
    for clip in plan.clips:
        frames = gen.generate(clip_request(plan, clip, view.rgb, K, seed=0))
        assert np.array_equal(frames[0], view.rgb)
        for k in range(1, len(frames)):
            truth = render(scene, plan.c2w[clip.views[k]], K, RS).rgb
            ok = ~gen.last_holes[k]
            mse = np.mean((frames[k][ok].astype(float) - truth[ok]) ** 2)
            assert 10 * np.log10(255**2 / mse) >= 25.0
            assert 0.5 < ok.mean() < 1.0           # it moved: some pixels had to be inpainted
    again = gen.generate(clip_request(plan, plan.clips[0], view.rgb, K, seed=0))
    first = gen.generate(clip_request(plan, plan.clips[0], view.rgb, K, seed=0))
    assert np.array_equal(again, first)


def test_frames_backend_reads_folders_and_videos_and_checks_them(tmp_path):
    plan = plan_trajectory(TrajectorySettings.model_validate({"preset": "tiny", "directions": [
        {"name": "left", "motion": "orbit", "step": 5.0}, {"name": "up", "motion": "translate", "step": 0.1}]}))
    anchor = np.full((32, 48, 3), 7, np.uint8)
    (tmp_path / "left").mkdir()
    for k in range(1, 4):                                   # T - 1 frames: the anchor left out
        cv2.imwrite(str(tmp_path / "left" / f"f{k}.png"), np.full((32, 48, 3), 10 * k, np.uint8))
    writer = cv2.VideoWriter(str(tmp_path / "up.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 5, (48, 32))
    for k in range(4):
        writer.write(np.full((32, 48, 3), 50 + 10 * k, np.uint8))
    writer.release()
    gen = FramesGenerator(tmp_path)
    frames = run_plan(gen, plan, anchor, np.eye(3), seed=0)
    assert frames.shape == (7, 32, 48, 3)
    assert frames[plan.clip("left").views[2]].mean() == pytest.approx(20, abs=1)
    assert frames[plan.clip("up").views[3]].mean() == pytest.approx(80, abs=3)
    for k in (4, 5):
        cv2.imwrite(str(tmp_path / "left" / f"f{k}.png"), np.zeros((32, 48, 3), np.uint8))
    with pytest.raises(FramesError, match="5 frames, but clip 'left' needs 4 \\(with its anchor\\) or 3"):
        gen.generate(clip_request(plan, plan.clip("left"), anchor, np.eye(3), 0))
    with pytest.raises(FramesError, match="up.avi: frame 0 is 48x32, the anchor is 40x32"):
        gen.generate(clip_request(plan, plan.clip("up"), np.zeros((32, 40, 3), np.uint8), np.eye(3), 0))
    plan2 = plan_trajectory(TrajectorySettings.model_validate("tiny"))
    with pytest.raises(FramesError, match="clip 'right': neither a folder"):
        gen.generate(clip_request(plan2, plan2.clip("right"), anchor, np.eye(3), 0))


def test_generate_command_writes_clips_and_cameras(tmp_path, capsys):
    image = tmp_path / "in.png"
    cv2.imwrite(str(image), (np.random.default_rng(0).random((64, 96, 3)) * 255).astype(np.uint8))
    assert main(["generate", str(image), "--backend", "warp", "--plan", "tiny", "--out", str(tmp_path / "o"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["clips"] == 4 and summary["views"] == 13 and summary["weight_free"] is True
    cameras = json.loads((tmp_path / "o" / "cameras.json").read_text())
    assert len(cameras["views"]) == 13 and cameras["backend"] == "warp"
    assert len(list((tmp_path / "o" / "clips" / "left").glob("*.png"))) == 4
    # the folder it writes is the frames backend's layout: read back, the clips are the same pixels
    assert main(["generate", str(image), "--backend", "frames", "--frames-dir", str(tmp_path / "o" / "clips"),
                 "--plan", "tiny", "--out", str(tmp_path / "again"), "--json"]) == 0
    for name in ("left/003.png", "down/002.png"):
        assert np.array_equal(cv2.imread(str(tmp_path / "o" / "clips" / name)),
                              cv2.imread(str(tmp_path / "again" / "clips" / name)))
    (tmp_path / "bad.png").write_text("not an image")
    assert main(["generate", str(tmp_path / "bad.png"), "--plan", "tiny", "--out", str(tmp_path / "p")]) == 2
    assert "not a readable image" in capsys.readouterr().err


def test_a_frames_clip_is_keyed_by_the_content_of_the_frames_folder_not_its_path(tmp_path):
    from lift_core.trajectory import plan_trajectory
    from tasks.stages import GENERATE
    from tasks.workspace import StageRef, Workspace

    folder = tmp_path / "frames"
    (folder / "left").mkdir(parents=True)
    (folder / "left" / "000.png").write_bytes(b"frame a")
    (folder / "right.mp4").write_bytes(b"video b")
    ws = Workspace.open(tmp_path / "ws")
    ref = StageRef(stage="input", key="input-0", image="0", group="")

    def key(frames_dir: Path) -> str:
        config = LiftConfig(generation={"backend": "frames", "frames_dir": str(frames_dir)})
        return GENERATE.key({"ws": ws, "image": ref, "anchor": ref, "clip_id": "left", "devices": [],
                             "plan": plan_trajectory(config.trajectory), "config": config})

    first = key(folder)
    (folder / "left" / "000.png").write_bytes(b"frame a, edited")
    edited = key(folder)
    assert edited != first
    folder.rename(tmp_path / "moved")
    assert key(tmp_path / "moved") == edited          # the same files elsewhere: the same clip


def test_a_later_anchors_depth_keeps_the_input_views_scale(scene_and_view):
    """A first-level clip's last frame anchors the second level: its relative depth (at a scale of its own, as a
    monocular model gives it) is placed in the input view's scale, the one the plan's poses are in, by the median
    ratio to the input's points seen from its camera; with `place` off (generation.anchor_depth: median) it is
    scaled like the input's, to its own median, a scale unrelated to the plan's poses."""
    from lift_core.generation.warp import anchor_depth

    scene, K, view = scene_and_view
    plan = plan_trajectory(TrajectorySettings.model_validate("official"))
    clip = next(c for c in plan.clips if c.anchor != 0)                    # a second-level clip
    anchor_c2w = plan.c2w[clip.anchor]                                     # in the plan's units
    scale = np.median(view.depth[view.depth > 0])               # the input's depth to median 1: the plan's units
    pose = anchor_c2w.copy()
    pose[:3, 3] *= scale                                        # the same camera in the scene's units
    later = render(scene, pose, K, RS)
    # A monocular model's depth: each image at a scale of its own (the later anchor's 2.5 times the truth).
    relative = {id(view.rgb): view.depth / scale, id(later.rgb): later.depth * 2.5}

    def depth_of(image):
        return relative[id(image)]

    placed = anchor_depth(depth_of, later.rgb, K, view.rgb, anchor_c2w, place=True)
    valid = later.depth > 0
    np.testing.assert_allclose(placed[valid], later.depth[valid] / scale, rtol=0.02)     # the plan's units
    own = anchor_depth(depth_of, later.rgb, K, view.rgb, anchor_c2w, place=False)
    assert np.array_equal(own, depth_of(later.rgb))            # without placing: the model's own scale
    # The input view itself (the identity pose) keeps its own median either way.
    assert np.array_equal(anchor_depth(depth_of, view.rgb, K, view.rgb, np.eye(4), place=True), depth_of(view.rgb))
    # A later anchor the input's points do not reach cannot be placed: the error names the setting.
    away = anchor_c2w.copy()
    away[:3, :3] = away[:3, :3] @ np.diag([-1.0, 1.0, -1.0])   # turned to face away from the scene
    with pytest.raises(ValueError, match="generation.anchor_depth: median"):
        anchor_depth(depth_of, later.rgb, K, view.rgb, away, place=True)


def test_the_anchors_relative_depth_is_in_the_plans_unit_median_or_centre_pixel():
    from lift_core.depth.calibration import CalibrationError, relative_depth

    disparity = np.array([[0.5, 0.25, 0.0], [1.0, 0.2, 0.5], [0.1, 0.4, 2.0]])     # 0: sky, no depth
    median = relative_depth(disparity, "disparity", "median", 3.0)
    valid = disparity > 0
    assert np.median(median[valid]) == pytest.approx(3.0) and (median[~valid] == 0).all()
    np.testing.assert_allclose(median[valid] * disparity[valid], median[0, 0] * 0.5)     # depth = scale / disparity
    centre = relative_depth(disparity, "disparity", "centre")
    assert centre[1, 1] == pytest.approx(1.0)                                           # ViewCrafter's unit
    np.testing.assert_allclose(centre[valid], 0.2 / disparity[valid], rtol=1e-6)
    sky_ahead = disparity.copy()
    sky_ahead[1, 1] = 0.0
    with pytest.raises(CalibrationError, match="centre pixel has no depth.*depth_unit: median"):
        relative_depth(sky_ahead, "disparity", "centre")
