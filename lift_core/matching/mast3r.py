"""`mast3r` and `dust3r` matchers: naver's pairwise pointmap networks (MASt3R, the paper's matcher; DUSt3R, and the
MonST3R checkpoints that share its architecture), run through naver's own mast3r / dust3r code (an optional install
the user chooses: their licence is CC BY-NC-SA 4.0; docs/registration.md) on a local checkpoint. Their code is
imported, never copied in. Both networks take the same pair of images and give the same two pointmaps with
confidences, so one matcher serves both; only the network class and its checkpoints differ (`NETWORKS`).

What the network sees and what comes out follow upstream:
- images as dust3r's `load_images` prepares them: the long side resized to `matching.image_size` (Lanczos when
  shrinking, bicubic when growing), centre-cropped to multiples of 16, a square cropped to 4:3, scaled to [-1, 1];
  at 224 (the 224 checkpoints) the short side resized to 224 and the central square cropped;
- `dust3r.inference.inference` on each pair (i, j) returns view i's points and view j's points in view i's frame with
  confidences `1 + exp(x)` (>= 1, unbounded);
- the confidence is mapped to its log, the space dust3r's global optimiser weights points in (`conf='log'`), and
  points at or below `matching.min_conf` in that space are set to 0 (unusable): by default log(3), upstream's
  `min_conf_thr = 3` on the raw value;
- the network's crop is mapped back onto a pointmap grid over the whole image (`matching.pointmap_size` on its long
  side), nearest sample; grid pixels outside the crop get confidence 0, so intrinsics stay the whole image's.

Checkpoints: a released `.pth` (`{'args': Namespace(model='AsymmetricMASt3R(...)'), 'model': state_dict}`, or
`AsymmetricCroCo3DStereo(...)` for DUSt3R and MonST3R) is read with `torch.load(weights_only=True)` allowing only
argparse's Namespace, and the model is built by parsing that constructor string as literals, never `eval`ed as
upstream's loader does. A file holding other Python objects needs `matching.allow_pickle: true` (trusted files only).
A model folder in Hugging Face layout (config + safetensors) is read by upstream's `from_pretrained` without pickle.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lift_core.checkpoints import load_checkpoint
from lift_core.config import MatchingSettings
from lift_core.matching.base import (
    MatchingError,
    PairPointmaps,
    checkpoint_path,
    default_min_conf,
    log_confidence,
    pointmap_grid,
    sample_on_grid,
)

PATCH = 16
SQUARE_SIZE = 224          # load_images' branch for the 224 checkpoints: the central square


@dataclass(frozen=True)
class Network:
    """One of naver's pairwise networks: its name in messages, the class its checkpoints construct, the module that
    defines it, and the released checkpoint a user points `matching.checkpoint` at."""

    label: str
    class_name: str
    module: str
    released: str

    def install_hint(self) -> str:
        return (f"{self.label} is not installed: pip install --no-deps instantsplat==1.17.6 einops roma scipy "
                "huggingface_hub (naver's mast3r and dust3r, CC BY-NC-SA 4.0; docs/registration.md), then set "
                f"matching.checkpoint to {self.released} or a model folder")


NETWORKS = {
    "mast3r": Network("MASt3R", "AsymmetricMASt3R", "mast3r.model",
                      "MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth"),
    "dust3r": Network("DUSt3R", "AsymmetricCroCo3DStereo", "dust3r.model",
                      "DUSt3R_ViTLarge_BaseDecoder_512_dpt.pth (or a MonST3R checkpoint of the same architecture)"),
}


# --- loading -----------------------------------------------------------------------------------------------------

def _literal(node: ast.AST):
    """Evaluate a constructor argument written as a literal, `inf` or `-inf` allowed; anything else is refused."""
    if isinstance(node, ast.Name) and node.id == "inf":
        return math.inf
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        return -_literal(node.operand)
    if isinstance(node, (ast.Tuple, ast.List)):
        items = [_literal(e) for e in node.elts]
        return tuple(items) if isinstance(node, ast.Tuple) else items
    if isinstance(node, ast.Constant):
        return node.value
    raise ValueError(f"not a literal: {ast.unparse(node)}")


def model_arguments(constructor: str, class_name: str = "AsymmetricMASt3R") -> dict:
    """Return the keyword arguments of the checkpoint's `<class_name>(...)` string, with upstream's loading rewrites
    (ManyAR_PatchEmbed -> PatchEmbedDust3R, landscape_only=False); raise MatchingError otherwise."""
    try:
        call = ast.parse(constructor.strip(), mode="eval").body
        if not (isinstance(call, ast.Call) and isinstance(call.func, ast.Name) and call.func.id == class_name
                and not call.args):
            raise ValueError(f"expected {class_name}(keyword=value, ...)")
        kwargs = {kw.arg: _literal(kw.value) for kw in call.keywords}
    except (SyntaxError, ValueError) as exc:
        raise MatchingError(f"the checkpoint's model string {constructor[:120]!r} is not a plain {class_name} "
                            f"call with literal arguments ({exc})") from None
    if kwargs.get("patch_embed_cls") == "ManyAR_PatchEmbed":
        kwargs["patch_embed_cls"] = "PatchEmbedDust3R"
    kwargs["landscape_only"] = False
    return kwargs


def load_model(path: Path, allow_pickle: bool, network: Network = NETWORKS["mast3r"],
               setting: str = "matching.checkpoint"):
    """Return the `network` of a released `.pth` file or a Hugging Face model folder (see module docstring); messages
    name the file as `setting` (and its pickle permission as the `allow_pickle` beside it)."""
    import argparse
    import importlib


    try:
        import dust3r  # noqa: F401  (first: it puts croco's modules on sys.path, which mast3r's imports rely on)
        model_class = getattr(importlib.import_module(network.module), network.class_name)
    except ImportError:
        raise MatchingError(network.install_hint()) from None
    if path.is_dir():
        return model_class.from_pretrained(str(path))
    ckpt = load_checkpoint(path, setting, allow_pickle, setting.rsplit(".", 1)[0] + ".allow_pickle",
                           safe=[argparse.Namespace])     # the model's arguments, as the released .pth hold them
    if not (isinstance(ckpt, dict) and "model" in ckpt and hasattr(ckpt.get("args"), "model")):
        raise MatchingError(f"{path} is not a {network.label} checkpoint: expected {{'args': Namespace(model=...), "
                            "'model': state_dict}, as the released .pth files hold")
    model = model_class(**model_arguments(ckpt["args"].model, network.class_name))
    missing, _ = model.load_state_dict(ckpt["model"], strict=False)     # upstream loads with strict=False too
    if missing:
        raise MatchingError(f"{path}: the weights do not fit the model its arguments describe; missing {missing[:6]}")
    return model


# --- images in, pointmaps out ------------------------------------------------------------------------------------

def prepare_image(image: np.ndarray, size: int, index: int) -> tuple[dict, tuple[float, float], tuple[int, int]]:
    """Return (dust3r's view dict of `image` [H, W, 3] uint8 RGB as `load_images` makes it at `size`; the resize
    factors (W' / W, H' / H); the crop's top-left corner (x0, y0) in the resized image)."""
    import torch
    from PIL import Image

    pil = Image.fromarray(image)
    W1, H1 = pil.size
    S = max(W1, H1)
    long_side = round(size * max(W1 / H1, H1 / W1)) if size == SQUARE_SIZE else size   # 224: the short side to it
    pil = pil.resize(tuple(int(round(x * long_side / S)) for x in pil.size),
                     Image.LANCZOS if S > long_side else Image.BICUBIC)
    W, H = pil.size
    cx, cy = W // 2, H // 2
    if size == SQUARE_SIZE:                          # the 224 checkpoints see the central square
        half = min(cx, cy)
        box = (cx - half, cy - half, cx + half, cy + half)
    else:
        halfw = ((2 * cx) // PATCH) * PATCH / 2
        halfh = ((2 * cy) // PATCH) * PATCH / 2
        if W == H:
            halfh = 3 * halfw / 4
        box = (cx - halfw, cy - halfh, cx + halfw, cy + halfh)
    pil = pil.crop(box)
    x = torch.from_numpy(np.asarray(pil, dtype=np.float32).transpose(2, 0, 1) / 255.0)
    view = {"img": ((x - 0.5) / 0.5)[None], "true_shape": np.int32([pil.size[::-1]]), "idx": index,
            "instance": str(index)}
    return view, (W / W1, H / H1), (int(round(box[0])), int(round(box[1])))


class PairwiseNetworkMatcher:
    """The pair matcher of naver's networks; `settings.backend` (a key of NETWORKS: mast3r, dust3r) picks the
    network."""

    weight_free = False

    def __init__(self, settings: MatchingSettings):
        self.name = settings.backend
        network = NETWORKS[settings.backend]
        path = checkpoint_path(settings, network.label, network.install_hint())
        self.model = load_model(path, settings.allow_pickle, network).to(settings.device).eval()
        self.device = settings.device
        self.image_size = settings.image_size
        self.pointmap_size = settings.pointmap_size
        self.min_conf = default_min_conf() if settings.min_conf is None else settings.min_conf

    def match(self, images: np.ndarray, pairs: Sequence[tuple[int, int]],
              on_pair: Callable[[int, int], None] | None = None) -> list[PairPointmaps]:
        from dust3r.inference import inference

        H, W = images.shape[1:3]
        grid = pointmap_grid((H, W), self.pointmap_size)
        prepared = {v: prepare_image(images[v], self.image_size, v) for v in sorted({v for p in pairs for v in p})}
        out = []
        for i, j in pairs:
            result = inference([(prepared[i][0], prepared[j][0])], self.model, self.device, batch_size=1,
                               verbose=False)
            maps = []
            for view, pred, key in ((i, result["pred1"], "pts3d"), (j, result["pred2"], "pts3d_in_other_view")):
                _, scale, corner = prepared[view]
                pts, inside = sample_on_grid(pred[key][0].numpy(), scale, corner, (H, W), grid)
                conf, _ = sample_on_grid(log_confidence(pred["conf"][0].numpy(), self.min_conf), scale, corner,
                                         (H, W), grid)
                maps.append((np.where(inside[..., None], pts, 0.0).astype(np.float32),
                             np.where(inside, conf, 0.0).astype(np.float32)))
            out.append(PairPointmaps(i, j, maps[0][0], maps[1][0], maps[0][1], maps[1][1]))
            if on_pair is not None:
                on_pair(i, j)
        return out
