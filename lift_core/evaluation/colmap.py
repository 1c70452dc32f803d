"""COLMAP models: read text (cameras.txt / images.txt) and binary (cameras.bin / images.bin) models, write text
models, with cameras in the internal convention. Files newer COLMAP versions add beside them (rigs, frames) are
ignored; `read_colmap` takes whichever of the two formats the folder holds."""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lift_core.cameras import c2w_to_colmap, colmap_to_c2w, intrinsics

# Parameter counts of COLMAP's camera models (colmap/src/colmap/sensor/models.h).
CAMERA_MODEL_PARAMS = {
    "SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8, "OPENCV_FISHEYE": 8,
    "FULL_OPENCV": 12, "FOV": 5, "SIMPLE_RADIAL_FISHEYE": 4, "RADIAL_FISHEYE": 5, "THIN_PRISM_FISHEYE": 12,
}

# The model ids of cameras.bin, in COLMAP's order (colmap/src/colmap/sensor/models.h).
CAMERA_MODEL_IDS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "OPENCV_FISHEYE", "FULL_OPENCV",
                    "FOV", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "THIN_PRISM_FISHEYE",
                    "RAD_TAN_THIN_PRISM_FISHEYE")
CAMERA_MODEL_PARAMS["RAD_TAN_THIN_PRISM_FISHEYE"] = 16


class ColmapError(ValueError):
    """A COLMAP model on disk is missing or malformed; the message names the file and line."""


@dataclass(frozen=True)
class ColmapCamera:
    id: int
    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def K(self) -> np.ndarray:
        """Return the pinhole part of the camera as K [3, 3] (COLMAP's pixel-centre-at-0.5 convention, unchanged)."""
        p = self.params
        if self.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "FOV", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE"):
            return intrinsics(p[0], p[0], p[1], p[2])
        return intrinsics(p[0], p[1], p[2], p[3])


@dataclass(frozen=True)
class ColmapImage:
    id: int
    c2w: np.ndarray   # [4, 4] OpenCV camera-to-world
    camera_id: int
    name: str


@dataclass(frozen=True)
class ColmapModel:
    cameras: dict[int, ColmapCamera]
    images: list[ColmapImage]   # sorted by name


def _data_lines(path: Path):
    if not path.is_file():
        raise ColmapError(f"{path}: file not found; a COLMAP text model needs cameras.txt, images.txt, points3D.txt")
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if line.strip() and not line.lstrip().startswith("#"):
            yield number, line.split()


def read_colmap_text(model_dir: str | Path) -> ColmapModel:
    """Read a COLMAP text model folder; return its cameras and images (poses as OpenCV c2w), images sorted by name."""
    model_dir = Path(model_dir)
    cameras: dict[int, ColmapCamera] = {}
    for number, parts in _data_lines(model_dir / "cameras.txt"):
        try:
            cam_id, model, width, height = int(parts[0]), parts[1], int(parts[2]), int(parts[3])
            params = tuple(float(x) for x in parts[4:])
        except (ValueError, IndexError):
            raise ColmapError(f"{model_dir / 'cameras.txt'}:{number}: expected 'ID MODEL WIDTH HEIGHT PARAMS...'") from None
        if model not in CAMERA_MODEL_PARAMS:
            raise ColmapError(f"{model_dir / 'cameras.txt'}:{number}: unknown camera model {model!r}")
        if len(params) != CAMERA_MODEL_PARAMS[model]:
            raise ColmapError(
                f"{model_dir / 'cameras.txt'}:{number}: {model} takes {CAMERA_MODEL_PARAMS[model]} params, got {len(params)}"
            )
        cameras[cam_id] = ColmapCamera(cam_id, model, width, height, params)
    images: list[ColmapImage] = []
    # images.txt alternates a pose line and a 2-D points line; the points line may be empty, so parse by content.
    lines = (model_dir / "images.txt")
    if not lines.is_file():
        raise ColmapError(f"{lines}: file not found")
    raw = [ln for ln in lines.read_text().splitlines() if not ln.lstrip().startswith("#")]
    i = 0
    while i < len(raw):
        parts = raw[i].split()
        if not parts:
            i += 1
            continue
        try:
            image_id = int(parts[0])
            q = np.array([float(x) for x in parts[1:5]])
            t = np.array([float(x) for x in parts[5:8]])
            camera_id = int(parts[8])
            name = " ".join(parts[9:])
        except (ValueError, IndexError):
            raise ColmapError(f"{lines}: malformed image line {raw[i]!r}") from None
        if camera_id not in cameras:
            raise ColmapError(f"{lines}: image {name!r} names camera {camera_id}, which cameras.txt lacks")
        images.append(ColmapImage(image_id, colmap_to_c2w(q, t), camera_id, name))
        i += 2
    return ColmapModel(cameras, sorted(images, key=lambda im: im.name))


