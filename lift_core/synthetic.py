"""Ground-truth synthetic scenes: a textured room with boxes and spheres, ray cast analytically (docs/synthetic.md).

The renderer intersects camera rays with analytic primitives in numpy; it shares no code with Gaussian splatting, so
the splatting engine can be scored against it. Shading is view-independent (solid 3-D texture times Lambert lighting
from a fixed direction), so every view of a point has the same colour, as 3DGS with degree-0 colour assumes.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from lift_core.cameras import intrinsics_from_fov, pixel_rays
from lift_core.config import RenderSettings, SceneSettings

_EPS = 1e-6
_LIGHT = np.array([0.4, -0.8, -0.45]) / np.linalg.norm([0.4, -0.8, -0.45])  # towards the light (up, left, back)


@dataclass(frozen=True)
class Box:
    centre: np.ndarray      # [3]
    half: np.ndarray        # [3] half extents in the box frame
    yaw: float              # rotation about the world y axis, radians
    colour: np.ndarray      # [3] in [0, 1]


@dataclass(frozen=True)
class Sphere:
    centre: np.ndarray
    radius: float
    colour: np.ndarray


@dataclass(frozen=True)
class Scene:
    """A room (axis-aligned box seen from inside, six walls of their own colour) and objects in it."""

    settings: SceneSettings
    room_min: np.ndarray    # [3]
    room_max: np.ndarray    # [3]
    wall_colours: np.ndarray  # [6, 3]: -x, +x, -y (ceiling), +y (floor), -z, +z
    objects: tuple[Box | Sphere, ...]
    noise_seed: int


@dataclass(frozen=True)
class Render:
    """One rendered view: rgb [H, W, 3] uint8, depth [H, W] float32 z-depth (0 = invalid), mask [H, W] bool."""

    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray


def make_scene(settings: SceneSettings) -> Scene:
    """Build the seeded scene: the input camera sits at the origin looking down +z, the floor below it (+y)."""
    rng = np.random.default_rng(settings.seed)
    h = settings.room_half_extent
    room_min = np.array([-h, -0.7 * h, -0.8 * h]) * rng.uniform(0.9, 1.1, 3)
    room_max = np.array([h, 0.7 * h, 1.2 * h]) * rng.uniform(0.9, 1.1, 3)
    wall_colours = rng.uniform(0.25, 0.95, (6, 3))
    objects: list[Box | Sphere] = []
    # Objects float in front of the input camera, 2.2 to 0.8 * h away: clear of every camera of the official plan
    # (all within 1.7 of the input camera horizontally) and inside the input view's field of view.
    for _ in range(settings.num_objects):
        azimuth = rng.uniform(-0.45, 0.45)
        dist = rng.uniform(2.2, max(2.3, 0.8 * h))
        centre = np.array([dist * np.sin(azimuth), rng.uniform(-0.3, 0.3) * dist, dist * np.cos(azimuth)])
        colour = rng.uniform(0.2, 1.0, 3)
        if rng.random() < 0.5:
            objects.append(Box(centre, rng.uniform(0.2, 0.6, 3), float(rng.uniform(0, np.pi / 2)), colour))
        else:
            objects.append(Sphere(centre, float(rng.uniform(0.25, 0.6)), colour))
    return Scene(settings, room_min, room_max, wall_colours, tuple(objects), int(rng.integers(2**31)))


def default_intrinsics(render: RenderSettings) -> np.ndarray:
    """Return the K [3, 3] of rendered views: square pixels, principal point at the image centre."""
    return intrinsics_from_fov(render.width, render.height, render.fov_x_deg)


# --- ray casting -------------------------------------------------------------------------------------------------

def _hit_room(scene: Scene, o: np.ndarray, d: np.ndarray):
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = np.where(d > 0, scene.room_max, scene.room_min)
        t_axes = np.where(np.abs(d) > _EPS, (bound - o) / d, np.inf)
    axis = np.argmin(t_axes, axis=1)
    t = t_axes[np.arange(len(d)), axis]
    wall = 2 * axis + (d[np.arange(len(d)), axis] > 0)
    normal = np.zeros_like(d)
    normal[np.arange(len(d)), axis] = -np.sign(d[np.arange(len(d)), axis])
    return t, normal, scene.wall_colours[wall]


def _hit_box(box: Box, o: np.ndarray, d: np.ndarray):
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])      # box frame -> world
    ol = (o - box.centre) @ R                              # world -> box frame
    dl = d @ R
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(np.abs(dl) > _EPS, 1.0 / dl, 1e12)
        t0 = (-box.half - ol) * inv
        t1 = (box.half - ol) * inv
    tmin = np.minimum(t0, t1)
    tmax = np.maximum(t0, t1)
    axis = np.argmax(tmin, axis=1)
    t_near = tmin[np.arange(len(d)), axis]
    t_far = tmax.min(axis=1)
    hit = (t_near <= t_far) & (t_near > _EPS)
    t = np.where(hit, t_near, np.inf)
    normal_l = np.zeros_like(d)
    normal_l[np.arange(len(d)), axis] = -np.sign(dl[np.arange(len(d)), axis])
    return t, normal_l @ R.T


def _hit_sphere(sphere: Sphere, o: np.ndarray, d: np.ndarray):
    oc = o - sphere.centre
    a = np.einsum("ij,ij->i", d, d)
    b = 2.0 * (d @ oc)
    c = oc @ oc - sphere.radius**2
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / (2 * a)
    t = np.where((disc >= 0) & (t > _EPS), t, np.inf)
    p = o + d * np.where(np.isfinite(t), t, 0.0)[:, None]
    return t, (p - sphere.centre) / sphere.radius


def cast(scene: Scene, c2w: np.ndarray, K: np.ndarray, width: int, height: int):
    """Cast one ray per pixel centre; return (z-depth [H*W], world points [H*W, 3], normals, base colours).

    Rays are scaled so their camera-frame z is 1, hence the ray parameter is the z-depth itself.
    """
    rays = pixel_rays(K, width, height).reshape(-1, 3)
    d = rays @ c2w[:3, :3].T
    o = c2w[:3, 3]
    t, normal, colour = _hit_room(scene, o, d)
    for obj in scene.objects:
        if isinstance(obj, Box):
            t_obj, n_obj = _hit_box(obj, o, d)
        else:
            t_obj, n_obj = _hit_sphere(obj, o, d)
        closer = t_obj < t
        t = np.where(closer, t_obj, t)
        normal[closer] = n_obj[closer]
        colour[closer] = obj.colour
    points = o + d * t[:, None]
    return t, points, normal, colour


@lru_cache(maxsize=64)
def _noise_tables(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    perm = rng.permutation(256).astype(np.int64)
    return np.concatenate([perm, perm, perm]), rng.random(256).astype(np.float32)


def _value_noise(points: np.ndarray, frequency: float, seed: int) -> np.ndarray:
    """Return smooth noise in [0, 1] at points [N, 3]: lattice values by a seeded permutation table (period 256),
    trilinear with a smoothstep fade."""
    perm, values = _noise_tables(seed)
    p = (points * frequency).astype(np.float32)
    base = np.floor(p)
    f = p - base
    f = f * f * (3 - 2 * f)
    b = base.astype(np.int64) & 255
    out = np.zeros(len(p), np.float32)
    for dx in (0, 1):
        px = perm[b[:, 0] + dx]
        wx = f[:, 0] if dx else 1 - f[:, 0]
        for dy in (0, 1):
            pxy = perm[px + b[:, 1] + dy]
            wxy = wx * (f[:, 1] if dy else 1 - f[:, 1])
            for dz in (0, 1):
                out += wxy * (f[:, 2] if dz else 1 - f[:, 2]) * values[perm[pxy + b[:, 2] + dz]]
    return out.astype(np.float64)


def shade(scene: Scene, points: np.ndarray, normals: np.ndarray, base: np.ndarray) -> np.ndarray:
    """Return float colours [N, 3] in [0, 1]: solid texture (3 noise octaves + a coarse checker) times Lambert light."""
    s = scene.settings.texture_scale
    tex = (0.5 * _value_noise(points, 2.0 * s, scene.noise_seed)
           + 0.3 * _value_noise(points, 6.0 * s, scene.noise_seed + 1)
           + 0.2 * _value_noise(points, 15.0 * s, scene.noise_seed + 2))
    checker = (np.floor(points * 1.25 * s).astype(np.int64).sum(axis=1) & 1).astype(np.float64)
    albedo = base * (0.35 + 0.65 * tex)[:, None] * (0.8 + 0.2 * checker)[:, None]
    light = 0.45 + 0.55 * np.clip(normals @ _LIGHT, 0.0, 1.0)
    return np.clip(albedo * light[:, None], 0.0, 1.0)


def render(scene: Scene, c2w: np.ndarray, K: np.ndarray, settings: RenderSettings) -> Render:
    """Render one view at `settings`' resolution (K is for that resolution).

    RGB is box-filtered from `supersample`^2 samples per pixel; depth and mask come from the pixel-centre ray.
    """
    W, H, ss = settings.width, settings.height, settings.supersample
    depth, points, normals, base = cast(scene, c2w, K, W, H)
    if ss > 1:
        Kss = K.copy()
        Kss[:2] *= ss
        _, points, normals, base = cast(scene, c2w, Kss, W * ss, H * ss)
    rgb = shade(scene, points, normals, base).reshape(H * ss, W * ss, 3)
    if ss > 1:
        rgb = cv2.resize(rgb, (W, H), interpolation=cv2.INTER_AREA)
    valid = np.isfinite(depth) & (depth > 0)
    depth = np.where(valid, depth, 0.0).astype(np.float32).reshape(H, W)
    rgb8 = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)
    return Render(rgb8, depth, valid.reshape(H, W))
