"""tests/gpu/real_networks.py, the GPU machine's script, runs every step at tiny size on the CPU, so it is ready when a
GPU is lent (the device has no network: a broken script costs a whole lease). The steps run in one call of the script
(one process, its imports paid once), in the clean environment of the device's shell, each giving its own line."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.upstream import import_upstream, viewcrafter_root

REPO = Path(__file__).resolve().parent.parent
EXPECTED = {
    "motionctrl": {"frames": [4, 64, 128, 3], "weights": "random", "steps": 2},
    "mast3r": {"views": 13, "pairs": 24, "weights": "random"},
    "dust3r": {"views": 13, "pairs": 24, "weights": "random", "pointmap": [96, 128]},
    "viewcrafter": {"frames": [25, 64, 128, 3], "weights": "random", "steps": 2, "model": "ViewCrafter_25"},
    "depth": {"views": 13, "map": [45, 80], "weights": "random"},
    "training": {"iterations": 10, "planned": 10, "device": "cpu"},
}


@pytest.fixture(scope="module")
def rows() -> dict[str, dict]:
    """Each step's JSON line from one `real_networks.py STEP ... --device cpu --tiny` call over every step."""
    import_upstream("dust3r.inference")          # the mast3r, dust3r and depth steps build upstream's networks
    viewcrafter_root()                           # ViewCrafter's pinned code, as its step imports it
    env = {"PATH": "/usr/bin:/bin", "HOME": str(REPO)}
    proc = subprocess.run([sys.executable, str(REPO / "tests" / "gpu" / "real_networks.py"), *EXPECTED, "--device",
                           "cpu", "--tiny"], capture_output=True, text=True, timeout=600, env=env)
    lines = [json.loads(line) for line in proc.stdout.strip().splitlines() if line.startswith("{")]
    assert proc.returncode == 0 and [row["step"] for row in lines] == list(EXPECTED), proc.stderr[-3000:]
    return {row["step"]: row for row in lines}


@pytest.mark.slow
@pytest.mark.upstream
@pytest.mark.parametrize("step", list(EXPECTED))
def test_every_step_of_the_gpu_script_runs_on_a_cpu_at_tiny_size(rows, step):
    row, keys = rows[step], EXPECTED[step]
    assert row["status"] == "ok", row
    assert {k: row[k] for k in keys} == keys
    if step != "training":
        assert row["missing"] and all(name.startswith("LIFT3D_") for name in row["missing"])
    if step in ("motionctrl", "viewcrafter"):
        assert row["mean_abs_change"] > 1               # the clip's last frame is not its anchor
    if step != "training":      # each network against itself in float32 on the CPU: here the same pass, so exact
        assert row["cpu_fp32_max_abs_error"] == 0.0 and row["cpu_fp32_rel_error"] == 0.0
        if step in ("motionctrl", "viewcrafter"):
            assert row["cpu_fp32_latents"] == [16, 16]
        if step == "viewcrafter":
            assert row["dust3r_cpu_fp32_max_abs_error"] == 0.0 and row["dust3r_weights"] == "random"