def _reader(path: Path):
    if not path.is_file():
        raise ColmapError(f"{path}: file not found; a COLMAP binary model needs cameras.bin and images.bin")
    data = path.read_bytes()
    offset = 0

    def take(fmt: str):
        nonlocal offset
        size = struct.calcsize(fmt)
        if offset + size > len(data):
            raise ColmapError(f"{path}: ends early at byte {offset} (truncated or not a COLMAP binary model)")
        values = struct.unpack_from(fmt, data, offset)
        offset += size
        return values

    def take_name() -> str:
        nonlocal offset
        end = data.find(b"\0", offset)
        if end < 0:
            raise ColmapError(f"{path}: an image name is not terminated (truncated file)")
        name = data[offset:end].decode("utf-8")
        offset = end + 1
        return name

    return take, take_name


def read_colmap_binary(model_dir: str | Path) -> ColmapModel:
    """Read a COLMAP binary model folder (cameras.bin, images.bin); same result as `read_colmap_text`."""
    model_dir = Path(model_dir)
    take, _ = _reader(model_dir / "cameras.bin")
    cameras: dict[int, ColmapCamera] = {}
    for _ in range(take("<Q")[0]):
        cam_id, model_id, width, height = take("<iiQQ")
        if not 0 <= model_id < len(CAMERA_MODEL_IDS):
            raise ColmapError(f"{model_dir / 'cameras.bin'}: camera {cam_id} has unknown model id {model_id}")
        model = CAMERA_MODEL_IDS[model_id]
        params = take(f"<{CAMERA_MODEL_PARAMS[model]}d")
        cameras[cam_id] = ColmapCamera(cam_id, model, int(width), int(height), tuple(params))
    take, take_name = _reader(model_dir / "images.bin")
    images: list[ColmapImage] = []
    for _ in range(take("<Q")[0]):
        image_id, *pose, camera_id = take("<i7di")
        name = take_name()
        take(f"<{3 * take('<Q')[0]}d")      # 2-D points: x, y as doubles and the point id as int64 (same size)
        if camera_id not in cameras:
            raise ColmapError(f"{model_dir / 'images.bin'}: image {name!r} names camera {camera_id}, which "
                              "cameras.bin lacks")
        images.append(ColmapImage(image_id, colmap_to_c2w(np.array(pose[:4]), np.array(pose[4:])), camera_id, name))
    return ColmapModel(cameras, sorted(images, key=lambda im: im.name))


def read_colmap(model_dir: str | Path) -> ColmapModel:
    """Read the COLMAP model in `model_dir`, text (cameras.txt) or binary (cameras.bin)."""
    model_dir = Path(model_dir)
    if (model_dir / "cameras.txt").is_file():
        return read_colmap_text(model_dir)
    if (model_dir / "cameras.bin").is_file():
        return read_colmap_binary(model_dir)
    raise ColmapError(f"{model_dir}: no COLMAP model (cameras.txt or cameras.bin); pass the sparse/0 folder")


