"""Alignment against analytic truth: Procrustes, focal, PnP, chaining and global alignment on oracle pointmaps."""

import dataclasses

import numpy as np
import pytest

from lift_core.alignment import (
    AlignmentError,
    estimate_focal,
    pose_from_pointmap,
    procrustes,
    register,
)
from lift_core.cameras import axis_angle_to_rotmat, intrinsics, make_c2w, pixel_rays
from lift_core.config import AlignmentSettings, RenderSettings, SceneSettings, TrajectorySettings
from lift_core.evaluation.registration import registration_errors
from lift_core.matching import MatchingError, pair_graph, run_matcher
from lift_core.matching.oracle import OracleMatcher
from lift_core.synthetic import default_intrinsics, make_scene, render
from lift_core.trajectory import plan_trajectory


def test_weighted_procrustes_recovers_a_similarity_and_ignores_zero_weights():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(200, 3))
    R = axis_angle_to_rotmat([0.3, -1.0, 0.2], 0.7)
    b = 2.5 * a @ R.T + np.array([1.0, -2.0, 0.5])
    w = np.ones(200)
    b[:20] += rng.normal(size=(20, 3)) * 10     # outliers, weighted out
    w[:20] = 0
    s, R_est, t = procrustes(a, b, w)
    assert s == pytest.approx(2.5) and np.allclose(R_est, R) and np.allclose(t, [1.0, -2.0, 0.5])


def test_weiszfeld_focal_is_exact_on_clean_pointmaps_and_robust_to_outliers():
    K = intrinsics(80.0, 80.0, 32, 24)
    rng = np.random.default_rng(1)
    depth = rng.uniform(1, 5, (3, 48, 64))
    pts = pixel_rays(K, 64, 48)[None] * depth[..., None]
    conf = np.ones((3, 48, 64))
    assert estimate_focal(pts, conf) == pytest.approx(80.0, rel=1e-9)
    bad = pts.copy()
    bad[:, :5] *= np.array([1.5, 0.6, 1.0])      # 10 % of points with wrong directions
    assert estimate_focal(bad, conf) == pytest.approx(80.0, rel=1e-3)


def test_pose_from_pointmap_recovers_the_camera():
    K = intrinsics(60.0, 60.0, 32, 32)
    c2w = make_c2w(axis_angle_to_rotmat([0, 1.0, 0.2], 0.3), [0.4, -0.1, 0.2])
    depth = np.random.default_rng(2).uniform(2, 4, (64, 64))
    cam = pixel_rays(K, 64, 64) * depth[..., None]
    pts = cam @ c2w[:3, :3].T + c2w[:3, 3]
    est = pose_from_pointmap(pts, np.ones((64, 64)), K, 0.5)
    assert np.abs(est - c2w).max() < 1e-6


@pytest.fixture(scope="module")
def oracle_scene():
    rs = RenderSettings(width=128, height=128, supersample=1)
    scene = make_scene(SceneSettings(seed=1))
    K = default_intrinsics(rs)
    plan = plan_trajectory(TrajectorySettings.model_validate({"preset": "small", "frames_per_clip": 4}))
    views = [render(scene, plan.c2w[v], K, rs) for v in range(plan.num_views)]
    return plan, K, np.stack([v.rgb for v in views]), np.stack([v.depth for v in views])


def test_oracle_registration_with_noise_recovers_focal_and_rotations(oracle_scene):
    plan, K, images, depth = oracle_scene
    matcher = OracleMatcher(depth, plan.c2w, K, (48, 48), noise=0.005, seed=3)
    pointmaps = run_matcher(matcher, images, pair_graph("chain", plan.predecessor))
    reg = register(images, pointmaps, AlignmentSettings(iterations=200))
    assert abs(reg.K[0, 0] * 128 / 48 - K[0, 0]) / K[0, 0] < 0.01
    assert np.array_equal(reg.c2w[0], np.eye(4))
    errors = registration_errors(reg.c2w, plan.c2w)
    assert errors["rot_err_deg_median"] < 0.2
    assert errors["center_err_rel"] < 0.02
    assert reg.points.shape[1] == 3 and len(reg.points) == len(reg.colours) > 1000
    assert reg.depth.shape == (len(images), 48, 48)


