"""Synthetic ground truth: analytic depth, multi-view consistency, determinism, and the oracle generator."""

import numpy as np
import pytest

from lift_core.cameras import c2w_to_w2c, pixel_rays
from lift_core.config import DistortionSettings, RenderSettings, SceneSettings, TrajectorySettings
from lift_core.generation import run_plan
from lift_core.generation.oracle import (
    OracleGenerator,
    corrupted_view,
    displacement,
    displacement_margin,
    distort,
    frame_rng,
    input_view_pixels,
)
from lift_core.synthetic import default_intrinsics, make_scene, render
from lift_core.trajectory import plan_trajectory

RS = RenderSettings(width=128, height=96, supersample=1)


def reproject_depth_error(a_depth, a_c2w, b_depth, b_c2w, K):
    """Median relative error between A's depth carried into B and B's own depth, where A's points are visible in B."""
    H, W = a_depth.shape
    pts_cam = pixel_rays(K, W, H).reshape(-1, 3) * a_depth.reshape(-1, 1)
    pts_world = pts_cam @ a_c2w[:3, :3].T + a_c2w[:3, 3]
    w2c = c2w_to_w2c(b_c2w)
    in_b = pts_world @ w2c[:3, :3].T + w2c[:3, 3]
    z = in_b[:, 2]
    uv = (in_b @ K.T)[:, :2] / z[:, None]
    px = np.floor(uv).astype(int)
    ok = (z > 0) & (px[:, 0] >= 0) & (px[:, 0] < W) & (px[:, 1] >= 0) & (px[:, 1] < H)
    # Sample B's depth at the projected continuous location through its rays (inverse depth is linear on planes).
    b_inv = 1.0 / b_depth
    u, v = uv[ok, 0] - 0.5, uv[ok, 1] - 0.5
    u0 = np.clip(np.floor(u).astype(int), 0, W - 2)
    v0 = np.clip(np.floor(v).astype(int), 0, H - 2)
    fu, fv = np.clip(u - u0, 0, 1), np.clip(v - v0, 0, 1)
    inv = (b_inv[v0, u0] * (1 - fu) * (1 - fv) + b_inv[v0, u0 + 1] * fu * (1 - fv)
           + b_inv[v0 + 1, u0] * (1 - fu) * fv + b_inv[v0 + 1, u0 + 1] * fu * fv)
    rel = np.abs(z[ok] - 1.0 / inv) * inv
    return float(np.median(rel)), ok.mean()


def test_empty_room_depth_is_the_front_wall_distance():
    scene = make_scene(SceneSettings(seed=4, num_objects=0))
    view = render(scene, np.eye(4), default_intrinsics(RS), RS)
    assert view.mask.all()
    assert view.depth[RS.height // 2, RS.width // 2] == pytest.approx(scene.room_max[2], rel=1e-6)


def test_depth_is_multi_view_consistent_along_the_plan():
    scene = make_scene(SceneSettings(seed=1))
    plan = plan_trajectory(TrajectorySettings.model_validate("small"))
    K = default_intrinsics(RS)
    for a, b in [(0, plan.clip("left").views[3]), (0, plan.clip("up").views[-1]), (plan.clip("right").views[-1], 0)]:
        da = render(scene, plan.c2w[a], K, RS).depth
        db = render(scene, plan.c2w[b], K, RS).depth
        err, overlap = reproject_depth_error(da, plan.c2w[a], db, plan.c2w[b], K)
        assert overlap > 0.3
        assert err < 1e-3


def test_renders_are_deterministic_and_seeded():
    K = default_intrinsics(RS)
    a = render(make_scene(SceneSettings(seed=2)), np.eye(4), K, RS)
    b = render(make_scene(SceneSettings(seed=2)), np.eye(4), K, RS)
    c = render(make_scene(SceneSettings(seed=3)), np.eye(4), K, RS)
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth)
    assert np.abs(a.rgb.astype(int) - c.rgb.astype(int)).mean() > 10
    assert a.rgb.std() > 20   # textured: matching needs contrast


