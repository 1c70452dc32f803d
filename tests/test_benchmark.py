"""The benchmark flow end to end on two synthetic scenes (`lift3d evaluate --dataset synthetic`): stopped by SIGTERM
in the second scene (leaving no process behind) and re-run, it runs only the unfinished scene; a broken scene becomes
a failed row and the others go on; results.parquet keeps one row per scene."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import pyarrow.parquet as pq
import pytest

from tests.processes import assert_none_left, wait_for
from tests.small_benchmark import cli_settings, write_scene

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parent.parent


def evaluate(root, ws, out, env, *extra, stderr=subprocess.PIPE):
    return subprocess.Popen([sys.executable, "-m", "flows.cli", "evaluate", "--dataset", "synthetic", "--root",
                             str(root), "--workspace", str(ws), "--out", str(out), "--json", *cli_settings(), *extra],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=stderr, text=True,
                            start_new_session=True)


def finish(proc) -> tuple[int, list[dict]]:
    stdout, stderr = proc.communicate(timeout=900)
    lines = [json.loads(line) for line in stdout.strip().splitlines()]
    assert lines, stderr[-3000:]
    return proc.returncode, lines


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    for seed in range(2):
        write_scene(root, seed)
    return root


def test_sigterm_mid_scene_stops_the_benchmark_and_the_rerun_runs_only_the_unfinished_scenes(dataset, tmp_path,
                                                                                             child_env, own_server_env):
    """SIGTERM to `lift3d evaluate` (threads, a temporary Prefect server of its own) while the second scene lifts:
    exit 143 within 15 s, {"status": "stopped"}, the first scene's row in results.parquet and none for the stopped
    one, and no process left behind. The re-run runs only the unfinished scene, gives a broken scene a failed row
    while the others go on, and skips a folder that holds no scene. (A benchmark killed by SIGKILL resumes the same
    way from the stage records: tests/test_dask.py kills a worker mid-scene; tests/test_processes.py, the SIGKILLed
    command's server.)"""
    ws, out = tmp_path / "ws", tmp_path / "out"
    env, home = own_server_env()
    errors = tmp_path / "stderr.txt"
    with open(errors, "w") as stderr:
        proc = evaluate(dataset, ws, out, env, stderr=stderr)
        # Stop once the first scene's row is recorded and the second scene's lift has committed its first stage
        # (stages inside a scene are durable as they finish, not only when the scene does).
        wait_for(lambda: len(list((ws / "results").glob("scene-*"))) == 1
                 and len(list((ws / "results").glob("input-*"))) == 2
                 and "clips: " in errors.read_text().split("refinement: ")[-1], 600, proc,
                 "the first scene's row and the second scene's clips")
        sent = time.monotonic()
        os.kill(proc.pid, signal.SIGTERM)
        stdout, _ = proc.communicate(timeout=120)
        seconds = time.monotonic() - sent
    assert seconds < 15, f"exited {seconds:.1f} s after the signal"
    assert proc.returncode == 143, errors.read_text()[-3000:]
    assert json.loads(stdout.strip().splitlines()[-1])["status"] == "stopped"
    assert "SIGTERM received" in errors.read_text()
    rows = pq.read_table(out / "results.parquet").to_pylist()
    assert [(r["scene"], r["status"]) for r in rows] == [("scene0", "ok")]
    assert not list((out / "scenes").glob("scene1/lift3d-*/row.json"))             # stopped, not failed
    assert_none_left(home)

    # The re-run also meets a third scene with a missing image (a failed row naming the file, exit code 1) and a
    # folder that holds no scene (skipped, and said so).
    write_scene(dataset, 5).rename(dataset / "broken")
    (dataset / "broken" / "images" / "0004.png").unlink()
    (dataset / "notes").mkdir()
    code, lines = finish(evaluate(dataset, ws, out, child_env))
    rows, summary = lines[:-1], lines[-1]
    assert code == 1 and summary["scenes"] == 3 and summary["failed"] == 1
    assert summary["skipped_folders"] == ["notes"]
    broken = next(r for r in rows if r["scene"] == "broken")
    assert broken["status"] == "failed" and "0004.png" in broken["error"]
    rows = [r for r in rows if r["scene"] != "broken"]
    assert [r["scene"] for r in rows] == ["scene0", "scene1"]
    assert [r["state"] for r in rows] == ["Cached", "Completed"]
    for row in rows:
        assert row["status"] == "ok" and row["input_view"] and len(row["gt_views"]) == 2
        assert row["scale_source"] == "depth" and row["scale"] > 0
        for view in row["views"]:          # the best pose is kept: refinement never raises the error
            assert view["l1"] <= view["l1_before"] + 1e-6
        assert 10 < row["psnr"] < 60 and 0 < row["ssim"] <= 1
    table = pq.read_table(out / "results.parquet")
    assert table.num_rows == 3 and sorted(table.column("scene").to_pylist()) == ["broken", "scene0", "scene1"]
    assert summary["psnr"] == pytest.approx(sum(r["psnr"] for r in rows) / 2, abs=1e-3)
    assert "| synthetic | lift3d | 3 |" in (out / "summary.md").read_text()      # scenes counted, failed ones too
    page = (out / "summary.html").read_text()          # each scene's input | ground truth | render, embedded
    assert page.count('src="data:image/png;base64,') == 2
    ok = next(r for r in rows if r["scene"] == "scene1")
    comparison = cv2.imread(str(out / "scenes" / "scene1" / f"lift3d-{ok['experiment']}" / "comparison.png"))
    assert comparison.shape == (48, 3 * 64, 3) and comparison[:, 128:].std() > 5      # a rendered third, not blank
