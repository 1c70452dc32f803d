"""`mast3r` matcher: the paper's pointmap model, used when the user has installed MASt3R (naver/mast3r, with its
dust3r) and has a local checkpoint. Their code is imported, never copied in.

Checkpoint: a model folder in Hugging Face layout (config + safetensors; loaded without pickle), or the released
`.pth` file. The `.pth` holds a pickled argparse namespace, so it is refused unless `matching.allow_pickle: true` says
the user trusts the file.

Not verified here: this machine has neither MASt3R nor its weights; the tests check the error paths only.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from lift_core.config import MatchingSettings
from lift_core.matching.base import MatchingError, PairPointmaps

INSTALL_HINT = ("MASt3R is not installed: `git clone --recursive https://github.com/naver/mast3r` and add it and its "
                "dust3r folder to PYTHONPATH (or pip install them), then set matching.checkpoint to "
                "MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth or a model folder")


class Mast3rMatcher:
    name = "mast3r"
    weight_free = False

    def __init__(self, settings: MatchingSettings):
        if not settings.checkpoint:
            raise MatchingError("matching.checkpoint is not set; " + INSTALL_HINT)
        path = Path(settings.checkpoint).expanduser()
        if not path.exists():
            raise MatchingError(f"MASt3R checkpoint {path} does not exist; put the checkpoint there or change "
                                "matching.checkpoint")
        try:
            import torch
            from dust3r.inference import inference
            from mast3r.model import AsymmetricMASt3R
        except ImportError:
            raise MatchingError(INSTALL_HINT) from None
        if path.is_file() and not settings.allow_pickle:
            try:
                torch.load(path, map_location="cpu", weights_only=True)
            except Exception:
                raise MatchingError(f"{path} needs pickle to load (it stores a Python namespace); if you trust the file "
                                    "set matching.allow_pickle: true, or convert it to a safetensors model folder") from None
        self._inference = inference
        self.model = AsymmetricMASt3R.from_pretrained(str(path)).to(settings.device).eval()
        self.device = settings.device
        self.image_size = settings.image_size
        self.pointmap_size = settings.pointmap_size

    def _prepare(self, image: np.ndarray, index: int) -> dict:
        import torch

        H, W = image.shape[:2]
        s = self.image_size / max(H, W)
        w, h = max(16, round(W * s / 16) * 16), max(16, round(H * s / 16) * 16)   # the ViT's 16-pixel patches
        x = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / 127.5 - 1.0
        return {"img": torch.from_numpy(x.transpose(2, 0, 1))[None], "true_shape": np.int32([[h, w]]),
                "idx": index, "instance": str(index)}

    def _resize(self, arr: np.ndarray, w: int, h: int) -> np.ndarray:
        return cv2.resize(arr.astype(np.float32), (w, h), interpolation=cv2.INTER_NEAREST)

    def match(self, images: np.ndarray, pairs: Sequence[tuple[int, int]]) -> list[PairPointmaps]:
        prepared = {v: self._prepare(images[v], v) for v in sorted({v for p in pairs for v in p})}
        H, W = images.shape[1:3]
        s = self.pointmap_size / max(H, W)
        w, h = round(W * s), round(H * s)
        out = []
        for i, j in pairs:
            result = self._inference([(prepared[i], prepared[j])], self.model, self.device, batch_size=1, verbose=False)
            p1, p2 = result["pred1"], result["pred2"]
            out.append(PairPointmaps(
                i, j,
                self._resize(p1["pts3d"][0].cpu().numpy(), w, h),
                self._resize(p2["pts3d_in_other_view"][0].cpu().numpy(), w, h),
                self._resize(p1["conf"][0].cpu().numpy(), w, h),
                self._resize(p2["conf"][0].cpu().numpy(), w, h),
            ))
        return out
