"""Rendering Gaussians into a camera: by pose (`render_pose`, the pose may require grad, as test-pose refinement needs)
or into a `View` (image, camera, stamp, depth: what training and scoring render into).

Conventions: `w2c` world-to-camera [4, 4] in OpenCV axes; `K` [3, 3] in pixels for width x height (pixel centres at
+0.5); view-dependent colour evaluated from the camera centre.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from lift_core.splatting.gaussians import Gaussians, sh_to_rgb
from lift_core.splatting.rasterize import RenderOutput, rasterize


@dataclass
class View:
    """An image with its camera: image [H, W, 3] float in [0, 1] or uint8 (a quarter of the memory: training keeps
    its views so), c2w [4, 4], K [3, 3], stamp [2] (the distortion field's (t_i, t_j)), optional calibrated z-depth
    [H, W] (0 = unknown), whether it is the input view."""

    image: torch.Tensor
    c2w: torch.Tensor
    K: torch.Tensor
    stamp: torch.Tensor = field(default_factory=lambda: torch.zeros(2))
    depth: torch.Tensor | None = None
    is_input: bool = False

    def target(self) -> torch.Tensor:
        """The image as float in [0, 1]."""
        return self.image.float() / 255.0 if self.image.dtype == torch.uint8 else self.image


def render_pose(g: Gaussians, w2c: torch.Tensor, K, width: int, height: int, background: torch.Tensor,
                centre: torch.Tensor | None = None, offsets: dict | None = None, backend: str = "auto",
                colors: torch.Tensor | None = None) -> RenderOutput:
    """Render Gaussians, optionally offset by the distortion field (`offsets`: position, rotation, log_scale), with
    world-to-camera `w2c` [4, 4] and K [3, 3] (tensor or array); view-dependent colour from camera centre `centre`
    (default: w2c's, detached), or `colors` [N, 3] already evaluated (a pose refinement's, from its fixed centre);
    `backend`: the rasterizer's ("auto", "native" or "torch" on the CPU, "gsplat" on CUDA)."""
    K = torch.as_tensor(K, dtype=torch.float32, device=w2c.device)
    if centre is None:
        centre = -w2c[:3, :3].detach().T @ w2c[:3, 3].detach()
    means, quats, log_scales = g.means, g.quats, g.log_scales
    if offsets is not None:
        means = means + offsets["position"]
        quats = quats + offsets["rotation"]
        log_scales = log_scales + offsets["log_scale"]
    if colors is None:
        colors = sh_to_rgb(g.sh, means - centre, g.sh_degree)
    return rasterize(means, quats, torch.exp(log_scales), torch.sigmoid(g.opacity_logits), colors, w2c, K, width,
                     height, background, backend=backend)


def render_view(g: Gaussians, view: View, background: torch.Tensor, offsets: dict | None = None,
                backend: str = "auto") -> RenderOutput:
    """Render Gaussians (optionally offset by the distortion field) into `view`'s camera at its image's size."""
    H, W = view.image.shape[:2]
    return render_pose(g, torch.linalg.inv(view.c2w), view.K, W, H, background, view.c2w[:3, 3], offsets, backend)
