"""LLFF scenes: poses_bounds.npy ([N, 17]: a 3x5 [down, right, back, t, hwf] matrix per row, then near and far) and
images/ (or images_N/, downsampled N times) in sorted name order."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lift_core.cameras import intrinsics, llff_to_c2w

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG"}


@dataclass
class LLFFScene:
    """images [N, H, W, 3] uint8, c2w [N, 4, 4] OpenCV, K [3, 3] for the images' size, bounds [N, 2] (near, far)."""

    images: np.ndarray
    c2w: np.ndarray
    K: np.ndarray
    bounds: np.ndarray
    names: list[str]


def read_llff(root: str | Path, factor: int = 1) -> LLFFScene:
    """Read an LLFF scene folder; `factor` > 1 reads images_<factor>/ and scales the intrinsics to it."""
    root = Path(root)
    pb_path = root / "poses_bounds.npy"
    if not pb_path.is_file():
        raise FileNotFoundError(f"{pb_path}: missing; an LLFF scene needs poses_bounds.npy beside images/")
    pb = np.load(pb_path)
    if pb.ndim != 2 or pb.shape[1] != 17:
        raise ValueError(f"{pb_path}: expected an [N, 17] array, got {pb.shape}")
    folder = root / ("images" if factor == 1 else f"images_{factor}")
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: missing image folder")
    names = sorted(p.name for p in folder.iterdir() if p.suffix in IMAGE_SUFFIXES)
    if len(names) != len(pb):
        raise ValueError(f"{folder}: {len(names)} images but {pb_path.name} has {len(pb)} poses; they must match")
    images = []
    for name in names:
        image = cv2.imread(str(folder / name), cv2.IMREAD_COLOR)
        if image is None:
            raise FileNotFoundError(f"{folder / name}: not a readable image")
        images.append(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
    c2w, hwf = llff_to_c2w(pb[:, :15].reshape(-1, 3, 5))
    H_full, W_full, f_full = hwf[0]
    H, W = images[0].shape[:2]
    s = W / W_full
    if abs(H / H_full - s) > 1e-3:
        raise ValueError(f"{folder}: images are {W}x{H} but poses_bounds says {W_full:.0f}x{H_full:.0f}; aspect differs")
    # LLFF's hwf focal is for the full-resolution images, principal point at the centre.
    K = intrinsics(f_full * s, f_full * s, W / 2, H / 2)
    return LLFFScene(np.stack(images), c2w, K, pb[:, 15:17], names)
