"""Depth Anything V2 (the paper's monocular depth) as the upstream network computes it, through transformers' port of
its architecture or an ONNX graph exported from that port.

Equal to upstream's `DepthAnythingV2.infer_image` (DepthAnything/Depth-Anything-V2, depth_anything_v2/dpt.py) on the
same weights, which the tests check on a random model built from upstream's own code:
- input: RGB / 255 in float64, resized (bicubic) keeping the aspect ratio so the short side is at least
  `depth.input_size`, both sides rounded to multiples of 14 (never below the input size), ImageNet normalisation;
- DINOv2's position embeddings resampled as upstream resamples them (bicubic at scale (n + 0.1) / 37, the
  `interpolate_offset` transformers' port leaves out), which matters for every non-square input;
- output: the network's map resized back to the image with bilinear, corner-aligned interpolation.

Checkpoints: a transformers model folder (safetensors, local files only), or upstream's own `.pth` state dict (the
released `depth_anything_v2_vit{s,b,l,g}.pth`, loaded with `weights_only=True` and converted to the port on load).
Relative models predict affine-ambiguous disparity (the paper's); metric ones (upstream's metric_depth models, a
transformers folder whose config says `depth_estimation_type: metric`) predict metric depth, calibrated as depth.
"""

from __future__ import annotations

import re
import types
from pathlib import Path

import cv2
import numpy as np

from lift_core.checkpoints import load_checkpoint
from lift_core.depth.base import DepthError, MonoDepth, check_image

MEAN = np.array([0.485, 0.456, 0.406])
STD = np.array([0.229, 0.224, 0.225])
PATCH = 14
POS_EMBED_OFFSET = 0.1      # DINOv2's interpolate_offset as Depth Anything V2 builds it (depth_anything_v2/dinov2.py)
# Which blocks feed the DPT head, by (width, depth) of the DINOv2 encoder (depth_anything_v2/dpt.py,
# intermediate_layer_idx): vits, vitb, vitl, vitg.
INTERMEDIATE_LAYERS = {(384, 12): (2, 5, 8, 11), (768, 12): (2, 5, 8, 11), (1024, 24): (4, 11, 17, 23),
                       (1536, 40): (9, 19, 29, 39)}


def _checkpoint(path: str | None, what: str) -> Path:
    if not path:
        raise DepthError(f"depth.checkpoint is not set; point it at a Depth Anything V2 {what}")
    p = Path(path).expanduser()
    if not p.exists():
        raise DepthError(f"depth checkpoint {p} does not exist; download the {what} there or change depth.checkpoint")
    return p


def network_size(H: int, W: int, input_size: int) -> tuple[int, int]:
    """Return the (width, height) upstream feeds the network for an H x W image: aspect kept, the short side scaled
    to `input_size`, each side rounded to a multiple of 14 and raised to the next one if that falls below it."""
    scale = max(input_size / H, input_size / W)

    def constrain(x: float) -> int:
        y = int(np.round(x / PATCH) * PATCH)
        return int(np.ceil(x / PATCH) * PATCH) if y < input_size else y

    return constrain(scale * W), constrain(scale * H)