def test_global_alignment_improves_on_chaining_when_pairs_overlap(oracle_scene):
    plan, K, images, depth = oracle_scene
    matcher = OracleMatcher(depth, plan.c2w, K, (32, 32), noise=0.02, seed=4)
    pointmaps = run_matcher(matcher, images, pair_graph("window-3", plan.predecessor))
    chained = registration_errors(register(images, pointmaps, AlignmentSettings(iterations=0)).c2w, plan.c2w)
    steps = []
    aligned = registration_errors(register(images, pointmaps, AlignmentSettings(iterations=300),
                                           on_iteration=lambda done, total: steps.append((done, total))).c2w, plan.c2w)
    assert steps == [(k, 300) for k in range(1, 301)]              # what the progress line and a stop request hear
    assert aligned["rot_err_deg_median"] < 0.5 * chained["rot_err_deg_median"]
    assert aligned["center_err_rel"] < chained["center_err_rel"]


def test_a_pair_with_almost_no_confident_points_is_placed_from_the_points_it_has_and_reported(oracle_scene):
    """A generated frame the matcher could barely follow (every confidence of one pair below the threshold, none
    zero) no longer stops the registration: the pair is placed from all its points, recorded as a weak link, and the
    cameras stay right on these clean pointmaps. A pair with no confidence at all is still an error naming it."""
    plan, K, images, depth = oracle_scene
    matcher = OracleMatcher(depth, plan.c2w, K, (48, 48), noise=0.0, seed=3)
    pointmaps = run_matcher(matcher, images, pair_graph("chain", plan.predecessor))
    settings = AlignmentSettings(iterations=0)
    k = next(k for k, p in enumerate(pointmaps) if p.i > 0)            # a pair placed on a registered view
    weak = pointmaps[k]
    pointmaps[k] = dataclasses.replace(weak, conf_i=weak.conf_i * 0.5 * settings.min_conf / weak.conf_i.max(),
                                       conf_j=weak.conf_j * 0.5 * settings.min_conf / weak.conf_j.max())
    reg = register(images, pointmaps, settings)
    assert (weak.i, weak.j) in [tuple(link) for link in reg.log["weak_links"]]
    errors = registration_errors(reg.c2w, plan.c2w)
    assert errors["rot_err_deg_median"] < 0.2 and errors["center_err_rel"] < 0.02
    pointmaps[k] = dataclasses.replace(weak, conf_i=np.zeros_like(weak.conf_i), conf_j=np.zeros_like(weak.conf_j))
    with pytest.raises(AlignmentError, match=rf"pair \({weak.i}, {weak.j}\) has fewer than 3 points with any "
                                             rf"confidence on view {weak.i}"):
        register(images, pointmaps, settings)


def test_disconnected_pairs_and_bad_input_are_clear_errors(oracle_scene):
    plan, K, images, depth = oracle_scene
    matcher = OracleMatcher(depth[:4], plan.c2w[:4], K, (16, 16))
    pointmaps = run_matcher(matcher, images[:4], [(0, 1), (2, 3)])
    with pytest.raises(AlignmentError, match=r"views \[2, 3\] are not connected"):
        register(images[:4], pointmaps, AlignmentSettings(iterations=0))
    with pytest.raises(MatchingError, match=r"pair \(0, 7\) names a frame outside 0..3"):
        run_matcher(matcher, images[:4], [(0, 7)])
    with pytest.raises(MatchingError, match="different sizes"):
        run_matcher(matcher, [images[0], images[1][:64]], [(0, 1)])


@pytest.mark.upstream
def test_with_both_thresholds_at_zero_every_point_weighs_its_log_confidence_as_in_dust3rs_optimiser():
    import torch

    from lift_core.alignment import alignment_weights
    from lift_core.config import MatchingSettings
    from lift_core.matching.base import default_min_conf, log_confidence
    from tests.upstream import import_upstream

    # dust3r's PointCloudOptimizer weights its loss by get_conf_trf("log") of the raw confidence 1 + exp(x).
    dust3r_weight = import_upstream("dust3r.cloud_opt.commons").get_conf_trf("log")
    raw = 1.0 + np.exp(np.random.default_rng(0).normal(0.0, 1.5, size=(4, 8, 8))).astype(np.float32)
    upstream = dust3r_weight(torch.from_numpy(raw)).numpy()
    np.testing.assert_allclose(alignment_weights(log_confidence(raw, 0.0), 0.0), upstream, rtol=1e-6)
    # The defaults instead leave out what upstream's min_conf_thr = 3 masks (and below alignment.min_conf).
    assert MatchingSettings().min_conf is None and AlignmentSettings().min_conf == pytest.approx(0.2)
    weights = alignment_weights(log_confidence(raw, default_min_conf()), AlignmentSettings().min_conf)
    np.testing.assert_allclose(weights, np.where(raw > 3.0, upstream, 0.0), rtol=1e-6)
    assert 0 < (weights == 0).mean() < 1
