"""COLMAP text models: the real fountain-P11 cameras read right, and written models read back exactly."""

import numpy as np
import pytest

from lift_core.cameras import make_c2w, quat_wxyz_to_rotmat
from lift_core.evaluation.colmap import ColmapError, read_colmap_text, write_colmap_text


def test_fountain_cameras_converge_on_the_fountain(fountain):
    model = read_colmap_text(fountain / "sparse" / "0")
    assert [im.name for im in model.images] == [f"{i:04d}.jpg" for i in range(11)]
    K = model.cameras[1].K()
    assert K[0, 0] == pytest.approx(689.87) and K[1, 2] == pytest.approx(251.8275)
    c2w = np.stack([im.c2w for im in model.images])
    centres, axes = c2w[:, :3, 3], c2w[:, :3, 2]
    # The point closest to all optical axes (least squares) is the fountain: in front of every camera, 8-10 m away.
    A = sum(np.eye(3) - np.outer(a, a) for a in axes)
    b = sum((np.eye(3) - np.outer(a, a)) @ c for a, c in zip(axes, centres))
    target = np.linalg.solve(A, b)
    depth = np.einsum("ij,ij->i", target - centres, axes)
    assert np.all(depth > 6.0) and np.all(depth < 12.0)
    # Consecutive views are neighbours on one arc (no jumps from a wrong quaternion order).
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert steps.max() < 2.5 * np.median(steps)


def test_written_model_reads_back(tmp_path):
    rng = np.random.default_rng(0)
    c2w = make_c2w(quat_wxyz_to_rotmat(rng.normal(size=(5, 4))), rng.normal(size=(5, 3)))
    K = np.array([[100.0, 0, 32], [0, 101.0, 24], [0, 0, 1]])
    names = [f"{i}.png" for i in range(5)]
    write_colmap_text(tmp_path, names, c2w, K, 64, 48)
    model = read_colmap_text(tmp_path)
    assert [im.name for im in model.images] == names
    assert np.abs(np.stack([im.c2w for im in model.images]) - c2w).max() < 1e-9
    assert np.allclose(model.cameras[3].K(), K)


def test_malformed_model_names_file_and_line(tmp_path):
    with pytest.raises(ColmapError, match="cameras.txt: file not found"):
        read_colmap_text(tmp_path)
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 64 48 100 100 32\n")
    with pytest.raises(ColmapError, match=r"cameras.txt:1: PINHOLE takes 4 params, got 3"):
        read_colmap_text(tmp_path)
