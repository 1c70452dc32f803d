"""Exact offsets in the distortion field's call (`field(means, stamps)` -> position, rotation and log-scale offsets),
the diagnostics' stand-ins for a learned field: the image-space distortion's true per-frame offsets (`TrueOffsets`)
and a 3-D deformation of exactly the field's form (`SceneDeformation`)."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from lift_core.cameras import project_points
from lift_core.splatting.render import View


def read_at_pixels(field: torch.Tensor, uv: np.ndarray) -> torch.Tensor:
    """Bilinear values [N, C] of a pixel field [1, C, H, W] at image points uv [N, 2] (pixel centres at +0.5; beyond
    the border, the border's values)."""
    H, W = field.shape[2:]
    grid = torch.from_numpy(uv / [W, H] * 2 - 1).float().view(1, -1, 1, 2)
    return F.grid_sample(field, grid, align_corners=False, padding_mode="border")[0, :, :, 0].T


class ExactOffsets(torch.nn.Module):
    """A distortion's exact offsets in the distortion field's call, in place of a learned field: nothing to learn,
    nothing to regularise. Subclasses give the offsets at one stamp (`at`); the call takes one stamp [2] or several
    [S, 2], as the field's does."""

    def at(self, means: torch.Tensor, stamp: torch.Tensor) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def forward(self, means: torch.Tensor, stamps: torch.Tensor) -> dict[str, torch.Tensor]:
        if stamps.dim() == 1:
            return self.at(means, stamps)
        each = [self.at(means, stamp) for stamp in stamps]
        return {name: torch.stack([o[name] for o in each]) for name in each[0]}

    def regularisers(self) -> dict[str, torch.Tensor]:
        return {"plane_tv": torch.zeros(()), "stamp_smoothness": torch.zeros(())}


class TrueOffsets(ExactOffsets):
    """The exact per-frame position offsets of the benchmark's displacement, in place of a learned distortion field (a
    diagnostic, not a method). A Gaussian whose mean projects to pixel u of a frame moves, at the same camera depth, to
    u - d(u), where the corrupted frame shows it (d: that frame's displacement, `generation.oracle.displacement`).
    Frames are looked up by their stamp: frames sharing one (a plan's corner reached along two chains) must share the
    pose and the displacement."""

    def __init__(self, views: list[View], displacements: list[np.ndarray]):
        super().__init__()
        self.frames = {}
        for view, d in zip(views, displacements, strict=True):
            key = tuple(view.stamp.tolist())
            d = torch.from_numpy(d).permute(2, 0, 1)[None].float()
            if key in self.frames:
                seen, seen_d = self.frames[key]
                if not (torch.equal(seen.c2w, view.c2w) and torch.equal(seen.K, view.K) and torch.equal(seen_d, d)):
                    raise ValueError(f"true offsets: frames with stamp {key} differ in pose or displacement; the "
                                     "offsets are looked up by stamp, so each stamp needs one frame")
            self.frames[key] = (view, d)

    def at(self, means: torch.Tensor, stamp: torch.Tensor) -> dict[str, torch.Tensor]:
        view, d = self.frames[tuple(stamp.tolist())]
        c2w, K = view.c2w.double().numpy(), view.K.double().numpy()
        uv, z = project_points(means.detach().cpu().double().numpy(), c2w, K)
        shift = read_at_pixels(d, uv)
        moved = np.c_[uv - shift.double().numpy(), np.ones(len(uv))] @ np.linalg.inv(K).T * z[:, None]
        world = torch.from_numpy(moved @ c2w[:3, :3].T + c2w[:3, 3]).to(means)
        n = len(means)
        return {"position": world - means.detach(), "rotation": means.new_zeros(n, 4),
                "log_scale": means.new_zeros(n, 3)}


class SceneDeformation(ExactOffsets):
    """A 3-D distortion of a scene in the distortion field's call: at stamp t every point X moves by t_i a(X) +
    t_j b(X), where a and b are the input view's two pixel fields (`oracle.axis_fields`, as coherence "scene" uses
    them) read where X projects in the input view and lifted to world offsets parallel to the input image plane at X's
    depth there. Seen from the input camera a point moves by exactly t_i A + t_j B pixels; seen from the others by the
    same 3-D offset. Zero at the input stamp, linear in the stamp, the same for every camera: a field of exactly the
    form the distortion field models (a diagnostic ground truth, not a method)."""

    def __init__(self, fields: np.ndarray, input_c2w: np.ndarray, K: np.ndarray):
        """fields: [H, W, 4] the two axis fields in pixels (A then B) over the input view; input_c2w, K: its camera."""
        super().__init__()
        self.fields = torch.from_numpy(np.ascontiguousarray(fields, np.float32)).permute(2, 0, 1)[None]
        self.c2w = np.asarray(input_c2w, np.float64)
        self.K = np.asarray(K, np.float64)

    def at(self, means: torch.Tensor, stamp: torch.Tensor) -> dict[str, torch.Tensor]:
        uv, z = project_points(means.detach().cpu().double().numpy(), self.c2w, self.K)
        ab = read_at_pixels(self.fields, uv).double()
        t = stamp.detach().cpu().double()
        d = t[0] * ab[:, :2] + t[1] * ab[:, 2:]                                       # pixels in the input view
        depth = torch.from_numpy(np.clip(z, 1e-6, None))[:, None]
        cam = torch.cat([d[:, :1] / self.K[0, 0], d[:, 1:] / self.K[1, 1], torch.zeros_like(depth)], 1) * depth
        n = len(means)
        return {"position": (cam @ torch.from_numpy(self.c2w[:3, :3]).T).to(means), "rotation": means.new_zeros(n, 4),
                "log_scale": means.new_zeros(n, 3)}