def test_distortion_is_zero_at_the_input_stamp_and_grows_with_distance():
    scene = make_scene(SceneSettings(seed=1))
    img = render(scene, np.eye(4), default_intrinsics(RS), RS).rgb
    s = DistortionSettings(displacement_px=4.0, color_shift=0.05, blur_sigma_px=1.0, seed=3)
    assert np.array_equal(distort(img, np.array([0.0, 0.0]), s, seed=1), img)
    near = np.abs(distort(img, np.array([0.2, 0.0]), s, seed=1).astype(float) - img).mean()
    far = np.abs(distort(img, np.array([1.0, 0.0]), s, seed=1).astype(float) - img).mean()
    assert 0 < near < far
    assert np.array_equal(distort(img, np.array([1.0, 0.0]), s, seed=1), distort(img, np.array([1.0, 0.0]), s, seed=1))


def test_stamp_coherent_distortion_makes_neighbouring_frames_distort_alike():
    img = render(make_scene(SceneSettings(seed=1)), np.eye(4), default_intrinsics(RS), RS).rgb.astype(float)
    coherent = DistortionSettings(displacement_px=4.0, coherence="stamp")
    independent = DistortionSettings(displacement_px=4.0)
    a, b = np.array([1.0, 0.0]), np.array([0.9, 0.0])

    def gap(settings):   # neighbouring frames get different per-frame seeds, as the oracle gives them
        return np.abs(distort(img.astype(np.uint8), a, settings, seed=1).astype(float)
                      - distort(img.astype(np.uint8), b, settings, seed=2)).mean()

    assert np.array_equal(distort(img.astype(np.uint8), np.zeros(2), coherent, seed=1), img.astype(np.uint8))
    assert gap(coherent) < 0.5 * gap(independent)
    assert np.abs(distort(img.astype(np.uint8), a, coherent, seed=1) - img).mean() > 1.0


def test_input_view_pixels_of_a_sideways_camera_before_a_wall_shift_by_the_disparity():
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    depth = np.full((48, 64), 4.0, np.float32)
    depth[0, 0] = 0.0                                          # no surface: the pixel keeps its own coordinates
    c2w = np.eye(4)
    c2w[0, 3] = 0.4                                            # 0.4 to the right: disparity f * 0.4 / 4 = 5 px
    anchor = input_view_pixels(depth, c2w, K, np.eye(4))
    ys, xs = np.mgrid[0:48, 0:64]
    assert np.allclose(anchor[1:, :, 0], xs[1:] + 5.0, atol=1e-4) and np.allclose(anchor[..., 1], ys, atol=1e-4)
    assert tuple(anchor[0, 0]) == (0.0, 0.0)
    assert np.allclose(input_view_pixels(depth, np.eye(4), K, np.eye(4))[..., 0], xs, atol=1e-4)


def test_scene_coherent_distortion_stays_on_the_surface_as_the_camera_moves():
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    depth = np.full((48, 64), 4.0, np.float32)
    c2w = np.eye(4)
    c2w[0, 3] = 0.4
    stamp = np.array([0.6, -0.3])
    scene, image = (DistortionSettings(displacement_px=3.0, coherence=c) for c in ("scene", "stamp"))
    at_input = displacement(stamp, image, 64, 48, frame_rng(image, 1))
    moved = displacement(stamp, scene, 64, 48, frame_rng(scene, 1), input_view_pixels(depth, c2w, K, np.eye(4)))
    # The frame's pixel x shows the surface that the input view shows at x + 5: it carries that pixel's displacement.
    assert np.allclose(moved[:, :-5], at_input[:, 5:], atol=1e-4)
    assert np.abs(moved[:, :-5] - at_input[:, :-5]).max() > 0.1      # not the image-space field of "stamp"
    assert np.abs(moved).max() > 1.0
    with pytest.raises(ValueError, match="anchor"):
        displacement(stamp, scene, 64, 48, frame_rng(scene, 1))


def test_articulated_runner_with_oracle_chains_anchors_and_renders_truth():
    scene = make_scene(SceneSettings(seed=5))
    plan = plan_trajectory(TrajectorySettings.model_validate({"preset": "official", "frames_per_clip": 3}))
    K = default_intrinsics(RS)
    gen = OracleGenerator(scene, RS)
    image = render(scene, np.eye(4), K, RS).rgb
    calls = []
    frames = run_plan(gen, plan, image, K, seed=0, on_clip=lambda clip, f: calls.append((clip.id, f[0].copy())))
    assert len(calls) == len(plan.clips) == 16
    for clip_id, first in calls:                 # each clip started from the frame its parent ended on
        assert np.array_equal(first, frames[plan.clip(clip_id).anchor])
    v = plan.clip("left/up").views[-1]
    assert np.array_equal(frames[v], render(scene, plan.c2w[v], K, RS).rgb)


