"""Dataset readers for the evaluation: every kind gives a `DatasetScene` with its cameras in the internal convention
(OpenCV c2w, K in pixels of the images as read, pixel centres at +0.5) and images read on demand, undistorted.

Kinds and what a scene folder holds:

- `llff`:  poses_bounds.npy ([N, 17]: [down, right, back, t, hwf] per row, then near / far; H W f at full resolution)
           and images/ (or images_N/, N times smaller); rows in sorted image-name order. sparse/0 (if present) gives
           points.
- `dl3dv`: nerfstudio transforms.json (OPENCV or PINHOLE camera, per-frame intrinsics allowed), whose poses are in the
           world nerfstudio rotated by `applied_transform`; that rotation is undone, so the poses are COLMAP's and
           agree with the sparse points of colmap/sparse/0 or sparse/0 (if present). images_N/ beside images/.
- `tnt`, `colmap`: images/ (or images_N/) and a COLMAP model in sparse/0 or sparse/ (text or binary, any camera
           model; distortion removed on reading). Tanks and Temples scenes come in this form.
- `synthetic`: a folder written by `lift3d synth` (images/, sparse/0, depth/*.npy): a COLMAP scene with true depth.

A root that is itself a scene is one scene; otherwise its sub-folders are the scenes. When a smaller images_N/ folder
is still at least `min_width` pixels wide, it is read instead of the full images (same cameras, scaled).
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lift_core.cameras import intrinsics, llff_to_c2w, nerfstudio_to_c2w, scale_intrinsics
from lift_core.config import RenderSettings, SceneSettings, TrajectorySettings
from lift_core.evaluation.colmap import ColmapError, read_colmap, read_colmap_points, write_colmap_text
from lift_core.images import write_png
from lift_core.synthetic import default_intrinsics, make_scene, render
from lift_core.trajectory import plan_trajectory

DATASET_KINDS = ("llff", "dl3dv", "tnt", "colmap", "synthetic")
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg"}


class DatasetError(ValueError):
    """A dataset root, scene or file is missing or malformed; the message names it and the fix."""


@dataclass(frozen=True)
class Distortion:
    """A camera's lens distortion in OpenCV terms: `model` "pinhole" (none), "opencv" (k1 k2 p1 p2 [k3 k4 k5 k6])
    or "fisheye" (k1 k2 k3 k4)."""

    model: str = "pinhole"
    coeffs: tuple[float, ...] = ()


@dataclass
class DatasetScene:
    """One scene: image files, c2w [N, 4, 4], K [N, 3, 3] and sizes [N, 2] (width, height) of the files as read,
    per-view distortion, and what fixes scale where the dataset has it: near/far bounds [N, 2], sparse points
    [M, 3] (world), depth files (z-depth .npy, synthetic scenes)."""

    kind: str
    name: str
    root: Path
    image_paths: list[Path]
    c2w: np.ndarray
    K: np.ndarray
    sizes: np.ndarray
    distortion: list[Distortion]
    camera_files: list[Path]
    bounds: np.ndarray | None = None
    points: np.ndarray | None = None
    depth_paths: list[Path] | None = None

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.image_paths]

    def __len__(self) -> int:
        return len(self.image_paths)

    def image(self, i: int) -> np.ndarray:
        """View i as [H, W, 3] uint8 RGB, undistorted (same K)."""
        path = self.image_paths[i]
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise DatasetError(f"{path}: not a readable image (listed by scene {self.name!r})")
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        W, H = (int(x) for x in self.sizes[i])
        if image.shape[:2] != (H, W):
            raise DatasetError(f"{path}: is {image.shape[1]}x{image.shape[0]} but its camera says {W}x{H}")
        return undistort(image, self.K[i], self.distortion[i])

    def depth(self, i: int) -> np.ndarray | None:
        """True z-depth [H, W] of view i (0 = unknown), or None when the dataset has none."""
        if self.depth_paths is None:
            return None
        return np.load(self.depth_paths[i]).astype(np.float32)

    def digest(self) -> str:
        """A digest of the bytes of the camera files, the images and the depth maps (with their names): equal
        scenes, equal digests; an image replaced by another of the same size changes it."""
        h = hashlib.sha256(f"{self.kind}:{self.name}".encode())
        for path in [*self.camera_files, *self.image_paths, *(self.depth_paths or [])]:
            h.update(f"{path.parent.name}/{path.name}:".encode())
            h.update(hashlib.sha256(path.read_bytes()).digest())
        return h.hexdigest()[:20]


def undistort(image: np.ndarray, K: np.ndarray, distortion: Distortion) -> np.ndarray:
    """Return `image` resampled to the pinhole camera K (K in the +0.5 pixel-centre convention)."""
    if distortion.model == "pinhole" or not any(distortion.coeffs):
        return image
    K_cv = np.asarray(K, np.float64).copy()
    K_cv[:2, 2] -= 0.5                      # OpenCV puts pixel centres at integers
    d = np.asarray(distortion.coeffs, np.float64)
    if distortion.model == "fisheye":
        return cv2.fisheye.undistortImage(image, K_cv, d, Knew=K_cv)
    return cv2.undistort(image, K_cv, d)


# --- scene names and roots -----------------------------------------------------------------------------------------

_SCENE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


def check_scene_name(name: str) -> str:
    """Return `name` if it is a plain folder name; raise DatasetError for path separators, `..` or odd characters."""
    if not _SCENE_NAME.match(name) or ".." in name:
        raise DatasetError(f"scene name {name!r}: must be a plain folder name (letters, digits, _ . -), without path "
                           "separators or '..'")
    return name


def _is_scene(kind: str, folder: Path) -> bool:
    if kind == "llff":
        return (folder / "poses_bounds.npy").is_file()
    if kind == "dl3dv":
        return (folder / "transforms.json").is_file()
    return (folder / "sparse").is_dir() and any(folder.glob("images*"))


def scene_folders(kind: str, root: str | Path, names: list[str] | None = None) -> list[Path]:
    """Return the scene folders of a dataset root: the root itself when it is a scene, else the named sub-folders
    (each checked), else every sub-folder that holds a scene of this kind, sorted."""
    if kind not in DATASET_KINDS:
        raise DatasetError(f"unknown dataset kind {kind!r}; allowed: {', '.join(DATASET_KINDS)}")
    root = Path(root).expanduser()
    if not root.is_dir():
        raise DatasetError(f"dataset root {root}: no such folder; pass the folder that holds the {kind} scenes")
    if _is_scene(kind, root):
        if names and names != [root.name]:
            raise DatasetError(f"{root} is itself a scene ({root.name}); drop --scenes or pass its parent folder")
        return [root]
    if names:
        folders = [root / check_scene_name(n) for n in names]
        for folder in folders:
            if not folder.is_dir():
                raise DatasetError(f"scene {folder.name!r}: no folder {folder}; the scenes here are: "
                                   f"{', '.join(f.name for f in scene_folders(kind, root)) or 'none'}")
        return folders
    folders = sorted(f for f in root.iterdir() if f.is_dir() and _is_scene(kind, f))
    if not folders:
        raise DatasetError(f"dataset root {root}: holds no {kind} scene (see docs/evaluation.md for the layout)")
    return folders


def not_scenes(kind: str, root: str | Path) -> list[str]:
    """The sub-folders of a dataset root that hold no scene of this kind (what `scene_folders` leaves out when no
    scene is named), sorted; [] for a root that is itself a scene."""
    root = Path(root).expanduser()
    if _is_scene(kind, root):
        return []
    return sorted(f.name for f in root.iterdir()
                  if f.is_dir() and not f.name.startswith(".") and not _is_scene(kind, f))


def read_scene(kind: str, folder: str | Path, min_width: int | None = None) -> DatasetScene:
    """Read one scene folder of dataset `kind`; with `min_width`, the smallest images_N/ at least that wide is read
    instead of images/ (None: always the full resolution)."""
    folder = Path(folder)
    readers = {"llff": read_llff_scene, "dl3dv": read_dl3dv_scene, "tnt": read_colmap_scene,
               "colmap": read_colmap_scene, "synthetic": read_synthetic_scene}
    if kind not in readers:
        raise DatasetError(f"unknown dataset kind {kind!r}; allowed: {', '.join(DATASET_KINDS)}")
    scene = readers[kind](folder, min_width)
    scene.kind = kind
    missing = [p for p in scene.image_paths if not p.is_file()]
    if missing:
        raise DatasetError(f"scene {scene.name!r}: {len(missing)} listed image(s) missing, first {missing[0]}; "
                           "restore the files or remove them from the scene's camera file")
    return scene


def _listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def _image_folder(folder: Path, base: str, names: list[str], min_width: int | None, full_width: float,
                  by_order: bool = False) -> tuple[list[Path], float]:
    """Return (the image files to read, their scale against the full resolution): those of the smallest `<base>_N`
    folder that is still `min_width` wide, else of `<base>`. Files match by name, or with `by_order` (LLFF, whose
    images_N files may be renamed) by sorted position."""
    best, best_scale = [folder / base / n for n in names], 1.0
    if min_width is None:
        return best, best_scale
    for candidate in folder.glob(f"{base}_*"):
        if not candidate.name[len(base) + 1:].isdigit() or not candidate.is_dir():
            continue
        files = [candidate / n for n in (_listing(candidate) if by_order else names)]
        if len(files) != len(names) or not files[0].is_file():
            continue
        image = cv2.imread(str(files[0]), cv2.IMREAD_UNCHANGED)
        if image is None:
            continue
        scale = image.shape[1] / full_width
        if image.shape[1] >= min_width and scale < best_scale:
            best, best_scale = files, scale
    return best, best_scale


# --- readers -------------------------------------------------------------------------------------------------------

def read_llff_scene(folder: Path, min_width: int | None = None) -> DatasetScene:
    pb_path = folder / "poses_bounds.npy"
    if not pb_path.is_file():
        raise DatasetError(f"{pb_path}: missing; an LLFF scene needs poses_bounds.npy beside images/")
    pb = np.load(pb_path)
    if pb.ndim != 2 or pb.shape[1] != 17:
        raise DatasetError(f"{pb_path}: expected an [N, 17] array, got {pb.shape}")
    full = folder / "images"
    if not full.is_dir():
        raise DatasetError(f"{full}: missing image folder")
    names = _listing(full)
    if len(names) != len(pb):
        raise DatasetError(f"{full}: {len(names)} images but {pb_path.name} has {len(pb)} poses; they must match")
    c2w, hwf = llff_to_c2w(pb[:, :15].reshape(-1, 3, 5))
    H_full, W_full, f_full = hwf[0]
    paths, _ = _image_folder(folder, "images", names, min_width, W_full, by_order=True)
    first = cv2.imread(str(paths[0]), cv2.IMREAD_UNCHANGED)      # images/ itself may be smaller than hwf says
    if first is None:
        raise DatasetError(f"{paths[0]}: not a readable image")
    size = (first.shape[1], first.shape[0])
    if abs(size[1] / H_full - size[0] / W_full) > 1e-2:
        raise DatasetError(f"{paths[0]}: is {size[0]}x{size[1]} but poses_bounds.npy says {W_full:.0f}x{H_full:.0f}; "
                           "the aspect differs")
    # LLFF's hwf focal is for the full-resolution images, principal point at the centre.
    K = scale_intrinsics(intrinsics(f_full, f_full, W_full / 2, H_full / 2), (W_full, H_full), size)
    n = len(names)
    return DatasetScene("llff", folder.name, folder, paths, c2w, np.tile(K, (n, 1, 1)),
                        np.tile(size, (n, 1)), [Distortion()] * n, [pb_path], bounds=pb[:, 15:17],
                        points=_sparse_points(folder))


def _sparse_points(folder: Path) -> np.ndarray | None:
    for model in (folder / "sparse" / "0", folder / "sparse", folder / "colmap" / "sparse" / "0"):
        if model.is_dir():
            return read_colmap_points(model)
    return None


def _colmap_distortion(model: str, p: tuple[float, ...]) -> Distortion:
    if model in ("SIMPLE_PINHOLE", "PINHOLE"):
        return Distortion()
    if model == "SIMPLE_RADIAL":
        return Distortion("opencv", (p[3], 0.0, 0.0, 0.0))
    if model == "RADIAL":
        return Distortion("opencv", (p[3], p[4], 0.0, 0.0))
    if model in ("OPENCV", "FULL_OPENCV"):
        return Distortion("opencv", tuple(p[4:]))
    if model == "OPENCV_FISHEYE":
        return Distortion("fisheye", tuple(p[4:]))
    raise DatasetError(f"COLMAP camera model {model} is not supported here; undistort the scene first "
                       "(colmap image_undistorter) and evaluate the undistorted folder")


def read_colmap_scene(folder: Path, min_width: int | None = None) -> DatasetScene:
    model_dir = folder / "sparse" / "0" if (folder / "sparse" / "0").is_dir() else folder / "sparse"
    try:
        model = read_colmap(model_dir)
    except ColmapError as exc:
        raise DatasetError(str(exc)) from None
    if not model.images:
        raise DatasetError(f"{model_dir}: the model has no images")
    names = [im.name for im in model.images]
    first = model.cameras[model.images[0].camera_id]
    paths, s = _image_folder(folder, "images", names, min_width, first.width)
    c2w, K, sizes, distortion = [], [], [], []
    for im in model.images:
        cam = model.cameras[im.camera_id]
        size = (round(cam.width * s), round(cam.height * s))
        c2w.append(im.c2w)
        K.append(scale_intrinsics(cam.K(), (cam.width, cam.height), size))
        sizes.append(size)
        distortion.append(_colmap_distortion(cam.model, cam.params))
    files = sorted(p for p in model_dir.iterdir() if p.name.startswith(("cameras.", "images.")))
    return DatasetScene("colmap", folder.name, folder, paths, np.stack(c2w), np.stack(K),
                        np.array(sizes), distortion, files, points=read_colmap_points(model_dir))


def read_synthetic_scene(folder: Path, min_width: int | None = None) -> DatasetScene:
    scene = read_colmap_scene(folder, min_width)
    depth = [folder / "depth" / f"{Path(n).stem}.npy" for n in scene.names]
    missing = [p for p in depth if not p.is_file()]
    if missing:
        raise DatasetError(f"{missing[0]}: missing; a synthetic scene is a folder written by `lift3d synth` "
                           "(images/, depth/, sparse/0)")
    scene.depth_paths = depth
    return scene


def read_dl3dv_scene(folder: Path, min_width: int | None = None) -> DatasetScene:
    path = folder / "transforms.json"
    if not path.is_file():
        raise DatasetError(f"{path}: missing; a DL3DV scene is a nerfstudio folder with transforms.json")
    try:
        meta = json.loads(path.read_text())
        frames = sorted(meta["frames"], key=lambda f: f["file_path"])
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise DatasetError(f"{path}: not a nerfstudio transforms.json ({exc})") from None
    if not frames:
        raise DatasetError(f"{path}: lists no frames")
    applied = meta.get("applied_transform")
    model = meta.get("camera_model", "OPENCV")
    if model not in ("OPENCV", "PINHOLE", "OPENCV_FISHEYE"):
        raise DatasetError(f"{path}: camera_model {model} is not supported (OPENCV, PINHOLE, OPENCV_FISHEYE)")

    def value(frame, key, default=None):
        out = frame.get(key, meta.get(key, default))
        if out is None:
            raise DatasetError(f"{path}: frame {frame['file_path']!r} has no {key!r} (nor does the file)")
        return float(out)

    rel = [Path(f["file_path"]) for f in frames]
    base = rel[0].parts[0] if len(rel[0].parts) > 1 else "images"
    names = [r.name for r in rel]
    paths, s = _image_folder(folder, base, names, min_width, value(frames[0], "w"))
    c2w, K, sizes, distortion = [], [], [], []
    for frame in frames:
        w, h = value(frame, "w"), value(frame, "h")
        size = (round(w * s), round(h * s))
        K.append(scale_intrinsics(intrinsics(value(frame, "fl_x"), value(frame, "fl_y"), value(frame, "cx"),
                                             value(frame, "cy")), (w, h), size))
        sizes.append(size)
        c2w.append(nerfstudio_to_c2w(np.asarray(frame["transform_matrix"], np.float64), applied))
        if model == "OPENCV_FISHEYE":
            distortion.append(Distortion("fisheye", tuple(value(frame, k, 0.0) for k in ("k1", "k2", "k3", "k4"))))
        elif model == "OPENCV":
            distortion.append(Distortion("opencv", tuple(value(frame, k, 0.0) for k in ("k1", "k2", "p1", "p2"))))
        else:
            distortion.append(Distortion())
    return DatasetScene("dl3dv", folder.name, folder, paths, np.stack(c2w), np.stack(K),
                        np.array(sizes), distortion, [path], points=_sparse_points(folder))


def write_scene_folder(out: str | Path, scene_settings: SceneSettings, trajectory: TrajectorySettings,
                       settings: RenderSettings) -> dict:
    """Render scene `scene_settings` at every view of the trajectory's plan into `out` as a scene folder: images/NNNN.png,
    depth/NNNN.npy (z-depth float32, 0 = invalid), sparse/0 (COLMAP text cameras) and scene.json; return scene.json's
    contents. This is the `synthetic` dataset kind of the evaluation."""
    out = Path(out)
    scene = make_scene(scene_settings)
    plan = plan_trajectory(trajectory)
    K = default_intrinsics(settings)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(exist_ok=True)
    names = []
    for v in range(plan.num_views):
        view = render(scene, plan.c2w[v], K, settings)
        name = f"{v:04d}.png"
        write_png(out / "images" / name, view.rgb)
        np.save(out / "depth" / f"{v:04d}.npy", view.depth)
        names.append(name)
    write_colmap_text(out / "sparse" / "0", names, plan.c2w, K, settings.width, settings.height)
    meta = {"scene": scene_settings.seed, "views": plan.num_views, "size": [settings.width, settings.height],
            "plan": plan.summary(), "depth": "z-depth float32 .npy, 0 = invalid", "stamps": plan.stamps.tolist(),
            "clip_of_view": list(plan.clip_of_view)}
    (out / "scene.json").write_text(json.dumps(meta, indent=1))
    return meta


def scene_list(value: str | None, dataset: str) -> list[str] | None:
    """The scenes a benchmark names: `a,b,c`, a scene-list YAML file, or the name of one in configs/scenes/ (e.g.
    `llff`); None for every scene of the root. A list file holds `dataset:` and `scenes: [...]`."""
    import yaml

    from lift_core.config import CONFIG_DIR

    if not value:
        return None
    path = Path(value) if value.endswith((".yaml", ".yml")) else CONFIG_DIR / "scenes" / f"{value}.yaml"
    if not path.is_file():
        if value.endswith((".yaml", ".yml")):
            raise DatasetError(f"--scenes {value}: no such scene-list file")
        return [name.strip() for name in value.split(",") if name.strip()]
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict) or not isinstance(data.get("scenes"), list):
        raise DatasetError(f"{path}: a scene list needs `dataset:` and `scenes: [...]`")
    if data.get("dataset", dataset) != dataset:
        raise DatasetError(f"{path}: lists {data['dataset']} scenes, not {dataset}; pass --dataset {data['dataset']}")
    return [str(name) for name in data["scenes"]] or None          # an empty list: every scene in the root
