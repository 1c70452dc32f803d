"""The distortion field: per-frame offsets of the canonical Gaussians, from K-Planes over (x, y, z, t_i, t_j).

Each plane is a learned 2-D feature grid over two of the five axes; a point's feature at one scale is the product of its
bilinearly sampled features on every plane, features are concatenated across the spatial scales, and a tiny MLP with
three heads gives offsets of position, rotation (added to the quaternion) and log-scale. Stamp-axis planes start at 1
(the product then ignores the stamp) and the heads' last layers at 0, so training starts at the canonical scene.
Coordinates: xyz normalised to [-1, 1] by the box of the initial points; stamps are already in [-1, 1].

The field runs on chunks of Gaussians (`_Chunked`, activation checkpointing written out): the forward keeps no
activations and writes each chunk's offsets into one tensor; the backward recomputes each chunk's forward and adds
its gradients into one tensor per input. A training step so holds the offsets and one chunk's activations, not the
features, products and MLP layers of every Gaussian at every stamp: at the paper's scale (818k Gaussians, three
stamps a step) those were about 13 GB (docs/performance.md, "The paper's scale on the CPU"). Two rules keep glibc's
allocator from mapping fresh pages or growing the resident set: a chunk's widest activation (the heads' hidden
layers, one row per point and stamp) takes at most CHUNK_BYTES, since blocks over 32 MiB are mapped afresh and
returned on every free (page faults: about 30 % of the field's time at the paper's settings); and nothing a chunk
allocates outlives it, so the next chunk reuses its blocks (per-chunk outputs kept between the freed blocks pinned
them, and the process grew by gigabytes a step).

The planes of one scale that share a shape and their samples' count (the spatial ones; the stamp ones) are sampled
in one `grid_sample` call, as a batch (its CPU kernels divide their work over the batch); the features keep that
[planes, features, points] layout while the planes' samples are multiplied, and are laid out point by point once,
for the MLP. The three heads run as two products: their first layers side by side, their last layers as one block
diagonal (a product with three outputs reads its whole input as one with ten does).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from lift_core.config import DistortionFieldSettings

CHUNK_BYTES = 30 << 20      # a checkpointed chunk's widest activation, under glibc's 32 MiB (module docstring)
HEADS = (("position", 3), ("rotation", 4), ("log_scale", 3))

SPATIAL_PLANES = (("x", "y"), ("x", "z"), ("y", "z"))
STAMP_PLANES = (("x", "t_i"), ("y", "t_i"), ("z", "t_i"), ("x", "t_j"), ("y", "t_j"), ("z", "t_j"))


def plane_layout(layout: str) -> tuple[tuple[str, str], ...]:
    """The planes of a layout: the paper's 9, or the published code's 10 (with t_i-t_j)."""
    planes = SPATIAL_PLANES + STAMP_PLANES
    return planes + (("t_i", "t_j"),) if layout == "published" else planes


def _on_stamp(a: str, b: str) -> bool:
    return a.startswith("t") or b.startswith("t")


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
                if _on_stamp(a, b):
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
            for name, dim in HEADS
        })
        for head in self.heads.values():
            torch.nn.init.zeros_(head[-1].weight)
            torch.nn.init.zeros_(head[-1].bias)
        # per scale: the planes sampled in one call (same grid shape, and all on a stamp axis or none), by index
        self.groups = []
        for grids in self.grids:
            groups: dict[tuple, list[int]] = {}
            for k, ((a, b), grid) in enumerate(zip(self.planes, grids)):
                groups.setdefault((_on_stamp(a, b), tuple(grid.shape)), []).append(k)
            self.groups.append(list(groups.values()))

    def chunk_size(self, stamps: int, itemsize: int) -> int:
        """Gaussians per checkpointed chunk at `stamps` stamps: the heads' hidden layers ([points x stamps, 3 x
        hidden] of `itemsize` bytes) within CHUNK_BYTES."""
        return max(1, CHUNK_BYTES // (stamps * len(HEADS) * self.settings.hidden * itemsize))

    def features(self, means: torch.Tensor, stamps: torch.Tensor) -> torch.Tensor:
        """K-Planes features of points means [N, 3] at one frame stamp [2] ([N, F * scales]) or at several [S, 2]
        ([S, N, F * scales])."""
        single = stamps.dim() == 1
        f = self._features(self._weights(), means, stamps.to(means.dtype).reshape(-1, 2)).permute(1, 2, 0)
        return f[0] if single else f

    def _weights(self) -> list[torch.Tensor]:
        """What the offsets read, laid out as they are read: each scale's groups of planes [planes, F, H, W] (scale
        by scale), then the trunk's weight and bias, the heads' first layers side by side (weight, bias) and their
        last layers as one block-diagonal layer (weight, bias). Built once a call of the field, from its parameters."""
        planes = [torch.cat([grids[k] for k in group]) if len(group) > 1 else grids[group[0]]
                  for grids, groups in zip(self.grids, self.groups) for group in groups]
        heads = list(self.heads.values())
        return planes + [self.trunk[0].weight, self.trunk[0].bias,
                         torch.cat([head[0].weight for head in heads]), torch.cat([head[0].bias for head in heads]),
                         torch.block_diag(*(head[2].weight for head in heads)),
                         torch.cat([head[2].bias for head in heads])]

    def _features(self, weights: list[torch.Tensor], means: torch.Tensor, stamps: torch.Tensor) -> torch.Tensor:
        """Features [F * scales, S, N] of means [N, 3] at stamps [S, 2] from the planes of `weights` (`_weights`):
        the spatial planes sampled once for all the stamps, each group of planes in one call, the samples [planes,
        F, S or 1, N] multiplied in that layout."""
        S, N = len(stamps), len(means)
        xyz = 2.0 * (means - self.aabb[0]) / (self.aabb[1] - self.aabb[0]).clamp_min(1e-8) - 1.0
        axes = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "t_i": stamps[:, :1], "t_j": stamps[:, 1:]}
        out, planes = [], iter(weights)
        for groups in self.groups:
            f = 1.0
            for group, grid in zip(groups, planes):
                rows = S if _on_stamp(*self.planes[group[0]]) else 1
                uv = torch.stack([torch.stack([axes[a].expand(rows, N), axes[b].expand(rows, N)], -1)
                                  for a, b in (self.planes[k] for k in group)])                 # [planes, rows, N, 2]
                sampled = F.grid_sample(grid, uv.reshape(len(group), rows * N, 1, 2), mode="bilinear",
                                        padding_mode="border", align_corners=True)
                for plane in sampled.reshape(len(group), grid.shape[1], rows, N):
                    f = f * plane                                                           # [F, S or 1, N]
            out.append(f.expand(-1, S, N))
        return torch.cat(out, 0)

    def _offsets(self, weights: list[torch.Tensor], means: torch.Tensor, stamps: torch.Tensor) -> torch.Tensor:
        """The offsets [S, N, 10] (position 3, rotation 4, log_scale 3) of means [N, 3] at stamps [S, 2] with
        `weights` (`_weights`): the MLP on the features laid out point by point (one copy of them; a points-major
        product runs about twice as fast as one over the points axis on the CPU), the heads as two products."""
        f = self._features(weights, means, stamps)
        S, N = f.shape[1:]
        w0, b0, w1, b1, w2, b2 = weights[-6:]
        h = F.linear(f.permute(1, 2, 0).reshape(S * N, len(f)), w0, b0).relu_()
        return F.linear(F.linear(h, w1, b1).relu_(), w2, b2).reshape(S, N, -1)

    def forward(self, means: torch.Tensor, stamps: torch.Tensor) -> dict[str, torch.Tensor]:
        """Offsets {"position", "rotation", "log_scale"} of Gaussians means [N, 3] at one frame stamp [2] ([N, 3],
        [N, 4], [N, 3]) or at several [S, 2] ([S, N, ...]); with `input_anchored`, minus those at the input stamp
        (0, 0)."""
        several = stamps.to(means.dtype).reshape(-1, 2)
        anchored = self.settings.input_anchored
        if anchored:
            several = torch.cat([several, means.new_zeros(1, 2)])
        size = self.chunk_size(len(several), means.element_size())
        if torch.is_grad_enabled():
            if stamps.requires_grad:
                raise ValueError("DistortionField: the stamps are data and get no gradient; pass stamps.detach()")
            every = _Chunked.apply(self, size, means, several, *self._weights())
        else:
            every = _chunked_offsets(self, self._weights(), size, means, several)
        if anchored:
            every = every[:-1] - every[-1:]
        offsets = dict(zip((name for name, _ in HEADS), every.split([d for _, d in HEADS], -1)))
        return {name: o.reshape(*stamps.shape[:-1], *o.shape[1:]) for name, o in offsets.items()}

    def regularisers(self) -> dict[str, torch.Tensor]:
        """Named plane regularisers: total variation of the spatial planes, smoothness (second difference) along the
        stamp axis of the stamp planes (frames next to each other distort alike)."""
        tv = 0.0
        smooth = 0.0
        for grids in self.grids:
            for (a, b), grid in zip(self.planes, grids):
                if _on_stamp(a, b):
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


def _chunked_offsets(field: DistortionField, weights: list[torch.Tensor], size: int, means: torch.Tensor,
                     stamps: torch.Tensor) -> torch.Tensor:
    """The offsets [S, N, 10] of `means` at `stamps`, `size` Gaussians at a time, written into one tensor."""
    out = means.new_empty(len(stamps), len(means), sum(d for _, d in HEADS))
    for start in range(0, len(means), size):
        out[:, start:start + size] = field._offsets(weights, means[start:start + size], stamps)
    return out


class _Chunked(torch.autograd.Function):
    """(means, stamps, the field's weights as `_weights` lays them out) -> offsets [S, N, 10], chunk by chunk
    (activation checkpointing): the forward keeps no activations, the backward recomputes each chunk's forward and
    adds its gradients into one tensor per input, chunk after chunk (the same sums in the same order for any thread
    count); autograd takes the weights' gradients back to the parameters once. Every block a chunk allocates is freed
    before the next chunk starts, so the chunks reuse the allocator's blocks (module docstring); the stamps get no
    gradient."""

    @staticmethod
    def forward(ctx, field, size, means, stamps, *weights):
        ctx.field, ctx.size = field, size
        ctx.save_for_backward(means, stamps, *weights)
        return _chunked_offsets(field, list(weights), size, means, stamps)

    @staticmethod
    def backward(ctx, grad):
        means, stamps, *weights = ctx.saved_tensors
        wanted = [ctx.needs_input_grad[4 + k] for k in range(len(weights))]
        leaves = [w.detach().requires_grad_(want) for w, want in zip(weights, wanted)]
        d_means = torch.zeros_like(means) if ctx.needs_input_grad[2] else None
        d_weights = [torch.zeros_like(w) if want else None for w, want in zip(weights, wanted)]
        for start in range(0, len(means), ctx.size):
            with torch.enable_grad():
                chunk = means[start:start + ctx.size].detach().requires_grad_(d_means is not None)
                offsets = ctx.field._offsets(leaves, chunk, stamps)
                inputs = [chunk] * (d_means is not None) + [w for w, want in zip(leaves, wanted) if want]
                grads = list(torch.autograd.grad(offsets, inputs, grad[:, start:start + ctx.size], allow_unused=True))
            if d_means is not None:
                d_means[start:start + ctx.size] = grads.pop(0)
            for total, g in zip((t for t in d_weights if t is not None), grads):
                if g is not None:
                    total += g
        return None, None, d_means, None, *d_weights