def test_oracle_refuses_a_mismatched_anchor_size():
    scene = make_scene(SceneSettings(seed=5))
    plan = plan_trajectory(TrajectorySettings.model_validate("tiny"))
    with pytest.raises(ValueError, match="set render.width/height"):
        run_plan(OracleGenerator(scene, RS), plan, np.zeros((10, 10, 3), np.uint8), default_intrinsics(RS), 0)


def test_oracle_attaches_a_scene_coherent_distortion_to_the_surface_seen_from_the_input_view():
    scene = make_scene(SceneSettings(seed=5))
    plan = plan_trajectory(TrajectorySettings.model_validate({"preset": "official", "frames_per_clip": 3}))
    K = default_intrinsics(RS)
    distortion = DistortionSettings(displacement_px=3.0, coherence="scene")
    frames = run_plan(OracleGenerator(scene, RS, distortion), plan, render(scene, np.eye(4), K, RS).rgb, K, seed=0)
    v = plan.clip("left/up").views[-1]                 # a chained clip: its anchor is not the input view
    clean = render(scene, plan.c2w[v], K, RS)
    expected = corrupted_view(scene, plan.c2w[v], K, RS, plan.stamps[v], distortion, 0, np.eye(4))
    assert np.array_equal(expected.clean.rgb, clean.rgb)
    assert np.array_equal(frames[v], expected.rgb)
    assert np.abs(frames[v].astype(float) - clean.rgb).mean() > 1.0


def test_a_displacement_brings_in_the_scene_beyond_the_border_not_a_mirror_image():
    scene = make_scene(SceneSettings(seed=1))
    K = default_intrinsics(RS)
    c2w = np.eye(4)
    c2w[0, 3] = 0.3
    stamp = np.array([0.9, 0.5])
    settings = DistortionSettings(displacement_px=4.0, coherence="scene")
    frame = corrupted_view(scene, c2w, K, RS, stamp, settings, 3, np.eye(4))
    m = displacement_margin(stamp, settings, RS.width, RS.height)
    assert np.abs(frame.displacement).max() <= m - 1 and m > 1
    # the frame at x shows the scene at x + d(x), beyond the border too: sample a render wide enough to hold it
    K_wide = K.copy()
    K_wide[:2, 2] += 10
    wide = render(scene, c2w, K_wide, RS.model_copy(update={"width": RS.width + 20, "height": RS.height + 20})).rgb
    ys, xs = np.mgrid[0:RS.height, 0:RS.width].astype(np.float32)
    x, y = xs + 10 + frame.displacement[..., 0], ys + 10 + frame.displacement[..., 1]
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    w = wide.astype(float)
    truth = ((1 - fx) * (1 - fy) * w[y0, x0] + fx * (1 - fy) * w[y0, x0 + 1] + (1 - fx) * fy * w[y0 + 1, x0]
             + fx * fy * w[y0 + 1, x0 + 1])
    outside = (x < 10) | (x > RS.width + 9) | (y < 10) | (y > RS.height + 9)
    assert outside.mean() > 0.01
    assert np.abs(frame.rgb.astype(float) - truth).max() <= 1.0          # rounding to uint8 and cv2's fixed point
    # without the margin the border is mirrored: wrong where the displacement leaves the frame
    anchor = input_view_pixels(frame.clean.depth, c2w, K, np.eye(4))
    mirrored = distort(frame.clean.rgb, stamp, settings, 3, anchor)
    assert np.abs(mirrored.astype(float) - truth)[outside].mean() > 5 * np.abs(frame.rgb.astype(float) - truth)[
        outside].mean()
    assert np.array_equal(mirrored[~outside], frame.rgb[~outside])
    with pytest.raises(ValueError, match="margin"):
        distort(frame.clean.rgb, stamp, settings, 3, anchor, margin=RS.width)
