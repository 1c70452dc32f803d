"""Distortion-aware 3D Gaussian splatting: the rasterizer (a CPU tile backend, its dense reference, gsplat on CUDA),
rendering a camera, the Gaussian model and its files, densification, the distortion field, the losses and the
trainer (docs/splatting.md)."""
