"""The `lift` and `benchmark` deployments end to end on a real Prefect server (SQLite, 127.0.0.1) with a process
worker: registered from prefect.yaml by `prefect deploy`, run by `prefect deployment run --watch`; server and worker
stopped by pid."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import yaml

from lift_core.config import RenderSettings, SceneSettings, TrajectorySettings
from lift_core.evaluation.datasets import write_scene_folder

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parent.parent
PREFECT = str(Path(sys.executable).parent / "prefect")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_healthy(url: str, server: subprocess.Popen, seconds: float = 180) -> None:
    deadline = time.time() + seconds
    while time.time() < deadline:
        assert server.poll() is None, "prefect server exited during start-up"
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=2) as response:
                if response.status == 200:
                    return
        except OSError:
            time.sleep(1)
    raise AssertionError(f"prefect server at {url} not healthy after {seconds} s")


def stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()


def test_lift_and_benchmark_deployments_run_to_completion_on_a_server_with_a_process_worker(tmp_path, photo):
    port = free_port()
    api = f"http://127.0.0.1:{port}/api"
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "home"), "PREFECT_API_URL": api, "LIFT3D_REPO": str(REPO),
           "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "PREFECT_LOGGING_LEVEL": "WARNING",
           "PREFECT_WORKER_QUERY_SECONDS": "2"}                  # the worker polls for scheduled runs every 2 s
    started = []

    def start(*args):
        started.append(subprocess.Popen([PREFECT, *args], cwd=REPO, env=env, start_new_session=True,
                                        stdout=open(tmp_path / f"{args[0]}.log", "w"), stderr=subprocess.STDOUT))
        return started[-1]

    def cli(*args, timeout=120):
        done = subprocess.run([PREFECT, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
        return done.stdout

    try:
        server = start("server", "start", "--host", "127.0.0.1", "--port", str(port))
        wait_healthy(api, server)
        pool = yaml.safe_load((REPO / "prefect.yaml").read_text())["deployments"][0]["work_pool"]["name"]
        cli("work-pool", "create", pool, "--type", "process")
        cli("--no-prompt", "deploy", "--name", "lift")
        start("worker", "start", "--pool", pool)
        out = tmp_path / "run"
        quick = ["training.vanilla_iterations=5", "training.distortion_iterations=5"]    # runs, not quality
        params = {"image": str(photo), "options": {"config": "tiny", "set": quick, "workspace": str(tmp_path / "ws"),
                                                   "out": str(out)}}
        cli("deployment", "run", "lift/lift", "--params", json.dumps(params), "--watch", "--watch-interval", "1",
            "--watch-timeout", "600", timeout=660)
        report = json.loads((out / "report.json").read_text())
        assert {row["state"] for row in report["stages"]} == {"Completed"}
        assert (out / "gaussians.ply").stat().st_size > 0 and report["config"] == "tiny"

        # the benchmark deployment: one synthetic scene, two ground-truth views, a few refinement steps
        write_scene_folder(tmp_path / "data" / "s0", SceneSettings(seed=0), TrajectorySettings.model_validate("tiny"),
                           RenderSettings(width=48, height=48))
        cli("--no-prompt", "deploy", "--name", "benchmark")
        results = tmp_path / "bench"
        params = {"dataset": "synthetic", "root": str(tmp_path / "data"),
                  "options": {"config": "tiny", "set": ["evaluation.refine_iterations=5", "evaluation.gt_views=2"],
                              "workspace": str(tmp_path / "ws"), "out": str(results)}}
        cli("deployment", "run", "benchmark/benchmark", "--params", json.dumps(params), "--watch", "--watch-interval", "1",
            "--watch-timeout", "600", timeout=660)
        rows = pq.read_table(results / "results.parquet").to_pylist()
        assert [(r["scene"], r["status"]) for r in rows] == [("s0", "ok")] and rows[0]["psnr"] > 10
    finally:
        for process in reversed(started):
            stop(process)
    assert all(p.poll() is not None for p in started)
