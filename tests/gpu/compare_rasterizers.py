"""gsplat (CUDA) against this project's torch tile rasterizer on a GPU (not part of the test suite; needs the `cuda`
extra and a CUDA device):

  python tests/gpu/compare_rasterizers.py [--n 20000] [--size 256]

Renders the standard benchmark scene (lift_core.splatting.benchmark) with gsplat on the GPU and with the torch tile
rasterizer on the CPU (its tested home) and prints one JSON line: the largest absolute differences of RGB, alpha and expected depth, of each parameter's gradient (loss = MSE
against a random target + 1e-3 x mean depth) relative to its largest magnitude, and both backends' forward + backward
times. gsplat uses 16-pixel tiles and float32 CUDA kernels: agreement to about 1e-4 on images is expected, not 1e-14.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from lift_core.splatting.benchmark import benchmark_scene
from lift_core.splatting.rasterize import rasterize


def run(backend: str, device: str, params, viewmat, K, size: int, target: torch.Tensor):
    """Forward + backward on `device`; returns (output, gradients, seconds), all moved to the CPU."""
    params = [p.detach().to(device).requires_grad_(True) for p in params]
    viewmat, K, target = viewmat.to(device), K.to(device), target.to(device)
    torch.cuda.synchronize()
    start = time.perf_counter()
    out = rasterize(*params, viewmat, K, size, size, torch.ones(3, device=device), backend=backend)
    loss = ((out.rgb - target) ** 2).mean() + 1e-3 * out.depth.mean()
    loss.backward()
    torch.cuda.synchronize()
    seconds = time.perf_counter() - start
    images = {k: getattr(out, k).detach().cpu() for k in ("rgb", "alpha", "depth")}
    return images, [p.grad.cpu() for p in params], seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20000)
    parser.add_argument("--size", type=int, default=256)
    args = parser.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("no CUDA device: this script compares the rasterizers on a GPU")
    params, viewmat, K, target = benchmark_scene(args.n, args.size)
    scene = (params, viewmat, K, args.size, target)
    run("gsplat", "cuda", *scene)                                  # warm-up: gsplat compiles its kernels once
    ref, ref_grads, t_torch = run("torch", "cpu", *scene)
    out, grads, t_gsplat = run("gsplat", "cuda", *scene)
    names = ["means", "quats", "scales", "opacities", "colors"]
    row = {"n": args.n, "size": args.size,
           **{f"max_abs_{k}": float((out[k] - ref[k]).abs().max()) for k in ("rgb", "alpha", "depth")},
           **{f"grad_rel_{n}": float((g - r).abs().max() / r.abs().max().clamp_min(1e-12))
              for n, g, r in zip(names, grads, ref_grads)},
           "seconds_torch_cpu": round(t_torch, 4), "seconds_gsplat_gpu": round(t_gsplat, 4)}
    print(json.dumps(row))


if __name__ == "__main__":
    main()
