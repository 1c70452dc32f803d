"""`lift3d evaluate --dask ADDRESS` on a real `distributed.LocalCluster` (two worker processes of one thread each on
127.0.0.1): two scenes run on both workers with the scores of the run in one process, and a worker killed by pid in
the middle of a third scene leaves a benchmark whose re-run computes only that scene's unfinished stages, to the
scores of a run that was never killed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from tasks.accelerator import machine_cores
from tests.processes import wait_for
from tests.small_benchmark import assert_same_scores, cli_settings, write_scene

pytestmark = pytest.mark.slow
distributed = pytest.importorskip("distributed", reason="the test extra installs distributed")
REPO = Path(__file__).resolve().parent.parent
# The lift report's stage rows, by the report's key names (<workspace>/results/<key> is the stage's cache record).
STAGE_OF_KEY = {"input": "input", "mono": "depth", "matches": "matching", "registration": "alignment",
                "calibrated": "calibration", "gaussians": "training", "video": "video", "export": "export"}


@pytest.fixture(scope="module")
def cluster():
    import dask

    # A killed worker's scene fails at once (Dask's default reschedules it up to 3 times: the same resume, inside
    # the run), and a worker holds only the scene it runs, so the kill hits exactly one scene.
    with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                          "distributed.scheduler.worker-saturation": 1.0}):
        with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                      dashboard_address=":0") as local, distributed.Client(local) as client:
            yield local.scheduler_address, client


def evaluate(root, ws, out, env, address, *extra: str):
    return subprocess.Popen([sys.executable, "-m", "flows.cli", "evaluate", "--dataset", "synthetic", "--root",
                             str(root), "--workspace", str(ws), "--out", str(out), "--json", "--dask", address,
                             *cli_settings(), *extra], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)


def finish(proc) -> tuple[int, list[dict], dict]:
    stdout, stderr = proc.communicate(timeout=600)
    lines = [json.loads(line) for line in stdout.strip().splitlines()]
    assert lines, stderr[-3000:]
    return proc.returncode, lines[:-1], lines[-1]


def records(ws: Path) -> set[str]:
    return {p.name for p in (ws / "results").iterdir()}


def test_scenes_run_on_the_cluster_and_a_killed_worker_leaves_only_its_unfinished_stages(
        cluster, small_benchmark, tmp_path, child_env):
    address, client = cluster
    root, local_rows, _ = small_benchmark
    data, ws, out = tmp_path / "data", tmp_path / "ws", tmp_path / "out"
    data.mkdir()
    for name in ("scene0", "scene1"):
        os.symlink(root / name, data / name)

    code, rows, summary = finish(evaluate(data, ws, out, child_env, address))
    assert code == 0 and summary["scenes"] == 2 and summary["failed"] == 0
    workers = set(client.scheduler_info()["workers"])
    assert {r["worker"] for r in rows} == workers and len(workers) == 2      # both workers took scenes
    assert {r["threads"] for r in rows} == {max(1, machine_cores() // 2)}     # two one-thread workers on one host
    assert_same_scores(rows, [r for r in local_rows if r["scene"] in ("scene0", "scene1")])
    table = pq.read_table(out / "results.parquet").to_pylist()
    assert {r["scene"]: r["worker"] for r in table} == {r["scene"]: r["worker"] for r in rows}

    # The third scene; its worker is killed by pid once the scene has finished matching (mid-scene).
    os.symlink(root / "scene2", data / "scene2")
    before = records(ws)
    proc = evaluate(data, ws, out, child_env, address)
    wait_for(lambda: any(n.startswith("pointmaps-") for n in records(ws) - before), 300, proc,
             "the new scene's matching")
    busy = [w for w, keys in client.processing().items() if keys]
    assert len(busy) == 1                         # only the new scene runs: the others are cached
    pid = client.run(os.getpid, workers=busy)[busy[0]]
    os.kill(pid, signal.SIGKILL)
    code, rows, summary = finish(proc)
    assert code == 1 and summary["failed"] == 1
    killed = next(r for r in rows if r["status"] == "failed")
    assert killed["scene"] == "scene2" and "KilledWorker" in killed["error"]
    assert all(r["state"] == "Cached" for r in rows if r["scene"] != "scene2")
    assert not list((out / "scenes").glob("scene2/lift3d-*/row.json"))

    finished = records(ws)            # what the killed worker had committed
    code, rows, summary = finish(evaluate(data, ws, out, child_env, address))
    assert code == 0 and summary["failed"] == 0 and summary["scenes"] == 3
    assert [r["state"] for r in sorted(rows, key=lambda r: r["scene"])] == ["Cached"] * 2 + ["Completed"]
    assert_same_scores(rows, local_rows)          # the resumed scene scores as a run that was never killed
    resumed = next(r for r in rows if r["scene"] == "scene2")
    report = json.loads((out / "scenes" / "scene2" / f"lift3d-{resumed['experiment']}" / "lift" / "report.json")
                        .read_text())
    states = {row["stage"]: row["state"] for row in report["stages"]}
    expected = {STAGE_OF_KEY[name]: "Cached" if key in finished else "Completed"
                for name, key in report["keys"].items()}
    assert {stage: states[stage] for stage in expected} == expected
    assert expected["input"] == expected["matching"] == "Cached" and expected["export"] == "Completed"


def test_sigterm_stops_the_scenes_running_on_the_cluster_within_seconds(cluster, tmp_path, child_env):
    """SIGTERM to `lift3d evaluate --dask` while both workers lift a scene: the benchmark touches its stop file in the
    shared workspace, the scenes on the workers stop at their next training step, the command exits 143 within 15 s
    with {"status": "stopped"}, and the workers then compute nothing."""
    import time

    address, client = cluster
    data, ws, out = tmp_path / "data", tmp_path / "ws", tmp_path / "out"
    for seed in (11, 12):
        write_scene(data, seed)
    # Training long enough (about 2000 steps at 10 a second) that neither scene can reach its export before the stop,
    # however far apart the two workers started (one may be a worker restarted by the test above, importing anew).
    proc = evaluate(data, ws, out, child_env, address, "--set", "training.vanilla_iterations=2000")
    wait_for(lambda: len(list((ws / "results").glob("input-*"))) == 2, 300, proc, "both scenes' first stage")
    assert not list((ws / "results").glob("gaussians-*"))    # both still before the end of training
    sent = time.monotonic()
    os.kill(proc.pid, signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    seconds = time.monotonic() - sent
    assert seconds < 15, f"exited {seconds:.1f} s after the signal"
    assert proc.returncode == 143, stderr[-3000:]
    assert json.loads(stdout.strip().splitlines()[-1])["status"] == "stopped"
    assert list((ws / "stops").glob("*.stop"))
    # Dask cannot stop a running task's thread, and its scheduler forgets a cancelled task: the proof that the lifts
    # stopped is that the workers stopped computing. A training loop would take about a core each: 2 s of CPU in 2 s.
    # A worker may still be finishing the step it stopped after; a loop that did not stop is busy in every window.
    for _ in range(3):
        before = client.run(time.process_time)
        time.sleep(2)
        busy = {w: t - before[w] for w, t in client.run(time.process_time).items()}
        if all(seconds < 0.5 for seconds in busy.values()):
            break
    assert all(seconds < 0.5 for seconds in busy.values()), busy
    assert not list((ws / "results").glob("gaussians-*")) and not list((ws / "results").glob("scene-*"))
    assert not any(client.processing().values())
