"""Adaptive density control (3DGS): clone small and split large Gaussians with large screen-space gradients, prune
transparent and oversized ones, and reset opacities periodically. Works on any device (plain torch).

The statistics come from the rasterizer's `means2d` gradient, taken as 3DGS does: the norm of the gradient with
respect to the 2-D means in pixels, averaged over the iterations in which each Gaussian was visible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from lift_core.cameras import quat_wxyz_to_rotmat
from lift_core.config import DensificationSettings
from lift_core.splatting.gaussians import PARAMS, Gaussians


@dataclass
class DensifyStats:
    grad_sum: torch.Tensor   # [N]
    count: torch.Tensor      # [N]
    max_radius: torch.Tensor  # [N]

    @classmethod
    def zeros(cls, n: int, device: torch.device | str = "cpu") -> "DensifyStats":
        return cls(*(torch.zeros(n, device=device) for _ in range(3)))

    def to(self, device: torch.device | str) -> "DensifyStats":
        return DensifyStats(self.grad_sum.to(device), self.count.to(device), self.max_radius.to(device))

    def accumulate(self, means2d_grad: torch.Tensor, radii: torch.Tensor) -> None:
        """Add one iteration's gradients [N, 2] for the Gaussians it saw (radii [N] > 0)."""
        seen = radii > 0
        self.grad_sum[seen] += means2d_grad[seen].norm(dim=-1)
        self.count[seen] += 1
        self.max_radius[seen] = torch.maximum(self.max_radius[seen], radii[seen].to(self.max_radius.dtype))


def densify_and_prune(g: Gaussians, stats: DensifyStats, settings: DensificationSettings, scene_extent: float,
                      prune_large: bool, generator: torch.Generator | None = None) -> tuple[Gaussians, torch.Tensor]:
    """Return (new Gaussians, source [N'] int: the old index each new Gaussian continues, -1 for a new one).

    Cloned Gaussians are copies (the copy is new); a split Gaussian is replaced by `split_into` new ones sampled from
    it with scales divided by 0.8 * split_into; pruning removes opacity < min_opacity and, when `prune_large`, screen
    radius > max_screen_radius or world scale > 0.1 * scene_extent.
    """
    with torch.no_grad():
        grad = stats.grad_sum / stats.count.clamp_min(1)
        big_grad = grad >= settings.grad_threshold
        largest = g.scales.max(dim=-1).values
        small = largest <= settings.percent_dense * scene_extent
        clone = big_grad & small
        split = big_grad & ~small
        n_split = int(split.sum())
        k = settings.split_into
        # split: sample k new centres from each Gaussian's own distribution
        std = g.scales[split].repeat(k, 1)
        samples = torch.randn(std.shape, generator=generator).to(std) * std     # drawn on the CPU: same on any device
        R = quat_wxyz_to_rotmat(g.quats[split]).repeat(k, 1, 1)
        new_means = torch.einsum("nij,nj->ni", R, samples) + g.means[split].repeat(k, 1)
        split_new = {
            "means": new_means,
            "quats": g.quats[split].repeat(k, 1),
            "log_scales": torch.log(g.scales[split] / (0.8 * k)).repeat(k, 1),
            "opacity_logits": g.opacity_logits[split].repeat(k),
            "sh": g.sh[split].repeat(k, 1, 1),
        }
        keep = ~split
        prune = g.opacities < settings.min_opacity
        if prune_large:
            prune |= (stats.max_radius > settings.max_screen_radius) | (largest > 0.1 * scene_extent)
        keep &= ~prune
        keep_clone = clone & keep
        old = torch.arange(len(g), device=g.means.device)
        parts = {name: [getattr(g, name)[keep], getattr(g, name)[keep_clone], split_new[name]] for name in PARAMS}
        new = torch.full((int(keep_clone.sum()) + n_split * k,), -1, device=old.device)
        source = torch.cat([old[keep], new])
        out = Gaussians(*(torch.cat(parts[name]) for name in PARAMS), sh_degree=g.sh_degree)
    return out, source


def reset_opacity(g: Gaussians, value: float) -> None:
    """Clamp every opacity to at most `value` (3DGS's periodic reset), in place."""
    with torch.no_grad():
        g.opacity_logits.clamp_(max=math.log(value / (1.0 - value)))


def remap_adam_state(optimizer: torch.optim.Optimizer, old_params: list[torch.Tensor], new_params: list[torch.Tensor],
                     source: torch.Tensor) -> None:
    """Move Adam's moments from old to new parameter tensors: continued Gaussians keep theirs, new ones start at 0."""
    for group in optimizer.param_groups:
        for i, p in enumerate(group["params"]):
            for old, new in zip(old_params, new_params):
                if p is old:
                    state = optimizer.state.pop(old, None)
                    group["params"][i] = new
                    if state:
                        fresh = {}
                        for key, value in state.items():
                            if torch.is_tensor(value) and value.shape[:1] == old.shape[:1]:
                                moved = torch.zeros_like(new)
                                kept = source >= 0
                                moved[kept] = value[source[kept]]
                                fresh[key] = moved
                            else:
                                fresh[key] = value
                        optimizer.state[new] = fresh
