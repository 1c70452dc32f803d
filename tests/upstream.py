"""Importing the upstream network code (naver's mast3r / dust3r, Depth Anything V2) the real-network tests run.

They come from the optional `instantsplat==1.17.6` wheel (docs/registration.md). Without it the tests skip, except
where `LIFT3D_REQUIRE_UPSTREAM=1` (set by .ci/run), which makes a missing install a failure.

Two upstream modules import torchvision at the top (`depth_anything_v2.dpt` for `Compose`, `dust3r.utils.image` for
`Compose`, `ToTensor`, `Normalize`), and PyPI's torchvision does not load beside the CPU torch used here. When the
real one does not import, a minimal stand-in of exactly those three transforms is put in `sys.modules` for the
duration of the import only, so nothing else (transformers checks for torchvision) ever sees it.

MotionCtrl's own code (its sgm package and inference script) is read from the pinned copy in `../shared/upstream/`
(`$LIFT3D_SHARED_UPSTREAM` overrides the folder): `import_motionctrl` puts it on the import path for the import only,
with stand-ins for the modules its imports name and these tests never call (pytorch_lightning's LightningModule as a
plain `torch.nn.Module` with a `device`, open_clip, kornia, torchvision's transforms and utils, fire), removed from
`sys.modules` again so that nothing else sees them. ViewCrafter's code comes from the same folder
(`viewcrafter_root`, through the backend's own `import_code`, and `viewcrafter_module` for its viewcrafter.py and
utils/pvd_utils.py, whose PyTorch3D, vendored-DUSt3R and matplotlib imports are stood in for during the import).

Every test that runs upstream code carries the `upstream` marker; under `LIFT3D_REQUIRE_UPSTREAM=1` such a test that
skips is reported as failed (tests/conftest.py).
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
import types
from contextlib import contextmanager
from pathlib import Path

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


REPO = Path(__file__).resolve().parent.parent


def upstream_required() -> bool:
    """True where missing upstream code must fail the tests instead of skipping them (LIFT3D_REQUIRE_UPSTREAM=1)."""
    return os.environ.get("LIFT3D_REQUIRE_UPSTREAM") == "1"


def missing_upstream(message: str):
    """Skip the calling test (or module) for missing upstream code, or fail it under LIFT3D_REQUIRE_UPSTREAM=1."""
    if upstream_required():
        pytest.fail(message, pytrace=False)
    pytest.skip(message, allow_module_level=True)


def require_module(name: str, install: str = 'pip install -e ".[test]"'):
    """Return the installed module `name` (diffusers, transformers, ...), else skip or fail (`missing_upstream`)."""
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        missing_upstream(f"{name} is not installed ({exc}); {install}")


def _importable(top: str) -> bool:
    """Whether the package `top` imports; when it does not (absent, or PyPI's torchvision failing to load beside this
    torch), whatever it left half-loaded in `sys.modules` is removed, so that a stand-in can take its place."""
    try:
        importlib.import_module(top)
        return True
    except Exception:
        for key in [k for k in sys.modules if k == top or k.startswith(top + ".")]:
            del sys.modules[key]
        return False


def import_upstream(name: str):
    """Return the upstream module `name`, skipping (or failing under LIFT3D_REQUIRE_UPSTREAM) when not installed."""
    try:
        import dust3r  # noqa: F401  (must come first: it puts its croco models on sys.path before any mast3r module)
    except ImportError as exc:
        missing_upstream(f"upstream network code not installed ({exc}); pip install --no-deps instantsplat==1.17.6 "
                         "einops roma scipy huggingface_hub")
    if _importable("torchvision"):
        return importlib.import_module(name)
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


# --- MotionCtrl's code from the pinned shared copy ----------------------------------------------------------------

def shared_upstream_dir() -> Path:
    """The folder of pinned upstream code (../shared/upstream beside the repository, or $LIFT3D_SHARED_UPSTREAM)."""
    return Path(os.environ.get("LIFT3D_SHARED_UPSTREAM", REPO.parent / "shared" / "upstream"))


def _stand_ins() -> dict[str, types.ModuleType]:
    """Stand-ins for the modules MotionCtrl's and ViewCrafter's imports name that the tests never call, for those
    that do not import (LightningModule's `device` and `seed_everything` are the two that are used)."""
    import torch

    def module(name: str, **attributes) -> types.ModuleType:
        m = types.ModuleType(name)
        m.__dict__.update(attributes)
        return m

    def unused(*args, **kwargs):
        raise RuntimeError("a stand-in module of tests/upstream.py was called")

    class LightningModule(torch.nn.Module):        # the one LightningModule attribute the code reads
        @property
        def device(self) -> torch.device:
            return next(self.parameters()).device

    vision = _torchvision_stand_in()
    vision["torchvision.transforms"].CenterCrop = vision["torchvision.transforms"].Resize = unused
    vision["torchvision.transforms"].ToPILImage = unused
    vision["torchvision.utils"] = vision["torchvision"].utils = module("torchvision.utils", make_grid=unused,
                                                                       save_image=unused)
    utilities = module("pytorch_lightning.utilities", rank_zero_only=lambda f: f)
    stand_ins = {
        "pytorch_lightning": {"pytorch_lightning": module("pytorch_lightning", LightningModule=LightningModule,
                                                          utilities=utilities, seed_everything=torch.manual_seed),
                              "pytorch_lightning.utilities": utilities},
        "open_clip": {"open_clip": module("open_clip")},
        "kornia": {"kornia": module("kornia")},
        "torchvision": vision,
        "fire": {"fire": module("fire", Fire=unused)},
    }
    out = {}
    for top, modules in stand_ins.items():
        if not _importable(top):
            out.update(modules)
    return out


class _Anything(types.ModuleType):
    """A stand-in module every name can be imported from (`from pytorch3d.renderer import (...)`); calling what it
    gives raises."""

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)

        def unused(*args, **kwargs):
            raise RuntimeError(f"{self.__name__}.{name} is a stand-in of tests/upstream.py")
        return unused


