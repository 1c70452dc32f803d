# DL3DV: the paper does not publish its scene list. An empty list evaluates every scene folder in the root, e.g. the
# 140 scenes of DL3DV-Benchmark (nerfstudio folders with transforms.json). See docs/evaluation.md.
dataset: dl3dv
scenes: []
