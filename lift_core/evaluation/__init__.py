"""Evaluation: dataset readers (LLFF, DL3DV, Tanks and Temples, COLMAP, synthetic), the single-view protocol with
test-pose refinement, metrics and Parquet results, and the benchmarks against ground truth (registration, depth
calibration, splatting on real photographs, the distortion-field ablation)."""