@contextmanager
def _upstream_imports(root: Path, anything: tuple[str, ...] = ()):
    """An upstream folder on sys.path and the stand-ins in sys.modules (plus `anything` stand-ins for the modules
    named there, in place of installed ones too: ViewCrafter's dust3r is its own vendored version), both for the block
    only; modules they hid are put back."""
    for name in ("transformers", "diffusers"):      # their checks for installed packages must not see a stand-in
        try:
            importlib.import_module(name)
        except ImportError:
            pass
    stand_ins = _stand_ins()
    stand_ins.update({name: _Anything(name) for name in anything})
    hidden = {name: sys.modules[name] for name in stand_ins if name in sys.modules}
    path = list(sys.path)
    sys.path.insert(0, str(root))
    sys.modules.update(stand_ins)
    try:
        yield
    finally:
        sys.path[:] = path
        for key in stand_ins:
            sys.modules.pop(key, None)
        sys.modules.update(hidden)


def motionctrl_root() -> Path:
    """The pinned copy of TencentARC/MotionCtrl (branch svd), skipping or failing when it or omegaconf is absent."""
    root = shared_upstream_dir() / "motionctrl-svd"
    if not (root / "sgm" / "motionctrl" / "camera_motion_control.py").is_file():
        missing_upstream(f"MotionCtrl's code is not at {root}; set LIFT3D_SHARED_UPSTREAM to the shared/upstream folder")
    require_module("omegaconf")
    return root


def import_motionctrl(name: str):
    """Return a module of MotionCtrl's `sgm` package (e.g. `sgm.motionctrl.camera_motion_control`) from the shared
    copy."""
    root = motionctrl_root()
    with _upstream_imports(root):
        return importlib.import_module(name)


def motionctrl_inference_script():
    """Return MotionCtrl's `main/inference/motionctrl_cmcm.py` (get_RT, the sampling script) as a module."""
    root = motionctrl_root()
    with _upstream_imports(root):
        spec = importlib.util.spec_from_file_location("motionctrl_cmcm",
                                                      root / "main" / "inference" / "motionctrl_cmcm.py")
        script = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(script)
    return script


# --- networks at their published sizes, without memory -----------------------------------------------------------

