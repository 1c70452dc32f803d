"""Reading a user's input image: checks with messages that name the file, the problem and the fix, then the crop and
resize to the working resolution every stage sees.

Accepted: an 8-bit RGB (or BGR-stored) PNG, JPEG, WebP, TIFF or BMP that decodes completely, with sides between
`InputSettings.min_side` and `InputSettings.max_side`. Refused: anything else (not an image, truncated, alpha channel,
16-bit, grayscale, too small or too large), before any stage runs.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np


def content_digest(data: bytes) -> str:
    """SHA-256 hex digest of raw bytes (an input image file): the key of its group in the store."""
    return hashlib.sha256(data).hexdigest()


class ImageError(ValueError):
    """An input image cannot be used; the message names the file, what is wrong and how to fix it."""


_SAVE_AS_RGB = "save it as an 8-bit RGB PNG or JPEG"


def _is_truncated(data: bytes) -> bool:
    """True when a PNG lacks its IEND chunk or a JPEG its end-of-image marker (a partial download or copy)."""
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return b"IEND" not in data[-64:]
    if data.startswith(b"\xff\xd8"):
        return b"\xff\xd9" not in data[-64:]
    return False


def read_input_image(path: str | Path, min_side: int = 64, max_side: int = 8192) -> tuple[np.ndarray, str]:
    """Return (image [H, W, 3] uint8 RGB, SHA-256 hex digest of the file's bytes); raise ImageError if it is unusable."""
    p = Path(path).expanduser()
    if not p.is_file():
        raise ImageError(f"{p}: no such file; pass the path of a photo (PNG or JPEG)")
    data = p.read_bytes()
    if _is_truncated(data):
        raise ImageError(f"{p}: the file is truncated (it ends before the image data does); copy or download it again")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ImageError(f"{p}: not a readable image (or a corrupt one); pass a PNG or JPEG photo")
    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1):
        raise ImageError(f"{p}: a grayscale image; the models need colour: {_SAVE_AS_RGB}")
    if image.shape[2] == 4:
        raise ImageError(f"{p}: has an alpha channel (RGBA); flatten it onto a background and {_SAVE_AS_RGB}")
    if image.dtype != np.uint8:
        bits = 8 * image.dtype.itemsize
        raise ImageError(f"{p}: {bits}-bit per channel ({image.dtype}); convert it to 8 bits per channel and "
                         f"{_SAVE_AS_RGB}")
    H, W = image.shape[:2]
    if min(H, W) < min_side:
        raise ImageError(f"{p}: {W}x{H} is too small (shortest side < {min_side} pixels); use a larger photo")
    if max(H, W) > max_side:
        raise ImageError(f"{p}: {W}x{H} is too large (longest side > {max_side} pixels); downscale it first, or raise "
                         "input.max_side")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB), content_digest(data)


def fit_crop(W: int, H: int, width: int, height: int) -> tuple[int, int, int, int]:
    """Return the centre crop (x0, y0, w, h) of a W x H image that has the aspect of width x height."""
    target = width / height
    if W / H > target:
        w = int(round(H * target))
        return (W - w) // 2, 0, w, H
    h = int(round(W / target))
    return 0, (H - h) // 2, W, h


def fit_to_size(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """Return `image` centre-cropped to the aspect of width x height (`fit_crop`) and resized to it ([height, width,
    3] uint8)."""
    x0, y0, w, h = fit_crop(image.shape[1], image.shape[0], width, height)
    image = image[y0:y0 + h, x0:x0 + w]
    if (w, h) == (width, height):
        return image.copy()
    interpolation = cv2.INTER_AREA if w > width else cv2.INTER_CUBIC
    return cv2.resize(image, (width, height), interpolation=interpolation)


def write_png(path: str | Path, rgb: np.ndarray) -> None:
    """Write an RGB image [H, W, 3] uint8 as a PNG (the folder made as needed; `lift_core.store.replaced_whole` to
    replace one whole); raise OSError naming the file when OpenCV cannot write it (a full disk, a read-only folder),
    instead of leaving it missing or stale without a word."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: the image could not be written (is the disk full or the folder read-only?)")