def read_colmap_points(model_dir: str | Path) -> np.ndarray | None:
    """Return the model's 3-D points [M, 3] (points3D.txt or points3D.bin), or None when it has no points file or no
    points."""
    model_dir = Path(model_dir)
    text, binary = model_dir / "points3D.txt", model_dir / "points3D.bin"
    points = []
    if text.is_file():
        for number, parts in _data_lines(text):
            try:
                points.append([float(x) for x in parts[1:4]])
            except (ValueError, IndexError):
                raise ColmapError(f"{text}:{number}: expected 'POINT3D_ID X Y Z R G B ERROR TRACK...'") from None
    elif binary.is_file():
        take, _ = _reader(binary)
        for _ in range(take("<Q")[0]):
            _, x, y, z, *_rgb, _error, track = take("<Q3d3BdQ")
            take(f"<{2 * track}i")
            points.append([x, y, z])
    return np.asarray(points, dtype=np.float64).reshape(-1, 3) if points else None


@dataclass
class ColmapPoints:
    """3-D points and their tracks for `write_colmap_text`.

    xyz: [M, 3] world points; rgb: [M, 3] uint8; error: [M] mean reprojection error (pixels).
    Observations, K of them: image [K] (0-based index into the model's images), point [K] (0-based index into xyz),
    xy [K, 2] pixel position (COLMAP's convention: the top-left pixel's centre is (0.5, 0.5)).
    """

    xyz: np.ndarray
    rgb: np.ndarray
    error: np.ndarray
    image: np.ndarray
    point: np.ndarray
    xy: np.ndarray


def write_colmap_text(model_dir: str | Path, names: list[str], c2w: np.ndarray, K: np.ndarray, width: int, height: int,
                      points: ColmapPoints | None = None):
    """Write a PINHOLE COLMAP text model (one camera per image) for poses c2w [N, 4, 4] and K [N or 1, 3, 3], with
    `points` and their tracks (each image's POINTS2D line lists its observations) or no points."""
    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    K = np.broadcast_to(np.asarray(K, dtype=np.float64), (len(names), 3, 3))
    cam_lines = ["# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    img_lines = ["# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "# POINTS2D[] as (X, Y, POINT3D_ID)"]
    qvec, tvec = c2w_to_colmap(np.asarray(c2w))
    if points is not None:
        order = np.lexsort((points.point, points.image))          # by image, then point
        image, point, xy = points.image[order], points.point[order], points.xy[order]
        starts = np.searchsorted(image, np.arange(len(names) + 1))
        index_in_image = np.arange(len(image)) - starts[image]
    for i, name in enumerate(names, start=1):
        k = K[i - 1]
        cam_lines.append(f"{i} PINHOLE {width} {height} {k[0, 0]:.10f} {k[1, 1]:.10f} {k[0, 2]:.10f} {k[1, 2]:.10f}")
        q, t = qvec[i - 1], tvec[i - 1]
        img_lines.append(f"{i} " + " ".join(f"{x:.12f}" for x in (*q, *t)) + f" {i} {name}")
        if points is None:
            img_lines.append("")
            continue
        lo, hi = starts[i - 1], starts[i]
        img_lines.append(" ".join(f"{x:.3f} {y:.3f} {p + 1}" for (x, y), p in zip(xy[lo:hi], point[lo:hi])))
    (model_dir / "cameras.txt").write_text("\n".join(cam_lines) + "\n")
    (model_dir / "images.txt").write_text("\n".join(img_lines) + "\n")
    point_lines = ["# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
    if points is not None:
        by_point = np.lexsort((image, point))
        track_starts = np.searchsorted(point[by_point], np.arange(len(points.xyz) + 1))
        for p, (xyz, rgb, err) in enumerate(zip(points.xyz, points.rgb, points.error)):
            track = by_point[track_starts[p]:track_starts[p + 1]]
            fields = [f"{p + 1} {xyz[0]:.8f} {xyz[1]:.8f} {xyz[2]:.8f} {rgb[0]} {rgb[1]} {rgb[2]} {err:.6f}"]
            point_lines.append(" ".join(fields + [f"{image[o] + 1} {index_in_image[o]}" for o in track]))
    (model_dir / "points3D.txt").write_text("\n".join(point_lines) + "\n")
