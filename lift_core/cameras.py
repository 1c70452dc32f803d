"""Camera conventions and every conversion between them (the only place that converts; docs/conventions.md).

Internal convention: OpenCV axes (x right, y down, z forward), poses as 4x4 camera-to-world float64 (`c2w`),
intrinsics `K` in pixels for the resolution of the image they accompany, pixel centres at +0.5 (COLMAP's convention:
the centre of pixel (col, row) is the continuous point (col + 0.5, row + 0.5)).
All functions are batched over leading dimensions and work on numpy arrays; `quat_wxyz_to_rotmat` also takes torch
tensors (differentiable) for the optimisers.
"""

from __future__ import annotations

import numpy as np
import torch

# OpenCV camera axes expressed in OpenGL/nerfstudio camera axes (x right, y up, z back) and back: the same flip.
_FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])


def _as_f64(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def make_c2w(R, t) -> np.ndarray:
    """Return [..., 4, 4] homogeneous poses from rotations [..., 3, 3] and translations [..., 3]."""
    R, t = _as_f64(R), _as_f64(t)
    out = np.zeros(R.shape[:-2] + (4, 4))
    out[..., :3, :3] = R
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def c2w_to_w2c(c2w) -> np.ndarray:
    """Invert rigid poses [..., 4, 4] exactly (R^T, -R^T t); works both ways (w2c -> c2w too)."""
    c2w = _as_f64(c2w)
    R = c2w[..., :3, :3]
    t = c2w[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_c2w(Rt, -np.einsum("...ij,...j->...i", Rt, t))


w2c_to_c2w = c2w_to_w2c


def quat_wxyz_to_rotmat(q):
    """Return rotation matrices [..., 3, 3] from Hamilton quaternions [..., 4] (w, x, y, z); q is normalised first.

    Works on numpy arrays (float64; a zero quaternion is an error) and on torch tensors (differentiable, dtype kept;
    a zero quaternion is clamped), so the optimisers and the conversions share one formula.
    """
    if isinstance(q, torch.Tensor):
        xp = torch
        q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    else:
        xp = np
        q = _as_f64(q)
        norm = np.linalg.norm(q, axis=-1, keepdims=True)
        if np.any(norm < 1e-12):
            raise ValueError("quaternion of zero length: cannot convert to a rotation")
        q = q / norm
    w, x, y, z = (q[..., i] for i in range(4))
    return xp.stack(
        [
            xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            xp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            xp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rotmat_to_quat_wxyz(R) -> np.ndarray:
    """Return unit Hamilton quaternions [..., 4] (w, x, y, z) with w >= 0 from rotation matrices [..., 3, 3].

    Uses the largest-diagonal branch per matrix (Shepperd's method), so it stays accurate near 180 degrees.
    """
    R = _as_f64(R)
    m = R.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    trace = np.trace(m, axis1=1, axis2=2)
    diag = np.diagonal(m, axis1=1, axis2=2)
    choice = np.argmax(np.concatenate([trace[:, None], diag], axis=1), axis=1)
    for i in range(m.shape[0]):
        r = m[i]
        c = choice[i]
        if c == 0:
            s = 2.0 * np.sqrt(max(1.0 + trace[i], 1e-300))
            q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
        elif c == 1:
            s = 2.0 * np.sqrt(max(1.0 + r[0, 0] - r[1, 1] - r[2, 2], 1e-300))
            q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
        elif c == 2:
            s = 2.0 * np.sqrt(max(1.0 + r[1, 1] - r[0, 0] - r[2, 2], 1e-300))
            q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(max(1.0 + r[2, 2] - r[0, 0] - r[1, 1], 1e-300))
            q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
        out[i] = q
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    out[out[:, 0] < 0] *= -1.0
    return out.reshape(R.shape[:-2] + (4,))


def axis_angle_to_rotmat(axis, angle) -> np.ndarray:
    """Return [..., 3, 3] rotations by `angle` radians [...] about unit-normalised `axis` [..., 3] (Rodrigues)."""
    axis = _as_f64(axis)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = _as_f64(angle)
    half = angle / 2.0
    q = np.concatenate([np.cos(half)[..., None], np.sin(half)[..., None] * axis], axis=-1)
    return quat_wxyz_to_rotmat(q)


def rotation_angle_deg(R_a, R_b) -> np.ndarray:
    """Return the geodesic angle in degrees [...] between rotations R_a and R_b [..., 3, 3]."""
    R = np.einsum("...ji,...jk->...ik", _as_f64(R_a), _as_f64(R_b))
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


# --- COLMAP: world-to-camera, Hamilton quaternion (w, x, y, z) + translation, OpenCV camera axes -------------------

def colmap_to_c2w(qvec, tvec) -> np.ndarray:
    """Return c2w [..., 4, 4] from COLMAP's world-to-camera quaternion [..., 4] (wxyz) and translation [..., 3]."""
    return c2w_to_w2c(make_c2w(quat_wxyz_to_rotmat(qvec), tvec))


def c2w_to_colmap(c2w) -> tuple[np.ndarray, np.ndarray]:
    """Return COLMAP's (qvec [..., 4] wxyz with w >= 0, tvec [..., 3]) world-to-camera for c2w [..., 4, 4]."""
    w2c = c2w_to_w2c(c2w)
    return rotmat_to_quat_wxyz(w2c[..., :3, :3]), w2c[..., :3, 3]


# --- LLFF poses_bounds.npy: 3x5 rows [R | t | hwf], camera columns [down, right, back] -------------------------------

def llff_to_c2w(poses_3x5) -> tuple[np.ndarray, np.ndarray]:
    """Return (c2w [..., 4, 4] OpenCV, hwf [..., 3]) from LLFF pose matrices [..., 3, 5].

    LLFF stores the camera's down, right and back axes as the first three columns; OpenCV wants right, down, forward.
    hwf is height, width, focal at the resolution the poses were computed for (full resolution).
    """
    p = _as_f64(poses_3x5)
    if p.shape[-2:] != (3, 5):
        raise ValueError(f"LLFF poses must have shape [..., 3, 5], got {p.shape}")
    down, right, back, t, hwf = (p[..., :, i] for i in range(5))
    R = np.stack([right, down, -back], axis=-1)
    return make_c2w(R, t), hwf


def c2w_to_llff(c2w, hwf) -> np.ndarray:
    """Return LLFF pose matrices [..., 3, 5] ([down, right, back, t, hwf] columns) from OpenCV c2w and hwf [..., 3]."""
    c2w = _as_f64(c2w)
    hwf = np.broadcast_to(_as_f64(hwf), c2w.shape[:-2] + (3,))
    right, down, forward = (c2w[..., :3, i] for i in range(3))
    return np.stack([down, right, -forward, c2w[..., :3, 3], hwf], axis=-1)


# --- nerfstudio / OpenGL transforms.json: c2w with camera axes [right, up, back] ------------------------------------

def _applied_4x4(applied_transform) -> np.ndarray:
    A = _as_f64(applied_transform)
    if A.shape == (3, 4):
        A = np.vstack([A, [0.0, 0.0, 0.0, 1.0]])
    if A.shape != (4, 4):
        raise ValueError(f"applied_transform must be 3x4 or 4x4, got {A.shape}")
    return A


def nerfstudio_to_c2w(transform_matrix, applied_transform=None) -> np.ndarray:
    """Return OpenCV c2w [..., 4, 4] from nerfstudio `transform_matrix` [..., 4, 4] (OpenGL camera axes).

    nerfstudio's COLMAP export writes poses in a world rotated by `applied_transform` (3x4); passing it returns the
    poses in the original (COLMAP) world, so cameras from transforms.json and from the COLMAP model agree.
    """
    c2w = _as_f64(transform_matrix) @ _FLIP_YZ
    if applied_transform is not None:
        c2w = np.linalg.inv(_applied_4x4(applied_transform)) @ c2w
    return c2w


def c2w_to_nerfstudio(c2w, applied_transform=None) -> np.ndarray:
    """Return nerfstudio `transform_matrix` [..., 4, 4] (OpenGL camera axes) from OpenCV c2w [..., 4, 4]."""
    c2w = _as_f64(c2w)
    if applied_transform is not None:
        c2w = _applied_4x4(applied_transform) @ c2w
    return c2w @ _FLIP_YZ


# --- MotionCtrl RT: world-to-camera rows [R | t] flattened to 12, relative to the clip's first frame ---------------

def c2w_to_motionctrl_rt(c2w) -> np.ndarray:
    """Return MotionCtrl's RT [T, 12] for a clip's poses c2w [T, 4, 4].

    Row k is camera k's world-to-camera [R | t] in the coordinates of camera 0, flattened row-major; row 0 is
    [I | 0]. MotionCtrl's translation scaling ([3, 1, 4] * speed) belongs to the generator, not to this conversion.
    """
    c2w = _as_f64(c2w)
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4):
        raise ValueError(f"a clip's c2w must have shape [T, 4, 4], got {c2w.shape}")
    rel_w2c = c2w_to_w2c(c2w) @ c2w[0]
    return rel_w2c[:, :3, :4].reshape(-1, 12)


def motionctrl_rt_to_c2w(rt) -> np.ndarray:
    """Return c2w [T, 4, 4] relative to the clip's first camera from MotionCtrl RT rows [T, 12]."""
    rt = _as_f64(rt)
    if rt.ndim != 2 or rt.shape[1] != 12:
        raise ValueError(f"MotionCtrl RT must have shape [T, 12], got {rt.shape}")
    m = rt.reshape(-1, 3, 4)
    return c2w_to_w2c(make_c2w(m[:, :, :3], m[:, :, 3]))


# --- gsplat: viewmats are world-to-camera in OpenCV axes --------------------------------------------------------------

def c2w_to_viewmats(c2w) -> np.ndarray:
    """Return gsplat `viewmats` [..., 4, 4]: world-to-camera with OpenCV axes, float32 as gsplat expects."""
    return c2w_to_w2c(c2w).astype(np.float32)


# --- intrinsics, projection, interpolation -----------------------------------------------------------------------------

def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Return a 3x3 pinhole K (pixels, pixel centres at +0.5)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def intrinsics_from_fov(width: int, height: int, fov_x_deg: float) -> np.ndarray:
    """Return K [3, 3] of a width x height image with a horizontal field of view: square pixels, centred."""
    f = 0.5 * width / np.tan(np.radians(fov_x_deg) / 2)
    return intrinsics(f, f, width / 2, height / 2)


def scale_intrinsics(K, from_size: tuple[int, int], to_size: tuple[int, int]) -> np.ndarray:
    """Return K [..., 3, 3] for an image resized from `from_size` to `to_size` (both (width, height)).

    With pixel centres at +0.5 the continuous image plane scales linearly, so fx, cx scale by the width ratio and
    fy, cy by the height ratio, with no half-pixel shift.
    """
    K = _as_f64(K).copy()
    sx = to_size[0] / from_size[0]
    sy = to_size[1] / from_size[1]
    K[..., 0, :] *= sx
    K[..., 1, :] *= sy
    return K


def project_points(points_world, c2w, K) -> tuple[np.ndarray, np.ndarray]:
    """Project world points [..., N, 3] into a camera; return (pixels [..., N, 2] continuous, z-depth [..., N])."""
    w2c = c2w_to_w2c(c2w)
    pts = _as_f64(points_world)
    cam = np.einsum("...ij,...nj->...ni", w2c[..., :3, :3], pts) + w2c[..., None, :3, 3]
    z = cam[..., 2]
    uvw = np.einsum("...ij,...nj->...ni", _as_f64(K), cam)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[..., :2] / uvw[..., 2:3]
    return uv, z


def in_image(uv: np.ndarray, z: np.ndarray, width: int, height: int) -> np.ndarray:
    """Mask of the projections (`project_points`' pixels [..., N, 2] and z-depth [..., N]) that fall inside a
    width x height image in front of the camera."""
    return (z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] < width) & (uv[..., 1] >= 0) & (uv[..., 1] < height)


def pixel_rays(K, width: int, height: int) -> np.ndarray:
    """Return camera-frame ray directions [H, W, 3] through pixel centres, scaled so that z = 1.

    A point at ray * d therefore has z-depth d.
    """
    u = np.arange(width) + 0.5
    v = np.arange(height) + 0.5
    uu, vv = np.meshgrid(u, v)
    K = _as_f64(K)
    x = (uu - K[0, 2] - K[0, 1] * (vv - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (vv - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def interpolate_pose(c2w_a, c2w_b, t: float) -> np.ndarray:
    """Return the pose a fraction t in [0, 1] from c2w_a to c2w_b: rotation by slerp, camera centre by lerp."""
    c2w_a, c2w_b = _as_f64(c2w_a), _as_f64(c2w_b)
    qa = rotmat_to_quat_wxyz(c2w_a[:3, :3])
    qb = rotmat_to_quat_wxyz(c2w_b[:3, :3])
    dot = float(np.dot(qa, qb))
    if dot < 0.0:
        qb, dot = -qb, -dot
    if dot > 1.0 - 1e-12:
        q = qa + t * (qb - qa)
    else:
        theta = np.arccos(dot)
        q = (np.sin((1 - t) * theta) * qa + np.sin(t * theta) * qb) / np.sin(theta)
    centre = (1 - t) * c2w_a[:3, 3] + t * c2w_b[:3, 3]
    return make_c2w(quat_wxyz_to_rotmat(q), centre)

