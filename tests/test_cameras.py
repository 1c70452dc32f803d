"""Camera conventions: every conversion round-trips to 1e-9 and agrees with independent geometric facts."""

import numpy as np
import pytest

from lift_core import cameras as C


def random_c2w(rng, n):
    q = rng.normal(size=(n, 4))
    return C.make_c2w(C.quat_wxyz_to_rotmat(q), rng.uniform(-5, 5, (n, 3)))


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def test_quaternion_round_trip_and_known_rotation(rng):
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    assert np.abs(C.rotmat_to_quat_wxyz(C.quat_wxyz_to_rotmat(q)) - q).max() < 1e-9
    # 90 degrees about z maps x to y (Hamilton convention, active rotation).
    R = C.quat_wxyz_to_rotmat([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    assert np.allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_quaternion_near_180_degrees_is_accurate():
    R = C.axis_angle_to_rotmat([1.0, 1.0, 0.0], np.pi - 1e-9)
    assert np.abs(C.quat_wxyz_to_rotmat(C.rotmat_to_quat_wxyz(R)) - R).max() < 1e-9


def test_c2w_w2c_round_trip(rng):
    c2w = random_c2w(rng, 50)
    assert np.abs(C.w2c_to_c2w(C.c2w_to_w2c(c2w)) - c2w).max() < 1e-9
    assert np.abs(C.c2w_to_w2c(c2w) @ c2w - np.eye(4)).max() < 1e-9


def test_colmap_round_trip(rng):
    c2w = random_c2w(rng, 50)
    q, t = C.c2w_to_colmap(c2w)
    assert np.abs(C.colmap_to_c2w(q, t) - c2w).max() < 1e-9


def test_llff_round_trip(rng):
    c2w = random_c2w(rng, 50)
    hwf = np.array([480.0, 640.0, 500.0])
    back, hwf_back = C.llff_to_c2w(C.c2w_to_llff(c2w, hwf))
    assert np.abs(back - c2w).max() < 1e-9
    assert np.allclose(hwf_back, hwf)


def test_nerfstudio_round_trip_with_applied_transform(rng):
    c2w = random_c2w(rng, 50)
    applied = np.array([[0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0]])  # nerfstudio's COLMAP export
    for A in (None, applied):
        assert np.abs(C.nerfstudio_to_c2w(C.c2w_to_nerfstudio(c2w, A), A) - c2w).max() < 1e-9


def test_motionctrl_rt_round_trip_and_first_row_identity(rng):
    c2w = random_c2w(rng, 16)
    rt = C.c2w_to_motionctrl_rt(c2w)
    assert rt.shape == (16, 12)
    assert np.allclose(rt[0], [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0], atol=1e-12)
    rel = np.linalg.inv(c2w[0]) @ c2w
    assert np.abs(C.motionctrl_rt_to_c2w(rt) - rel).max() < 1e-9


def test_motionctrl_rt_of_a_camera_moved_right_is_minus_x_translation():
    c2w = np.stack([np.eye(4), C.make_c2w(np.eye(3), [1.0, 0.0, 0.0])])
    rt = C.c2w_to_motionctrl_rt(c2w)
    assert np.allclose(rt[1].reshape(3, 4)[:, 3], [-1.0, 0.0, 0.0])


def look_at(centre, target, down_hint):
    """Independent construction of a camera by its geometric axes (no library conversion involved)."""
    forward = (target - centre) / np.linalg.norm(target - centre)
    right = np.cross(down_hint, forward)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return centre, right, down, forward


def test_llff_and_colmap_poses_of_one_camera_project_points_identically(rng):
    centre, right, down, forward = look_at(np.array([1.0, -2.0, 0.5]), np.array([0.2, 0.3, 6.0]), np.array([0, 1.0, 0]))
    # The LLFF row written by hand: columns [down, right, back, centre, hwf].
    llff = np.stack([down, right, -forward, centre, [480.0, 640.0, 500.0]], axis=1)
    c2w_llff, _ = C.llff_to_c2w(llff)
    # The COLMAP pose written by hand: w2c rotation rows are the camera axes, t = -R centre.
    R_w2c = np.stack([right, down, forward])
    q, t = C.rotmat_to_quat_wxyz(R_w2c), -R_w2c @ centre
    c2w_colmap = C.colmap_to_c2w(q, t)
    K = C.intrinsics(500.0, 500.0, 320.0, 240.0)
    pts = centre + forward * rng.uniform(2, 8, (100, 1)) + rng.normal(size=(100, 3))
    uv_a, z_a = C.project_points(pts, c2w_llff, K)
    uv_b, z_b = C.project_points(pts, c2w_colmap, K)
    assert np.abs(uv_a - uv_b).max() < 1e-9 and np.abs(z_a - z_b).max() < 1e-9
    # A point straight ahead lands on the principal point; one to the camera's right lands right of it.
    uv, z = C.project_points(np.stack([centre + 3 * forward, centre + 3 * forward + right]), c2w_llff, K)
    assert np.allclose(uv[0], [320.0, 240.0]) and z[0] == pytest.approx(3.0)
    assert uv[1, 0] > 320.0 and uv[1, 1] == pytest.approx(240.0)


def test_nerfstudio_camera_looks_down_its_minus_z_axis():
    centre, right, down, forward = look_at(np.zeros(3), np.array([0.0, 0.0, 5.0]), np.array([0, 1.0, 0]))
    gl = np.eye(4)
    gl[:3, :3] = np.stack([right, -down, -forward], axis=1)  # OpenGL: x right, y up, z back
    c2w = C.nerfstudio_to_c2w(gl)
    uv, z = C.project_points(np.array([[0.0, 0.0, 5.0], [0.0, -1.0, 5.0]]), c2w, C.intrinsics(100, 100, 50, 50))
    assert np.allclose(uv[0], [50, 50]) and z[0] == pytest.approx(5.0)
    assert uv[1, 1] < 50  # world -y is up for this camera: above the centre in the image


def test_gsplat_viewmats_project_like_project_points(rng):
    c2w = random_c2w(rng, 3)
    K = C.intrinsics(300.0, 310.0, 160.0, 120.0)
    viewmats = C.c2w_to_viewmats(c2w).astype(np.float64)
    for i in range(3):
        in_front = np.concatenate([rng.uniform(-1, 1, (20, 2)), rng.uniform(2, 6, (20, 1))], axis=1)
        pts = in_front @ c2w[i, :3, :3].T + c2w[i, :3, 3]
        cam = pts @ viewmats[i, :3, :3].T + viewmats[i, :3, 3]
        uv = (cam @ K.T)[:, :2] / cam[:, 2:3]
        ref, _ = C.project_points(pts, c2w[i], K)
        assert np.abs(uv - ref).max() < 1e-4  # float32 viewmats


def test_scale_intrinsics_matches_resampling_with_half_pixel_centres():
    K = C.intrinsics(400.0, 400.0, 320.0, 240.0)
    K2 = C.scale_intrinsics(K, (640, 480), (320, 240))
    pt = np.array([[0.3, -0.2, 4.0]])
    uv, _ = C.project_points(pt, np.eye(4), K)
    uv2, _ = C.project_points(pt, np.eye(4), K2)
    assert np.allclose(uv2, uv / 2.0)
    # The centre of pixel 0 in the half-size image covers original pixels 0 and 1, whose shared edge is x = 1.
    rays = C.pixel_rays(K2, 320, 240)
    u_full, _ = C.project_points(rays[0, 0][None] * 4.0, np.eye(4), K)
    assert u_full[0, 0] == pytest.approx(1.0)


def test_interpolate_pose_halfway_is_half_the_rotation_and_the_midpoint():
    a = np.eye(4)
    b = C.make_c2w(C.axis_angle_to_rotmat([0, 1.0, 0], np.radians(90)), [2.0, 0.0, 4.0])
    mid = C.interpolate_pose(a, b, 0.5)
    assert C.rotation_angle_deg(a[:3, :3], mid[:3, :3]) == pytest.approx(45.0)
    assert C.rotation_angle_deg(mid[:3, :3], b[:3, :3]) == pytest.approx(45.0)
    assert np.allclose(mid[:3, 3], [1.0, 0.0, 2.0])
    assert np.allclose(C.interpolate_pose(a, b, 1.0), b)


def test_quaternion_to_rotation_on_torch_matches_numpy_and_is_differentiable(rng):
    import torch

    q = rng.normal(size=(10, 4))
    qt = torch.tensor(q, requires_grad=True)
    Rt = C.quat_wxyz_to_rotmat(qt)
    assert np.abs(Rt.detach().numpy() - C.quat_wxyz_to_rotmat(q)).max() < 1e-12
    Rt.sum().backward()
    assert qt.grad is not None and torch.isfinite(qt.grad).all()
