"""LLFF reader: a written fixture with known geometry projects into its images."""

import cv2
import numpy as np
import pytest

from lift_core.cameras import c2w_to_llff, project_points
from lift_core.config import DirectionSettings
from lift_core.evaluation.llff import read_llff
from lift_core.trajectory import direction_motion


def write_fixture(root, n=5, W=80, H=60, f=70.0):
    (root / "images").mkdir(parents=True)
    left = DirectionSettings(name="left", motion="orbit", step=4.0, pivot_distance=3.0)
    c2w = np.stack([direction_motion(left, k) for k in range(n)])
    rows = c2w_to_llff(c2w, [H * 2.0, W * 2.0, f * 2.0]).reshape(n, 15)   # full resolution: twice the images
    np.save(root / "poses_bounds.npy", np.concatenate([rows, np.tile([1.0, 10.0], (n, 1))], axis=1))
    for k in range(n):
        cv2.imwrite(str(root / "images" / f"img_{k:02d}.png"), np.full((H, W, 3), 40 * k, np.uint8))
    return c2w


def test_llff_reader_puts_scene_points_in_front_and_inside_the_images(tmp_path):
    c2w = write_fixture(tmp_path)
    scene = read_llff(tmp_path)
    assert np.abs(scene.c2w - c2w).max() < 1e-9
    assert scene.K[0, 0] == pytest.approx(70.0) and scene.K[0, 2] == pytest.approx(40.0)
    assert scene.names == [f"img_{k:02d}.png" for k in range(5)]
    pts = np.random.default_rng(0).uniform([-0.5, -0.4, 2.5], [0.5, 0.4, 3.5], (100, 3))   # around the pivot
    for k in range(5):
        uv, z = project_points(pts, scene.c2w[k], scene.K)
        assert np.all(z > 0)
        assert np.all((uv >= 0) & (uv <= [80, 60]))


def test_llff_reader_errors_name_the_problem(tmp_path):
    with pytest.raises(FileNotFoundError, match="poses_bounds.npy: missing"):
        read_llff(tmp_path)
    write_fixture(tmp_path)
    (tmp_path / "images" / "img_04.png").unlink()
    with pytest.raises(ValueError, match="4 images but poses_bounds.npy has 5 poses"):
        read_llff(tmp_path)
