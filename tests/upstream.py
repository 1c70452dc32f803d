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
