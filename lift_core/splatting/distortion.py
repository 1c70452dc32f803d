"""The distortion field: per-frame offsets of the canonical Gaussians, from K-Planes over (x, y, z, t_i, t_j).

Each plane is a learned 2-D feature grid over two of the five axes; a point's feature at one scale is the product of its
bilinearly sampled features on every plane, features are concatenated across the spatial scales, and a tiny MLP with
three heads gives offsets of position, rotation (added to the quaternion) and log-scale. Stamp-axis planes start at 1
(the product then ignores the stamp) and the heads' last layers at 0, so training starts at the canonical scene.
Coordinates: xyz normalised to [-1, 1] by the box of the initial points; stamps are already in [-1, 1].

The field runs on chunks of CHUNK Gaussians, each chunk's forward recomputed in the backward (activation
checkpointing), so a training step holds the offsets and one chunk's activations, not the features, products and
MLP layers of every Gaussian at every stamp: at the paper's scale (818k Gaussians, three stamps a step) those were
about 13 GB (docs/performance.md, "The paper's scale on the CPU"). The features keep the planes' [features, points]
layout while the planes' samples are multiplied, and are laid out point by point once, for the MLP.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from lift_core.config import DistortionFieldSettings

CHUNK = 1 << 15             # Gaussians per checkpointed chunk of the field (module docstring)

AXES = ("x", "y", "z", "t_i", "t_j")
SPATIAL_PLANES = (("x", "y"), ("x", "z"), ("y", "z"))
STAMP_PLANES = (("x", "t_i"), ("y", "t_i"), ("z", "t_i"), ("x", "t_j"), ("y", "t_j"), ("z", "t_j"))


def plane_layout(layout: str) -> tuple[tuple[str, str], ...]:
    """The planes of a layout: the paper's 9, or the published code's 10 (with t_i-t_j)."""
    planes = SPATIAL_PLANES + STAMP_PLANES
    return planes + (("t_i", "t_j"),) if layout == "published" else planes


def field_box(points: torch.Tensor) -> torch.Tensor:
    """The field's spatial box [2, 3] around points [N, 3] (the initial Gaussians), padded by 5 % of their extent."""
    lo, hi = points.min(0).values, points.max(0).values
    pad = 0.05 * (hi - lo)
    return torch.stack([lo - pad, hi + pad])


