"""Gaussian model: initialisation from points, SH colour, the standard 3DGS PLY and the .splat file."""

import numpy as np
import pytest
import torch

from lift_core.cameras import axis_angle_to_rotmat, rotmat_to_quat_wxyz
from lift_core.splatting.gaussians import (
    PLY_PROPERTIES,
    from_points,
    knn_mean_distance,
    load_ply,
    save_ply,
    save_splat,
    sh_to_rgb,
    world_covariances,
)


def grid_points(spacing=0.1, n=6):
    r = np.arange(n) * spacing
    return np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)


def test_initialisation_from_points_follows_3dgs():
    pts = grid_points()
    colours = np.tile(np.array([[200, 30, 90]], np.uint8), (len(pts), 1))
    g = from_points(pts, colours)
    inner = np.all((pts > 0.05) & (pts < 0.45), axis=1)        # interior points: 6 neighbours at 0.1
    assert torch.allclose(g.scales[torch.from_numpy(inner)], torch.full((int(inner.sum()), 3), 0.1), atol=1e-6)
    assert torch.allclose(g.opacities, torch.full((len(g),), 0.1))
    assert torch.allclose(g.colors(torch.tensor([5.0, -3.0, 1.0])), torch.tensor([200, 30, 90]) / 255.0, atol=1e-6)


def brute_knn(points: np.ndarray, k: int = 3) -> np.ndarray:
    """Every pair in float64: the RMS distance of each point to its k nearest others."""
    d2 = ((points[:, None, :] - points[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    return np.sqrt(np.sort(d2, axis=1)[:, :k].mean(1))


def test_knn_distance_is_every_pairs_on_dense_flat_thin_clustered_and_duplicated_clouds():
    rng = np.random.default_rng(3)
    near = rng.normal(size=(1500, 3)) * 0.01
    clouds = {
        "uniform": rng.random((2000, 3)),
        "plane": np.c_[rng.random((2000, 2)), np.zeros(2000)],
        "line": np.c_[rng.random(1500), np.zeros((1500, 2))],
        # dense near the camera, a sparse far background and a few far outliers: a pointmap's cloud, where a
        # grid sized for the dense part leaves the far points short of neighbours for several coarser grids
        "pointmap-like": np.r_[near, rng.normal(size=(300, 3)) * 2.0, rng.normal(size=(5, 3)) * 500.0],
        "duplicates": np.repeat(rng.random((300, 3)), 4, axis=0),      # each point and 3 copies
    }
    for name, points in clouds.items():
        got = knn_mean_distance(torch.from_numpy(points)).numpy()
        np.testing.assert_allclose(got, brute_knn(points), rtol=1e-9, atol=1e-12, err_msg=name)
    assert np.all(knn_mean_distance(torch.from_numpy(clouds["duplicates"])).numpy() == 0.0)
    with pytest.raises(ValueError, match="more than 3 points"):
        knn_mean_distance(torch.zeros(3, 3))


def test_sh_degree_one_is_view_dependent_and_degree_zero_is_not():
    sh = torch.zeros(1, 16, 3)
    sh[0, 3, 0] = 1.0                        # the x-aligned degree-1 coefficient of the red channel
    left, right = torch.tensor([[-1.0, 0, 0]]), torch.tensor([[1.0, 0, 0]])
    assert sh_to_rgb(sh, left, 0)[0, 0] == sh_to_rgb(sh, right, 0)[0, 0] == 0.5
    assert sh_to_rgb(sh, left, 1)[0, 0] > 0.5 > sh_to_rgb(sh, right, 1)[0, 0]


def random_gaussians(n=50):
    g = from_points(np.random.default_rng(0).random((n, 3)), np.random.default_rng(1).integers(0, 255, (n, 3)))
    g.sh = torch.randn(n, 16, 3)
    g.quats = torch.randn(n, 4)
    g.opacity_logits = torch.randn(n)
    g.log_scales = torch.randn(n, 3)
    return g


def test_ply_round_trip_is_exact_and_plyfile_reads_62_properties(tmp_path):
    plyfile = pytest.importorskip("plyfile")
    g = random_gaussians()
    save_ply(g, tmp_path / "g.ply")
    back = load_ply(tmp_path / "g.ply")
    for a, b in ((g.means, back.means), (g.quats, back.quats), (g.log_scales, back.log_scales),
                 (g.opacity_logits, back.opacity_logits), (g.sh, back.sh)):
        assert torch.equal(a, b)
    vertex = plyfile.PlyData.read(str(tmp_path / "g.ply"))["vertex"]
    assert [p.name for p in vertex.properties] == PLY_PROPERTIES and len(PLY_PROPERTIES) == 62
    # f_rest is channel-major: f_rest_0..14 are red's 15 higher coefficients.
    assert np.allclose(vertex["f_rest_14"], g.sh[:, 15, 0].numpy()) and np.allclose(vertex["f_rest_15"], g.sh[:, 1, 1].numpy())
    assert np.allclose(vertex["rot_0"], g.quats[:, 0].numpy()) and np.allclose(vertex["opacity"], g.opacity_logits.numpy())


def test_splat_file_has_32_bytes_a_splat(tmp_path):
    g = random_gaussians(10)
    save_splat(g, tmp_path / "g.splat")
    raw = np.fromfile(tmp_path / "g.splat", dtype=[("pos", "<f4", 3), ("scale", "<f4", 3), ("rgba", "u1", 4),
                                                    ("rot", "u1", 4)])
    assert (tmp_path / "g.splat").stat().st_size == 320
    first = int(torch.argmax(g.log_scales.sum(-1).exp() * g.opacities))
    assert np.allclose(raw["pos"][0], g.means[first].numpy())
    assert np.allclose(raw["scale"][0], g.scales[first].numpy())


def test_loading_something_else_is_a_clear_error(tmp_path):
    (tmp_path / "x.ply").write_text("not a ply")
    with pytest.raises(ValueError, match="not a PLY file"):
        load_ply(tmp_path / "x.ply")


def test_covariances_rotate_the_scaled_axes():
    scales = np.array([[1.0, 2.0, 3.0]])
    R = axis_angle_to_rotmat([0, 0, 1], np.pi / 2)             # x -> y, y -> -x
    q = rotmat_to_quat_wxyz(R)[None] * 3.0                     # any norm
    expected = np.diag([4.0, 1.0, 9.0])                         # the x scale now along y and the y scale along x
    np.testing.assert_allclose(world_covariances(q, scales)[0], expected, atol=1e-12)
    np.testing.assert_allclose(world_covariances(np.array([[1.0, 0, 0, 0]]), scales)[0], np.diag([1.0, 4.0, 9.0]))
