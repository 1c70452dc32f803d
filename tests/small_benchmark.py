"""Three small synthetic scenes and the settings that evaluate each in seconds: what the Dask and work-pool tests
run, and the reference rows they compare with (the same benchmark in the test process, `small_benchmark` in
conftest)."""

from __future__ import annotations

from pathlib import Path

import pytest

from lift_core.config import RenderSettings, SceneSettings, TrajectorySettings
from lift_core.evaluation.datasets import write_scene_folder

CONFIG = "tiny"
# Every stage runs, each at the fewest steps that still exercise it (runs, not quality: a scene is about 15 pipeline
# stages whose fixed Prefect costs dominate).
SETTINGS = ["evaluation.refine_iterations=3", "evaluation.gt_views=2", "input.width=64", "input.height=48",
            "training.vanilla_iterations=6", "training.distortion_iterations=3", "alignment.iterations=5"]
SCORES = ("psnr", "ssim", "lpips", "l1", "psnr_before", "ssim_before", "lpips_before", "scale")
SAME = ("input_view", "gt_views", "gaussians", "resolution")


def cli_settings() -> list[str]:
    """The settings as `lift3d evaluate` arguments."""
    return ["--config", CONFIG, *[arg for setting in SETTINGS for arg in ("--set", setting)]]


def write_scene(root: Path, seed: int) -> Path:
    folder = root / f"scene{seed}"
    write_scene_folder(folder, SceneSettings(seed=seed), TrajectorySettings.model_validate("tiny"),
                       RenderSettings(width=48, height=48))
    return folder


def assert_same_scores(rows: list[dict], reference: list[dict]) -> None:
    """Each scene's scores equal the reference run's (same scenes, same settings, wherever they ran)."""
    by_scene = {r["scene"]: r for r in reference}
    assert sorted(r["scene"] for r in rows) == sorted(by_scene)
    for row in rows:
        expected = by_scene[row["scene"]]
        assert row["status"] == expected["status"] == "ok", row.get("error")
        for key in SCORES:
            assert row[key] == pytest.approx(expected[key], rel=1e-6, abs=1e-9), (row["scene"], key)
        assert [row[key] for key in SAME] == [expected[key] for key in SAME], row["scene"]
