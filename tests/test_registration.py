"""Registration with the weight-free flow matcher on real photographs and on synthetic frames, through `lift3d bench`."""


import cv2
import numpy as np
import pytest

from flows.cli import main
from lift_core.config import AlignmentSettings, MatchingSettings, RenderSettings, SceneSettings, TrajectorySettings
from lift_core.evaluation.registration import colmap_source, run_registration_benchmark, synthetic_source
from lift_core.matching.base import MatchingError
from lift_core.matching.flow import FlowMatcher
from lift_core.synthetic import default_intrinsics, make_scene, render


def test_fountain_chain_registration_is_within_a_degree(fountain):
    scene = colmap_source(fountain, 384)
    row = run_registration_benchmark(scene, MatchingSettings(image_size=384), AlignmentSettings())
    assert row["frames"] == 11 and row["pairs"] == row["matcher_calls"] == 10
    assert row["focal_source"] == "self-calibrated" and row["focal_err_rel"] < 0.05
    assert row["rot_err_deg_median"] < 1.0
    assert row["center_err_rel"] < 0.01


@pytest.mark.slow
def test_synthetic_articulated_plan_with_flow_and_known_focal():
    """The official plan's directions and steps, 2 levels: 16 clips of 3 frames, 33 views at 192 x 192, clean oracle
    frames, chain pairs, 150 alignment iterations (the smallest plan that still chains two levels in every direction;
    the paper's 400 iterations gave 0.061 degrees and 0.0197 on this plan)."""
    trajectory = TrajectorySettings.model_validate({"preset": "small", "frames_per_clip": 3})
    scene = synthetic_source(0, trajectory, 192)
    row = run_registration_benchmark(scene, MatchingSettings(image_size=192, focal_prior_px=float(scene.K[0, 0])),
                                     AlignmentSettings(iterations=150))
    assert row["frames"] == 33 and row["pairs"] == row["matcher_calls"] == 32
    assert row["rot_err_deg_median"] < 0.5          # measured: 0.070
    assert row["center_err_rel"] < 0.02              # measured: 0.0117


def test_oracle_matcher_bench_estimates_the_focal_from_pointmaps():
    trajectory = TrajectorySettings.model_validate({"preset": "small", "frames_per_clip": 3})
    scene = synthetic_source(2, trajectory, 96)
    row = run_registration_benchmark(scene, MatchingSettings(backend="oracle", pointmap_size=32),
                                     AlignmentSettings(iterations=50))
    assert row["focal_source"] == "pointmaps" and row["focal_err_rel"] < 0.01
    assert row["rot_err_deg_median"] < 0.05


def test_bench_registration_needs_exactly_one_source(capsys, tmp_path):
    assert main(["bench", "registration", "--json"]) == 2
    assert "exactly one scene source" in capsys.readouterr().err
    assert main(["bench", "registration", "--colmap", str(tmp_path / "nope"), "--json"]) == 2
    assert "no such folder" in capsys.readouterr().err


def test_flow_matcher_with_known_cameras_triangulates_at_metric_scale():
    settings = RenderSettings(width=128, height=128, supersample=2)
    scene = make_scene(SceneSettings(seed=1))
    K = default_intrinsics(settings)
    c2w = np.stack([np.eye(4), np.eye(4)])
    c2w[1, :3, 3] = [0.4, 0.0, 0.0]
    views = [render(scene, c, K, settings) for c in c2w]
    images = np.stack([v.rgb for v in views])
    matcher = FlowMatcher(64, 128)
    pm = matcher.match(images, [(0, 1)], K=K, w2c=np.linalg.inv(c2w))[0]
    true = cv2.resize(views[0].depth, (64, 64), interpolation=cv2.INTER_NEAREST)
    good = pm.conf_i > 0.3
    assert good.mean() > 0.5 and matcher.log["focal_source"] == "known cameras"
    assert np.median(np.abs(pm.pts_i[..., 2][good] / true[good] - 1)) < 0.02
    # without cameras the pair's baseline is one unit: the same geometry at 1 / 0.4 the scale
    unit = FlowMatcher(64, 128, focal_prior_px=float(K[0, 0])).match(images, [(0, 1)])[0]
    assert np.median(unit.pts_i[..., 2][good] * 0.4 / true[good]) == pytest.approx(1.0, abs=0.05)
    with pytest.raises(MatchingError, match="both K and w2c"):
        matcher.match(images, [(0, 1)], K=K)
    with pytest.raises(MatchingError, match=r"w2c \[2, 4, 4\].*got K \(3, 3\) and w2c \(4, 4\)"):
        matcher.match(images, [(0, 1)], K=K, w2c=np.linalg.inv(c2w)[0])       # one matrix for two images
