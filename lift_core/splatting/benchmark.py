"""Rasterizer benchmark scene and timing (the scene `lift3d bench raster` must use so figures compare).

N random Gaussians: means x, y uniform in [-1.6, 1.6] and z in [3, 5] before an identity camera with f = 1.2 W and the
principal point at the centre; scales log-uniform in [0.01, 0.05]; random quaternions; opacities uniform in
[0.05, 0.95]; RGB colours; white background; loss = MSE against a random target + 1e-3 * mean depth.
"""

from __future__ import annotations

import math
import statistics
import time

import torch

from lift_core.splatting.rasterize import rasterize


def benchmark_scene(n: int, size: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    means = torch.stack([torch.rand(n, generator=g) * 3.2 - 1.6, torch.rand(n, generator=g) * 3.2 - 1.6,
                         torch.rand(n, generator=g) * 2.0 + 3.0], -1)
    scales = torch.exp(torch.rand(n, 3, generator=g) * (math.log(0.05) - math.log(0.01)) + math.log(0.01))
    quats = torch.randn(n, 4, generator=g)
    opacities = torch.rand(n, generator=g) * 0.9 + 0.05
    colors = torch.rand(n, 3, generator=g)
    K = torch.tensor([[1.2 * size, 0.0, size / 2], [0.0, 1.2 * size, size / 2], [0.0, 0.0, 1.0]])
    target = torch.rand(size, size, 3, generator=g)
    return [means, quats, scales, opacities, colors], torch.eye(4), K, target


def benchmark_backends() -> list[str]:
    """The rasterizers `--backend all` times: native (when numba imports), torch, and gsplat with a CUDA GPU (the
    dense reference is left out: its memory grows with Gaussians x pixels)."""
    from lift_core.splatting import native

    return (["native"] if native.available() else []) + ["torch"] + (["gsplat"] if torch.cuda.is_available() else [])


def raster_benchmarks(n: int, size: int, backend: str = "all", repeats: int = 5, seed: int = 0) -> dict:
    """Return {"n", "size", "threads", "repeats", "backends": {name: {"seconds", "fwd_seconds", "bwd_seconds"}}}
    for `backend` or, with "all", every backend of `benchmark_backends`, measured one after another in this run."""
    names = benchmark_backends() if backend == "all" else [backend]
    rows = {name: raster_benchmark(n, size, name, repeats, seed) for name in names}
    return {"n": n, "size": size, "threads": torch.get_num_threads(), "repeats": repeats,
            "backends": {name: {k: row[k] for k in ("seconds", "fwd_seconds", "bwd_seconds")}
                         for name, row in rows.items()}}


def raster_benchmark(n: int, size: int, backend: str = "torch", repeats: int = 5, seed: int = 0) -> dict:
    """Return median forward, backward and total seconds over `repeats` (after one warm-up)."""
    params, viewmat, K, target = benchmark_scene(n, size, seed)
    device = "cuda" if backend == "gsplat" else "cpu"
    params, viewmat, K, target = [p.to(device) for p in params], viewmat.to(device), K.to(device), target.to(device)
    params = [p.requires_grad_(True) for p in params]
    background = torch.ones(3, device=device)
    fwd, bwd = [], []
    for rep in range(repeats + 1):
        for p in params:
            p.grad = None
        t0 = time.perf_counter()
        out = rasterize(*params, viewmat, K, size, size, background, backend=backend)
        t1 = time.perf_counter()
        loss = ((out.rgb - target) ** 2).mean() + 1e-3 * out.depth.mean()
        loss.backward()
        if device == "cuda":
            torch.cuda.synchronize()
        t2 = time.perf_counter()
        if rep > 0:
            fwd.append(t1 - t0)
            bwd.append(t2 - t1)
    return {"n": n, "size": size, "backend": backend,
            "seconds": round(statistics.median(f + b for f, b in zip(fwd, bwd)), 4),
            "fwd_seconds": round(statistics.median(fwd), 4), "bwd_seconds": round(statistics.median(bwd), 4),
            "threads": torch.get_num_threads(), "repeats": repeats}