class DistortionField(torch.nn.Module):
    def __init__(self, settings: DistortionFieldSettings, aabb: torch.Tensor):
        """aabb: [2, 3] min and max corner of the initial points (the field's spatial box)."""
        super().__init__()
        self.settings = settings
        self.register_buffer("aabb", aabb.to(torch.float32))
        self.planes = plane_layout(settings.layout)
        self.grids = torch.nn.ModuleList()
        for m in settings.multires:
            grids = torch.nn.ParameterList()
            for a, b in self.planes:
                res = [settings.spatial_resolution * m if ax in ("x", "y", "z") else settings.stamp_resolution
                       for ax in (a, b)]
                grid = torch.empty(1, settings.features, res[1], res[0])
                if a.startswith("t") or b.startswith("t"):
                    torch.nn.init.ones_(grid)
                else:
                    torch.nn.init.uniform_(grid, 0.1, 0.5)
                grids.append(torch.nn.Parameter(grid))
            self.grids.append(grids)
        width = settings.features * len(settings.multires)
        self.trunk = torch.nn.Sequential(torch.nn.Linear(width, settings.hidden), torch.nn.ReLU())
        self.heads = torch.nn.ModuleDict({
            name: torch.nn.Sequential(torch.nn.Linear(settings.hidden, settings.hidden), torch.nn.ReLU(),
                                      torch.nn.Linear(settings.hidden, dim))
            for name, dim in (("position", 3), ("rotation", 4), ("log_scale", 3))
        })
        for head in self.heads.values():
            torch.nn.init.zeros_(head[-1].weight)
            torch.nn.init.zeros_(head[-1].bias)

    def features(self, means: torch.Tensor, stamps: torch.Tensor) -> torch.Tensor:
        """K-Planes features of points means [N, 3] at one frame stamp [2] ([N, F * scales]) or at several [S, 2]
        ([S, N, F * scales])."""
        single = stamps.dim() == 1
        f = self._features(means, stamps.to(means.dtype).reshape(-1, 2)).permute(1, 2, 0)
        return f[0] if single else f

    def _features(self, means: torch.Tensor, stamps: torch.Tensor) -> torch.Tensor:
        """Features [F * scales, S, N] of means [N, 3] at stamps [S, 2]: the spatial planes sampled once for all the
        stamps, each plane's samples [F, S or 1, N] multiplied in that layout."""
        S, N = len(stamps), len(means)
        xyz = 2.0 * (means - self.aabb[0]) / (self.aabb[1] - self.aabb[0]).clamp_min(1e-8) - 1.0
        coords = torch.cat([xyz.expand(S, N, 3), stamps[:, None].expand(S, N, 2)], -1)        # [S, N, 5]
        out = []
        for grids in self.grids:
            f = 1.0
            for (a, b), grid in zip(self.planes, grids):
                on_stamp = a.startswith("t") or b.startswith("t")
                uv = coords[:S if on_stamp else 1][..., [AXES.index(a), AXES.index(b)]].reshape(1, -1, 1, 2)
                sampled = F.grid_sample(grid, uv, mode="bilinear", padding_mode="border", align_corners=True)
                f = f * sampled.reshape(grid.shape[1], -1, N)                                    # [F, S or 1, N]
            out.append(f.expand(-1, S, N))
        return torch.cat(out, 0)

    def _offsets(self, means: torch.Tensor, stamps: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """(position, rotation, log_scale) offsets [S, N, 3 / 4 / 3] of means [N, 3] at stamps [S, 2]: the MLP on the
        features laid out point by point (one copy of them; a points-major product runs about twice as fast as one
        over the points axis on the CPU)."""
        f = self._features(means, stamps)
        S, N = f.shape[1:]
        h = self.trunk(f.permute(1, 2, 0).reshape(S * N, len(f)))
        return tuple(head(h).reshape(S, N, -1) for head in self.heads.values())

    def forward(self, means: torch.Tensor, stamps: torch.Tensor) -> dict[str, torch.Tensor]:
        """Offsets {"position", "rotation", "log_scale"} of Gaussians means [N, 3] at one frame stamp [2] ([N, 3],
        [N, 4], [N, 3]) or at several [S, 2] ([S, N, ...]); with `input_anchored`, minus those at the input stamp
        (0, 0)."""
        several = stamps.to(means.dtype).reshape(-1, 2)
        anchored = self.settings.input_anchored
        if anchored:
            several = torch.cat([several, means.new_zeros(1, 2)])
        keep = torch.is_grad_enabled()
        parts = [checkpoint(self._offsets, chunk, several, use_reentrant=False) if keep else
                 self._offsets(chunk, several) for chunk in means.split(CHUNK)]
        offsets = {name: torch.cat([part[k] for part in parts], 1) if parts else means.new_zeros(len(several), 0, d)
                   for k, (name, d) in enumerate((("position", 3), ("rotation", 4), ("log_scale", 3)))}
        if anchored:
            offsets = {name: o[:-1] - o[-1:] for name, o in offsets.items()}
        return {name: o.reshape(*stamps.shape[:-1], *o.shape[1:]) for name, o in offsets.items()}

    def regularisers(self) -> dict[str, torch.Tensor]:
        """Named plane regularisers: total variation of the spatial planes, smoothness (second difference) along the
        stamp axis of the stamp planes (frames next to each other distort alike)."""
        tv = 0.0
        smooth = 0.0
        for grids in self.grids:
            for (a, b), grid in zip(self.planes, grids):
                if a.startswith("t") or b.startswith("t"):
                    # grid is [1, F, res(b), res(a)]: the stamp axis is b (dim 2) or, for t_i-t_j, both.
                    if b.startswith("t"):
                        smooth = smooth + (grid[:, :, 2:] - 2 * grid[:, :, 1:-1] + grid[:, :, :-2]).pow(2).mean()
                    if a.startswith("t"):
                        smooth = smooth + (grid[..., 2:] - 2 * grid[..., 1:-1] + grid[..., :-2]).pow(2).mean()
                else:
                    tv = tv + (grid[:, :, 1:] - grid[:, :, :-1]).pow(2).mean() + \
                        (grid[..., 1:] - grid[..., :-1]).pow(2).mean()
        return {"plane_tv": torch.as_tensor(tv), "stamp_smoothness": torch.as_tensor(smooth)}


def l_distort(offsets: dict[str, torch.Tensor]) -> torch.Tensor:
    """The paper's L_distort of the field's offsets at the input view's stamp (0, 0): pulled to zero (mean absolute
    value)."""
    return sum(o.abs().mean() for o in offsets.values())