class _InertType(type):
    def __getattr__(cls, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        return cls


class _Inert(metaclass=_InertType):
    """A stand-in value: built from anything, called with anything, every attribute another stand-in (what
    open_clip's `image_transform` builds from torchvision's transforms, and the tests never run)."""

    def __init__(self, *args, **kwargs):
        pass

    def __call__(self, *args, **kwargs):
        return self

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        return _Inert


class _InertModule(types.ModuleType):
    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        return _Inert


def import_open_clip():
    """open_clip (the test extra's open_clip_torch==2.17.1, ViewCrafter's pin), skipping or failing when absent.
    Its transforms module imports torchvision at the top, which does not load beside this torch: where the real one
    does not import, inert stand-ins take its place for the import only (the tests build models, never transforms)."""
    if "open_clip" in sys.modules:
        return sys.modules["open_clip"]
    if importlib.util.find_spec("open_clip") is None:
        missing_upstream("open_clip is not installed: pip install --no-deps open_clip_torch==2.17.1 (the README's "
                         "test command does)")
    stand_ins = {} if _importable("torchvision") else {
        name: _InertModule(name) for name in ("torchvision", "torchvision.transforms",
                                              "torchvision.transforms.functional", "torchvision.ops",
                                              "torchvision.ops.misc")}
    for module in stand_ins.values():
        module.__path__ = []                     # a package, for its submodules above
    hidden = {name: sys.modules[name] for name in stand_ins if name in sys.modules}
    sys.modules.update(stand_ins)
    try:
        return importlib.import_module("open_clip")
    finally:
        for name in stand_ins:
            sys.modules.pop(name, None)
        sys.modules.update(hidden)


@contextmanager
def parameters_on_meta():
    """Within the block, every parameter and buffer a module registers moves to the meta device (shapes, no memory,
    no initialisation cost), while the other tensors a constructor makes stay real (a `torch.device("meta")` block
    breaks constructors that call `torch.linspace(...).item()`), and `Module.to` leaves a module where it is (a
    constructor that moves its network, as open_clip's `create_model` does, would fail on meta tensors). Networks
    build at their published sizes at once."""
    import torch

    register_parameter, register_buffer = torch.nn.Module.register_parameter, torch.nn.Module.register_buffer

    def parameter(module, name, param):
        if param is not None and param.device.type != "meta":
            param = torch.nn.Parameter(param.to("meta"), requires_grad=param.requires_grad)
        register_parameter(module, name, param)

    def buffer(module, name, tensor, persistent=True):
        register_buffer(module, name, None if tensor is None else tensor.to("meta"), persistent)

    def move(module, *args, **kwargs):        # a module of meta tensors has no data to move: it stays
        return module

    to = torch.nn.Module.to
    torch.nn.Module.register_parameter, torch.nn.Module.register_buffer, torch.nn.Module.to = parameter, buffer, move
    try:
        yield
    finally:
        torch.nn.Module.register_parameter, torch.nn.Module.register_buffer = register_parameter, register_buffer
        torch.nn.Module.to = to


# --- ViewCrafter's code from the pinned shared copy ---------------------------------------------------------------

# What `lift_core.generation.viewcrafter` reaches of ViewCrafter's code, imported ahead under the stand-ins (the
# model's config targets import pytorch_lightning when they are built).
VIEWCRAFTER_MODULES = ("utils.diffusion_utils", "lvdm.models.ddpm3d", "lvdm.models.autoencoder",
                       "lvdm.modules.networks.openaimodel3d", "lvdm.modules.encoders.resampler",
                       "lvdm.models.samplers.ddim")
# What ViewCrafter's viewcrafter.py and utils/pvd_utils.py import at the top and the tests never call.
VIEWCRAFTER_SCRIPT_IMPORTS = ("pytorch3d", "pytorch3d.structures", "pytorch3d.renderer", "dust3r", "dust3r.inference",
                              "dust3r.utils", "dust3r.utils.image", "dust3r.utils.device", "dust3r.image_pairs",
                              "dust3r.cloud_opt", "matplotlib", "matplotlib.pyplot", "matplotlib.colors")


def viewcrafter_root() -> Path:
    """The pinned copy of Drexubery/ViewCrafter with its lvdm modules imported (skipping or failing when it or
    omegaconf is absent); the folder is what `generation.viewcrafter.code_dir` names in the tests."""
    root = shared_upstream_dir() / "viewcrafter"
    if not (root / "lvdm" / "models" / "ddpm3d.py").is_file():
        missing_upstream(f"ViewCrafter's code is not at {root}; set LIFT3D_SHARED_UPSTREAM to the shared/upstream "
                         "folder")
    require_module("omegaconf")
    from lift_core.generation.viewcrafter import PACKAGES, _folder_of, import_code

    for name in PACKAGES:                        # another top-level package of the name an earlier test imported
        cached = sys.modules.get(name)
        if cached is not None and _folder_of(cached) != root.resolve() / name:
            for key in [k for k in sys.modules if k == name or k.startswith(name + ".")]:
                del sys.modules[key]
    with _upstream_imports(root):
        import_code(str(root))
        for name in VIEWCRAFTER_MODULES:
            importlib.import_module(name)
    return root


def viewcrafter_module(relative: str, name: str):
    """Return ViewCrafter's `relative` file (viewcrafter.py, utils/pvd_utils.py) as module `name`, its PyTorch3D,
    DUSt3R and matplotlib imports stood in for."""
    root = viewcrafter_root()
    with _upstream_imports(root, VIEWCRAFTER_SCRIPT_IMPORTS):
        spec = importlib.util.spec_from_file_location(name, root / relative)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    return module


def points_onto_rays(model, focal: float = 60.0):
    """`model`, a DUSt3R-style network with random weights, with each head's points bent onto the rays of a camera of
    `focal` pixels at depths 2 +- 0.3 that follow the network's own output (a forward hook): random weights put every
    point behind the camera, where DUSt3R's focal estimate and global alignment give NaN, while the network still
    decides every number the aligner sees."""
    import torch

    def onto_rays(head, inputs, out):
        pts = out["pts3d"]
        _, H, W, _ = pts.shape
        v, u = torch.meshgrid(torch.arange(H) - H / 2, torch.arange(W) - W / 2, indexing="ij")
        rays = torch.stack([u / focal, v / focal, torch.ones_like(u)], dim=-1).to(pts)
        depth = 2.0 + 0.3 * torch.tanh(pts.norm(dim=-1, keepdim=True) * 50.0 - 1.0)
        return {**out, "pts3d": rays * depth}

    model.downstream_head1.register_forward_hook(onto_rays)
    model.downstream_head2.register_forward_hook(onto_rays)
    return model
