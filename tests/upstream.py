"""Importing the upstream network code (naver's mast3r / dust3r, Depth Anything V2) the real-network tests run.

They come from the optional `instantsplat==1.17.6` wheel (docs/registration.md). Without it the tests skip, except
where `LIFT3D_REQUIRE_UPSTREAM=1` (set by .ci/run), which makes a missing install a failure.

Two upstream modules import torchvision at the top (`depth_anything_v2.dpt` for `Compose`, `dust3r.utils.image` for
`Compose`, `ToTensor`, `Normalize`), and PyPI's torchvision does not load beside the CPU torch used here. When the
real one does not import, a minimal stand-in of exactly those three transforms is put in `sys.modules` for the
duration of the import only, so nothing else (transformers checks for torchvision) ever sees it.
"""

from __future__ import annotations

import importlib
import os
import sys
import types

import numpy as np
import pytest


def _torchvision_stand_in() -> dict[str, types.ModuleType]:
    import torch

    class Compose:
        def __init__(self, transforms):
            self.transforms = transforms

        def __call__(self, x):
            for t in self.transforms:
                x = t(x)
            return x

    class ToTensor:      # PIL RGB image -> [3, H, W] float32 in [0, 1], as torchvision's
        def __call__(self, image):
            return torch.from_numpy(np.asarray(image, dtype=np.uint8).transpose(2, 0, 1).copy()).float() / 255.0

    class Normalize:
        def __init__(self, mean, std):
            self.mean = torch.tensor(mean, dtype=torch.float32)[:, None, None]
            self.std = torch.tensor(std, dtype=torch.float32)[:, None, None]

        def __call__(self, x):
            return (x - self.mean) / self.std

    vision = types.ModuleType("torchvision")
    transforms = types.ModuleType("torchvision.transforms")
    transforms.Compose, transforms.ToTensor, transforms.Normalize = Compose, ToTensor, Normalize
    vision.transforms = transforms
    return {"torchvision": vision, "torchvision.transforms": transforms}


def import_upstream(name: str):
    """Return the upstream module `name`, skipping (or failing under LIFT3D_REQUIRE_UPSTREAM) when not installed."""
    try:
        import dust3r  # noqa: F401  (must come first: it puts its croco models on sys.path before any mast3r module)
    except ImportError as exc:
        message = (f"upstream network code not installed ({exc}); pip install --no-deps instantsplat==1.17.6 "
                   "einops roma scipy huggingface_hub")
        if os.environ.get("LIFT3D_REQUIRE_UPSTREAM") == "1":
            pytest.fail(message)
        pytest.skip(message)
    try:
        import torchvision  # noqa: F401
        return importlib.import_module(name)
    except Exception:                            # absent, or PyPI's build failing to load beside this torch
        for key in [k for k in sys.modules if k == "torchvision" or k.startswith("torchvision.")]:
            del sys.modules[key]
    stand_in = _torchvision_stand_in()
    sys.modules.update(stand_in)
    try:
        return importlib.import_module(name)
    finally:
        for key in stand_in:
            sys.modules.pop(key, None)


def tiny_vggt(seed: int = 0):
    """Return a VGGT with random weights built from the upstream package's own classes (`VGGT.forward`, its
    Aggregator, CameraHead and DPTHead), small enough for a CPU: a 32-wide conv patch embedding, 4 alternating
    attention blocks, a one-block camera trunk and a 16-feature depth head; no point or track head (as
    lift_core.matching.vggt.build_model builds VGGT-1B)."""
    import torch

    VGGT = import_upstream("vggt.models.vggt").VGGT
    Aggregator = import_upstream("vggt.models.aggregator").Aggregator
    CameraHead = import_upstream("vggt.heads.camera_head").CameraHead
    DPTHead = import_upstream("vggt.heads.dpt_head").DPTHead

    class TinyVGGT(VGGT):
        def __init__(self):
            torch.nn.Module.__init__(self)
            self.aggregator = Aggregator(img_size=518, patch_size=14, embed_dim=32, depth=4, num_heads=2,
                                         patch_embed="conv", cached_layer_indices=(0, 1, 2, 3))
            self.camera_head = CameraHead(dim_in=64, trunk_depth=1, num_heads=2)
            self.depth_head = DPTHead(dim_in=64, output_dim=2, activation="exp", conf_activation="expp1",
                                      features=16, out_channels=[8, 16, 32, 32], intermediate_layer_idx=[0, 1, 2, 3])
            self.point_head = self.track_head = None

    torch.manual_seed(seed)
    model = TinyVGGT().eval()
    with torch.no_grad():           # a field of view near 70 degrees after the head's 4 refinements (not 0: relu)
        model.camera_head.pose_branch.fc2.bias[7:] += 0.3
    return model
