# Tanks and Temples: the eight scenes CF-3DGS and InstantSplat evaluate (COLMAP folders: images/ + sparse/0).
# The paper does not list its scenes; this is the common pose-free 3DGS set. See docs/evaluation.md.
dataset: tnt
scenes: [Ballroom, Barn, Church, Family, Francis, Horse, Ignatius, Museum]
