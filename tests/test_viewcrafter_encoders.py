"""ViewCrafter's two OpenCLIP encoders (the text encoder `FrozenOpenCLIPEmbedder` and the image encoder
`FrozenOpenCLIPImageEmbedderV2`, ViewCrafter's lvdm/modules/encoders/condition.py, the pinned copy) built as the
`viewcrafter` backend builds them: from the release's config with `version: null` (`viewcrafter.model_config`), so
that nothing is downloaded and the release's model.ckpt fills them. Built through open_clip_torch 2.17.1 (ViewCrafter's
requirements.txt pin) on the meta device (shapes, no memory), at the released architecture, OpenCLIP ViT-H-14, whose
numbers are open_clip's model_configs/ViT-H-14.json; then filled, strictly and with nothing missing or left over, from
a checkpoint-shaped state dict (every key under the model's `cond_stage_model.` and `embedder.` prefixes, as
ViewCrafter's `VIPLatentDiffusion` names the two encoders, at the shapes checked above), while a tensor of another
architecture's shape is refused."""

from __future__ import annotations

import importlib
import sys

import pytest
import torch

from lift_core.config import ViewCrafterSettings
from lift_core.generation import viewcrafter as vc
from tests.upstream import _upstream_imports, import_open_clip, parameters_on_meta, viewcrafter_root

pytestmark = pytest.mark.upstream

# open_clip's src/open_clip/model_configs/ViT-H-14.json
VIT_H_14 = {"embed_dim": 1024, "image_size": 224, "vision_layers": 32, "vision_width": 1280, "patch_size": 14,
            "context_length": 77, "vocab_size": 49408, "text_width": 1024, "text_heads": 16, "text_layers": 24}


def encoder_classes():
    """ViewCrafter's condition.py with the real open_clip (and the stand-ins its other imports get in the tests)."""
    root = viewcrafter_root()
    open_clip = import_open_clip()
    with _upstream_imports(root):
        sys.modules["open_clip"] = open_clip
        sys.modules.pop("lvdm.modules.encoders.condition", None)
        condition = importlib.import_module("lvdm.modules.encoders.condition")
    sys.modules.pop("lvdm.modules.encoders.condition", None)      # its stand-in imports stay out of later tests
    return root, condition, open_clip


def test_both_openclip_encoders_build_at_the_released_architecture_without_a_download_and_load_the_release_layout(
        monkeypatch):
    root, condition, open_clip = encoder_classes()

    def no_download(*args, **kwargs):
        raise AssertionError(f"a download was attempted: {args}")

    monkeypatch.setattr(open_clip.pretrained, "download_pretrained", no_download)
    monkeypatch.setattr(open_clip.factory, "download_pretrained", no_download, raising=False)
    config = vc.model_config(ViewCrafterSettings(code_dir=str(root))).params
    built = {}
    for prefix, key in (("cond_stage_model", "cond_stage_config"), ("embedder", "img_cond_stage_config")):
        encoder = config[key]
        assert encoder.params.version is None                              # the backend's edit: no weights fetched
        cls = getattr(condition, str(encoder.target).rsplit(".", 1)[-1])
        with parameters_on_meta():
            built[prefix] = cls(**encoder.params)
    text, image = built["cond_stage_model"].model, built["embedder"].model
    assert built["cond_stage_model"].layer == "penultimate"                  # the release's config
    assert not hasattr(text, "visual") and not hasattr(image, "transformer")
    assert text.token_embedding.weight.shape == (VIT_H_14["vocab_size"], VIT_H_14["text_width"])
    assert text.positional_embedding.shape == (VIT_H_14["context_length"], VIT_H_14["text_width"])
    assert len(text.transformer.resblocks) == VIT_H_14["text_layers"]
    assert text.transformer.resblocks[0].attn.num_heads == VIT_H_14["text_heads"]
    assert text.text_projection.shape == (VIT_H_14["text_width"], VIT_H_14["embed_dim"])
    visual = image.visual
    assert visual.conv1.weight.shape == (VIT_H_14["vision_width"], 3, VIT_H_14["patch_size"], VIT_H_14["patch_size"])
    assert visual.positional_embedding.shape == ((VIT_H_14["image_size"] // VIT_H_14["patch_size"]) ** 2 + 1,
                                                 VIT_H_14["vision_width"])
    assert len(visual.transformer.resblocks) == VIT_H_14["vision_layers"]
    assert visual.proj.shape == (VIT_H_14["vision_width"], VIT_H_14["embed_dim"])
    text_count, visual_count = (sum(p.numel() for p in m.parameters()) for m in (text, visual))
    assert 3.4e8 < text_count < 3.7e8 and 6.2e8 < visual_count < 6.5e8        # ViT-H-14's towers: 354M and 632M
    assert all(p.device.type == "meta" for e in built.values() for p in e.parameters())

    # A checkpoint of the release's layout fills both, nothing missing and nothing left over; a key of another
    # architecture (ViT-L-14's narrower token embedding) is refused.
    checkpoint = {f"{prefix}.{name}": torch.empty(tensor.shape, dtype=tensor.dtype, device="meta")
                  for prefix, encoder in built.items() for name, tensor in encoder.state_dict().items()}
    for prefix, encoder in built.items():
        own = {k[len(prefix) + 1:]: v for k, v in checkpoint.items() if k.startswith(prefix + ".")}
        result = encoder.load_state_dict(own, strict=True, assign=True)
        assert not result.missing_keys and not result.unexpected_keys
    wrong = dict(checkpoint)
    wrong["cond_stage_model.model.token_embedding.weight"] = torch.empty(49408, 768, device="meta")
    with pytest.raises(RuntimeError, match="token_embedding.weight"):
        built["cond_stage_model"].load_state_dict(
            {k[len("cond_stage_model."):]: v for k, v in wrong.items() if k.startswith("cond_stage_model.")},
            strict=True, assign=True)