def preprocess(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Return the network input [1, 3, h, w] float32 of an RGB uint8 image at size (w, h), as upstream's
    `image2tensor`: resized in float64 [0, 1] (bicubic), normalised with ImageNet statistics."""
    x = cv2.resize(image.astype(np.float64) / 255.0, size, interpolation=cv2.INTER_CUBIC)
    return ((x - MEAN) / STD).transpose(2, 0, 1)[None].astype(np.float32)


def postprocess(out, H: int, W: int, source: str) -> np.ndarray:
    """Return the network's map [1, h, w] (or [1, 1, h, w]) resized to [H, W] float32 as upstream does (bilinear,
    align_corners=True)."""
    import torch

    out = np.asarray(out)
    if out.ndim == 4 and out.shape[1] == 1:
        out = out[:, 0]
    if out.ndim != 3 or out.shape[0] != 1:
        raise DepthError(f"{source}: output has shape {out.shape}; a depth model returns [1, h, w] or [1, 1, h, w]")
    t = torch.from_numpy(out.astype(np.float32))[:, None]
    return torch.nn.functional.interpolate(t, (H, W), mode="bilinear", align_corners=True)[0, 0].numpy()


# --- transformers' port, made equal to upstream --------------------------------------------------------------------

def _upstream_position_embeddings(embeddings, num_positions: int, dim: int):
    """Replace `embeddings.interpolate_pos_encoding` (transformers' Dinov2Embeddings) by upstream DINOv2's rule: the
    37 x 37 grid resampled bicubically at scale (n + 0.1) / 37. Written with grid_sample over sizes taken from the
    input tensor, so an ONNX export keeps height and width dynamic."""
    import torch

    side = int(round(num_positions ** 0.5))

    def interpolate_pos_encoding(self, tokens, height, width):
        pos = self.position_embeddings
        rows, cols = height // PATCH, width // PATCH

        def axis(n):   # normalised source coordinates (align_corners=False) of upstream's scale_factor resampling
            source = (torch.arange(n, dtype=torch.float32) + 0.5) * side / (n + POS_EMBED_OFFSET) - 0.5
            return (2.0 * source + 1.0) / side - 1.0

        gy, gx = torch.meshgrid(axis(rows), axis(cols), indexing="ij")
        grid = torch.stack([gx, gy], dim=-1)[None].to(pos.device)
        patch = pos[:, 1:].reshape(1, side, side, dim).permute(0, 3, 1, 2).float()
        patch = torch.nn.functional.grid_sample(patch, grid, mode="bicubic", padding_mode="border",
                                                align_corners=False)
        return torch.cat([pos[:, :1], patch.permute(0, 2, 3, 1).reshape(1, -1, dim).to(pos.dtype)], dim=1)

    embeddings.interpolate_pos_encoding = types.MethodType(interpolate_pos_encoding, embeddings)


def _traceable_head(head):
    """Replace the depth head's forward by the same layers with the upsampling size kept as a tensor expression (the
    port's `int()` would freeze an ONNX export at the size it was traced at)."""
    import torch

    def forward(self, hidden_states, patch_height, patch_width):
        x = self.conv1(hidden_states[self.head_in_index])
        x = torch.nn.functional.interpolate(x, size=(patch_height * self.patch_size, patch_width * self.patch_size),
                                            mode="bilinear", align_corners=True)
        x = self.conv3(self.activation1(self.conv2(x)))
        return (self.activation2(x) * self.max_depth).squeeze(1)

    head.forward = types.MethodType(forward, head)


def make_upstream_exact(model):
    """Return a transformers DepthAnythingForDepthEstimation patched to compute what upstream's network computes
    (position embeddings) and to export with dynamic height and width (head); the weights are untouched."""
    embeddings = model.backbone.embeddings
    num_positions, dim = embeddings.position_embeddings.shape[1] - 1, embeddings.position_embeddings.shape[2]
    _upstream_position_embeddings(embeddings, num_positions, dim)
    _traceable_head(model.head)
    return model


def _attention_names(model) -> tuple[str, str, str, str]:
    """Return the query, key, value and output projection names of the port's DINOv2 attention (transformers 4 and 5
    name them differently)."""
    keys = model.state_dict()
    if "backbone.encoder.layer.0.attention.q_proj.weight" in keys:
        return "attention.q_proj", "attention.k_proj", "attention.v_proj", "attention.o_proj"
    return "attention.attention.query", "attention.attention.key", "attention.attention.value", "attention.output.dense"


def upstream_config(state_dict: dict, metric_max_depth: float | None):
    """Return the transformers DepthAnythingConfig of an upstream Depth Anything V2 state dict (sizes read from its
    tensors); raise DepthError for a layout the port does not have."""
    from transformers import DepthAnythingConfig, Dinov2Config

    if "pretrained.cls_token" not in state_dict or "depth_head.projects.0.weight" not in state_dict:
        raise DepthError("not a Depth Anything V2 state dict (no pretrained.cls_token / depth_head.projects); pass "
                         "depth_anything_v2_vit*.pth or a transformers model folder")
    if any(k.startswith("depth_head.readout_projects") for k in state_dict):
        raise DepthError("this checkpoint uses class-token readout (use_clstoken), which transformers' port lacks")
    width = state_dict["pretrained.cls_token"].shape[-1]
    depth = 1 + max(int(m[1]) for k in state_dict if (m := re.match(r"pretrained\.blocks\.(\d+)\.", k)))
    if (width, depth) not in INTERMEDIATE_LAYERS:
        raise DepthError(f"a DINOv2 encoder {width} wide and {depth} deep is none of Depth Anything V2's (vits, vitb, "
                         "vitl, vitg)")
    swiglu = "pretrained.blocks.0.mlp.w12.weight" in state_dict
    hidden = state_dict["pretrained.blocks.0.mlp.w12.weight" if swiglu else "pretrained.blocks.0.mlp.fc1.weight"]
    backbone = Dinov2Config(hidden_size=width, num_hidden_layers=depth, num_attention_heads=width // 64,
                            intermediate_size=hidden.shape[0] // (2 if swiglu else 1), use_swiglu_ffn=swiglu,
                            patch_size=PATCH, image_size=518, layerscale_value=1.0, reshape_hidden_states=False,
                            out_indices=[i + 1 for i in INTERMEDIATE_LAYERS[width, depth]])
    metric = {}
    if metric_max_depth is not None:   # some transformers releases type max_depth as int: pass whole metres as int
        depth_m = int(metric_max_depth) if float(metric_max_depth).is_integer() else metric_max_depth
        metric = {"depth_estimation_type": "metric", "max_depth": depth_m}
    return DepthAnythingConfig(
        backbone_config=backbone, patch_size=PATCH, reassemble_hidden_size=width, reassemble_factors=[4, 2, 1, 0.5],
        neck_hidden_sizes=[state_dict[f"depth_head.projects.{i}.weight"].shape[0] for i in range(4)],
        fusion_hidden_size=state_dict["depth_head.scratch.layer1_rn.weight"].shape[0],
        head_hidden_size=state_dict["depth_head.scratch.output_conv2.0.weight"].shape[0], head_in_index=-1, **metric)


def upstream_to_transformers(state_dict: dict, model) -> dict:
    """Return an upstream Depth Anything V2 state dict under the names of the transformers port `model`."""
    q, k, v, o = _attention_names(model)
    out = {}
    fixed = {"pretrained.cls_token": "backbone.embeddings.cls_token",
             "pretrained.mask_token": "backbone.embeddings.mask_token",
             "pretrained.pos_embed": "backbone.embeddings.position_embeddings",
             "pretrained.patch_embed.proj": "backbone.embeddings.patch_embeddings.projection",
             "pretrained.norm": "backbone.layernorm",
             "depth_head.scratch.output_conv1": "head.conv1", "depth_head.scratch.output_conv2.0": "head.conv2",
             "depth_head.scratch.output_conv2.2": "head.conv3"}
    block = {"norm1": "norm1", "attn.proj": o, "ls1.gamma": "layer_scale1.lambda1", "norm2": "norm2",
             "mlp.fc1": "mlp.fc1", "mlp.fc2": "mlp.fc2", "mlp.w12": "mlp.weights_in", "mlp.w3": "mlp.weights_out",
             "ls2.gamma": "layer_scale2.lambda1"}
    refine = {"out_conv": "projection", "resConfUnit1.conv1": "residual_layer1.convolution1",
              "resConfUnit1.conv2": "residual_layer1.convolution2", "resConfUnit2.conv1": "residual_layer2.convolution1",
              "resConfUnit2.conv2": "residual_layer2.convolution2"}

    def rename(key: str, table: dict[str, str], prefix: str) -> str | None:
        for old, new in table.items():
            if key == old or key.startswith(old + "."):
                return prefix + new + key[len(old):]
        return None

    for key, value in state_dict.items():
        if m := re.match(r"pretrained\.blocks\.(\d+)\.(.*)", key):
            layer = f"backbone.encoder.layer.{m[1]}."
            if m[2].startswith("attn.qkv."):
                for name, part in zip((q, k, v), value.chunk(3, dim=0)):
                    out[layer + name + m[2][len("attn.qkv"):]] = part
                continue
            new = rename(m[2], block, layer)
        elif m := re.match(r"depth_head\.projects\.(\d)\.(.*)", key):
            new = f"neck.reassemble_stage.layers.{m[1]}.projection.{m[2]}"
        elif m := re.match(r"depth_head\.resize_layers\.(\d)\.(.*)", key):
            new = f"neck.reassemble_stage.layers.{m[1]}.resize.{m[2]}"
        elif m := re.match(r"depth_head\.scratch\.layer(\d)_rn\.(.*)", key):
            new = f"neck.convs.{int(m[1]) - 1}.{m[2]}"
        elif m := re.match(r"depth_head\.scratch\.refinenet(\d)\.(.*)", key):
            # upstream fuses from refinenet4 (the deepest features) down; the port's fusion layers run in that order
            new = rename(m[2], refine, f"neck.fusion_stage.layers.{4 - int(m[1])}.")
        else:
            new = rename(key, fixed, "")
        if new is None:
            raise DepthError(f"no transformers name known for the Depth Anything V2 key {key!r}")
        out[new] = value
    return out


def load_depth_anything(checkpoint: str | None, metric_max_depth: float | None = None):
    """Return (the transformers port patched by `make_upstream_exact`, in eval mode; True when it predicts metric
    depth) from a transformers model folder or an upstream `.pth` state dict."""
    try:
        from transformers import AutoModelForDepthEstimation, DepthAnythingForDepthEstimation
    except ImportError:
        raise DepthError("Depth Anything V2 needs the `models` extra: pip install -e '.[models]'") from None
    path = _checkpoint(checkpoint, "model folder (config.json + model.safetensors) or depth_anything_v2_vit*.pth")
    if path.is_dir():
        try:
            model = AutoModelForDepthEstimation.from_pretrained(str(path), local_files_only=True)
        except (OSError, ValueError) as exc:
            raise DepthError(f"{path}: not a transformers depth model folder ({str(exc)[:200]})") from None
        if not isinstance(model, DepthAnythingForDepthEstimation):
            raise DepthError(f"{path}: a {type(model).__name__}, not Depth Anything V2")
        metric = model.config.depth_estimation_type == "metric"
        if metric_max_depth is not None and not metric:
            raise DepthError(f"{path}: a relative model (depth_estimation_type: relative) but depth.metric_max_depth "
                             "is set; set it to null, or use a metric checkpoint")
    else:
        state = load_checkpoint(path, "depth.checkpoint")      # upstream's .pth: a plain state dict
        if not isinstance(state, dict):
            raise DepthError(f"{path}: holds a {type(state).__name__}, not a state dict")
        model = DepthAnythingForDepthEstimation(upstream_config(state, metric_max_depth))
        missing, unexpected = model.load_state_dict(upstream_to_transformers(state, model), strict=False)
        if missing or unexpected:
            raise DepthError(f"{path}: the state dict does not fit Depth Anything V2 (missing {missing[:6]}, "
                             f"unexpected {unexpected[:6]})")
        metric = metric_max_depth is not None
    return make_upstream_exact(model.eval()), metric


def export_onnx(checkpoint: str, out: str | Path, metric_max_depth: float | None = None, opset: int = 17) -> Path:
    """Export a Depth Anything V2 checkpoint (transformers folder or upstream `.pth`) to an ONNX graph with dynamic
    height and width, input `pixel_values` [1, 3, h, w] (h, w multiples of 14), output `predicted_depth` [1, h, w];
    return its path. Its outputs equal the checkpoint's through the `transformers` backend."""
    import torch

    model, _ = load_depth_anything(checkpoint, metric_max_depth)

    class Graph(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.model = model

        def forward(self, pixel_values):
            return self.model(pixel_values=pixel_values).predicted_depth

    out = Path(out)
    torch.onnx.export(Graph(), (torch.rand(1, 3, 4 * PATCH, 5 * PATCH),), str(out), input_names=["pixel_values"],
                      output_names=["predicted_depth"], dynamo=False, opset_version=opset,
                      dynamic_axes={"pixel_values": {2: "height", 3: "width"},
                                    "predicted_depth": {1: "height", 2: "width"}})
    return out


# --- the two backends ----------------------------------------------------------------------------------------------

def _kind(metric: bool) -> str:
    return "depth" if metric else "disparity"


class DepthAnythingOnnx:
    name = "depth-anything-v2-onnx"
    weight_free = False

    def __init__(self, checkpoint: str | None, input_size: int = 518, metric_max_depth: float | None = None):
        import onnxruntime as ort

        path = _checkpoint(checkpoint, ".onnx file")
        try:
            self.session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types for unreadable graphs
            raise DepthError(f"{path}: not a loadable ONNX model ({exc.__class__.__name__}: {str(exc)[:200]})") from None
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4 or inputs[0].shape[1] not in (3, "3"):
            raise DepthError(f"{path}: input is {[(i.name, i.shape) for i in inputs]}; a depth model takes one "
                             "[1, 3, H, W] image")
        if len(outputs) < 1 or len(outputs[0].shape) not in (3, 4):
            raise DepthError(f"{path}: output is {[(o.name, o.shape) for o in outputs]}; a depth model returns [1, H, W]")
        h, w = inputs[0].shape[2:]
        if isinstance(h, int) or isinstance(w, int):
            raise DepthError(f"{path}: the graph takes a fixed {h} x {w} input, which squashes every other aspect "
                             "ratio; export it with dynamic height and width (docs/depth.md, export_onnx)")
        self.input_name = inputs[0].name
        self.input_size = input_size
        self.metric = metric_max_depth is not None
        self.path = path

    def estimate(self, image: np.ndarray) -> MonoDepth:
        H, W = check_image(image).shape[:2]
        out = self.session.run(None, {self.input_name: preprocess(image, network_size(H, W, self.input_size))})[0]
        return MonoDepth(postprocess(out, H, W, str(self.path)), _kind(self.metric), self.name, False)


class DepthAnythingTransformers:
    name = "depth-anything-v2-transformers"
    weight_free = False

    def __init__(self, checkpoint: str | None, input_size: int = 518, device: str = "cpu",
                 metric_max_depth: float | None = None):
        self.model, self.metric = load_depth_anything(checkpoint, metric_max_depth)
        self.model = self.model.to(device)
        self.input_size = input_size
        self.device = device

    def estimate(self, image: np.ndarray) -> MonoDepth:
        import torch

        H, W = check_image(image).shape[:2]
        x = torch.from_numpy(preprocess(image, network_size(H, W, self.input_size))).to(self.device)
        with torch.no_grad():
            out = self.model(pixel_values=x).predicted_depth.float().cpu().numpy()
        return MonoDepth(postprocess(out, H, W, self.name), _kind(self.metric), self.name, False)
