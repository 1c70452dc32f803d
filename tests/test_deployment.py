"""The deployments end to end on a real Prefect server (SQLite, 127.0.0.1) with two process workers on one work
pool: registered from prefect.yaml by `prefect deploy`, run by `prefect deployment run --watch`; the `benchmark`
deployment fans its scenes out as `evaluate-scene` runs that both workers take; server and workers stopped by pid."""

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

from tests.small_benchmark import CONFIG, SETTINGS, assert_same_scores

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


def api_post(api: str, path: str, body: dict) -> list[dict]:
    request = urllib.request.Request(f"{api}/{path}", data=json.dumps(body).encode(), method="POST",
                                     headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(request, timeout=10) as response:
        return json.loads(response.read())


def test_deployments_run_on_a_server_and_the_benchmark_fans_scenes_out_to_both_workers(tmp_path, photo,
                                                                                        small_benchmark,
                                                                                        own_server_env):
    port = free_port()
    api = f"http://127.0.0.1:{port}/api"
    home_env, _ = own_server_env()                  # a migrated database: the server starts in half the time
    env = {**home_env, "PREFECT_API_URL": api, "LIFT3D_REPO": str(REPO), "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
           "PREFECT_LOGGING_LEVEL": "WARNING",
           "PREFECT_WORKER_QUERY_SECONDS": "2"}                  # a worker polls for scheduled runs every 2 s
    started = []

    def start(*args, log):
        started.append(subprocess.Popen([PREFECT, *args], cwd=REPO, env=env, start_new_session=True,
                                        stdout=open(tmp_path / f"{log}.log", "w"), stderr=subprocess.STDOUT))
        return started[-1]

    def cli(*args, timeout=120):
        done = subprocess.run([PREFECT, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
        return done.stdout

    def run(deployment, params):
        cli("deployment", "run", deployment, "--params", json.dumps(params), "--watch", "--watch-interval", "1",
            "--watch-timeout", "600", timeout=660)

    try:
        server = start("server", "start", "--host", "127.0.0.1", "--port", str(port), log="server")
        wait_healthy(api, server)
        pool = yaml.safe_load((REPO / "prefect.yaml").read_text())["deployments"][0]["work_pool"]["name"]
        cli("work-pool", "create", pool, "--type", "process")
        cli("--no-prompt", "deploy", "--all")
        # Two workers of two runs each: the benchmark's own run takes one slot, so its three scene runs cannot all
        # go to one worker.
        for name in ("w1", "w2"):
            start("worker", "start", "--pool", pool, "--name", name, "--limit", "2", log=name)
        out = tmp_path / "run"
        quick = ["training.vanilla_iterations=5", "training.distortion_iterations=5", "input.width=64",
                 "input.height=48"]                                            # runs, not quality
        run("lift/lift", {"image": str(photo), "options": {"config": "tiny", "set": quick,
                                                           "workspace": str(tmp_path / "ws"), "out": str(out)}})
        report = json.loads((out / "report.json").read_text())
        assert {row["stage"] for row in report["stages"]} >= {"input", "training", "export"}
        assert {row["state"] for row in report["stages"]} == {"Completed"}
        assert (out / "gaussians.ply").stat().st_size > 0 and report["config"] == "tiny"

        root, local_rows, _ = small_benchmark
        results = tmp_path / "bench"
        params = {"dataset": "synthetic", "root": str(root), "scene_deployment": "evaluate-scene/evaluate-scene",
                  "options": {"config": CONFIG, "set": SETTINGS, "workspace": str(tmp_path / "ws"),
                              "out": str(results)}}
        run("benchmark/benchmark", params)
        rows = pq.read_table(results / "results.parquet").to_pylist()
        assert {r["worker"] for r in rows} == {"w1", "w2"}          # both workers took scenes
        assert all(r["state"] == "Completed" for r in rows)
        assert_same_scores(rows, local_rows)
        assert "| synthetic | lift3d | 3 |" in (results / "summary.md").read_text()
        scene_runs = {"flow_runs": {"name": {}}, "deployments": {"name": {"any_": ["evaluate-scene"]}}}
        children = api_post(api, "flow_runs/filter", scene_runs)
        # one child per scene, keyed by the scene's cache key, so a re-run of a killed parent waits on them
        keys = [c["idempotency_key"] for c in children]
        assert len(children) == 3 and len(set(keys)) == 3 and all(k.startswith("scene-") for k in keys)

        # Run again: every scene's child run completed, so none is started and the rows come from the cache.
        run("benchmark/benchmark", params)
        rows = pq.read_table(results / "results.parquet").to_pylist()
        assert [r["state"] for r in rows] == ["Cached"] * 3 and {r["worker"] for r in rows} == {"w1", "w2"}
        assert len(api_post(api, "flow_runs/filter", scene_runs)) == 3
    finally:
        for process in reversed(started):
            stop(process)
    assert all(p.poll() is not None for p in started)
