"""The deployments end to end on a real Prefect server (the test run's, SQLite, 127.0.0.1) with two process workers
on one work pool: registered from prefect.yaml by `prefect deploy`, run by `prefect deployment run --watch`; the
`benchmark` deployment fans its scenes out as `evaluate-scene` runs that both workers take; workers stopped by pid."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import urllib.error
import urllib.request
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import yaml

from flows.benchmark import run_benchmark
from flows.evaluate import EvaluateOptions
from tests.small_benchmark import CONFIG, SETTINGS, assert_same_scores

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parent.parent
PREFECT = str(Path(sys.executable).parent / "prefect")


def stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()


def api(url: str, method: str = "GET", body: dict | None = None):
    """The Prefect API's answer to `method url` (JSON), or the HTTP status of a refusal."""
    request = urllib.request.Request(url, data=None if body is None else json.dumps(body).encode(), method=method,
                                     headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(request, timeout=10) as response:
            payload = response.read()
            return json.loads(payload) if payload else None
    except urllib.error.HTTPError as refused:
        return refused.code


def test_deployments_register_and_the_benchmark_fans_scenes_out_to_both_workers(tmp_path, photo, small_benchmark,
                                                                                  child_env):
    """On the test run's Prefect server (PREFECT_API_URL, as a deployment user runs): `prefect deploy --all` registers
    the three deployments of prefect.yaml; the lift deployment's run is accepted with a lift's parameters and refused
    without its image (its flow is the one every lift test runs; a run on a worker is the scene runs' below); the
    benchmark deployment's run on a worker fans its three scenes out as `evaluate-scene` runs that both workers take,
    with the scores of the run in one process; the benchmark again (in this process, on the same server) starts no
    scene run and reads every row from the cache."""
    api_url = child_env["PREFECT_API_URL"]
    env = {**child_env, "LIFT3D_REPO": str(REPO),
           "PREFECT_WORKER_QUERY_SECONDS": "1"}                  # a worker polls for scheduled runs every second
    started = []

    def start(*args, log):
        started.append(subprocess.Popen([PREFECT, *args], cwd=REPO, env=env, start_new_session=True,
                                        stdout=open(tmp_path / f"{log}.log", "w"), stderr=subprocess.STDOUT))
        return started[-1]

    def cli(*args, timeout=120):
        done = subprocess.run([PREFECT, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
        return done.stdout

    try:
        pool = yaml.safe_load((REPO / "prefect.yaml").read_text())["deployments"][0]["work_pool"]["name"]
        cli("work-pool", "create", pool, "--type", "process")
        cli("--no-prompt", "deploy", "--all")
        lift_deployment = api(f"{api_url}/deployments/name/lift/lift")
        assert (lift_deployment["entrypoint"], lift_deployment["work_pool_name"]) == ("flows/lift.py:lift", pool)
        assert lift_deployment["parameters"] == {"options": {"config": "cpu-small"}}
        runs = f"{api_url}/deployments/{lift_deployment['id']}/create_flow_run"
        options = {"config": "tiny", "workspace": str(tmp_path / "ws"), "out": str(tmp_path / "run")}
        accepted = api(runs, "POST", {"parameters": {"image": str(photo), "options": options}})
        assert accepted["parameters"]["image"] == str(photo)
        assert api(runs, "POST", {"parameters": {"options": options}}) == 409          # no image: refused
        api(f"{api_url}/flow_runs/{accepted['id']}", "DELETE")          # before a worker could take it
        assert api(f"{api_url}/flow_runs/{accepted['id']}") == 404

        # Two workers of two runs each: the benchmark's own run takes one slot, so its three scene runs cannot all
        # go to one worker.
        for name in ("w1", "w2"):
            start("worker", "start", "--pool", pool, "--name", name, "--limit", "2", log=name)
        root, local_rows, _ = small_benchmark
        results = tmp_path / "bench"
        # One thread a scene: the benchmark's run and its three scene runs share this machine's two cores.
        options = EvaluateOptions(config=CONFIG, set=SETTINGS, workspace=str(tmp_path / "ws"), out=str(results),
                                  threads=1)
        params = {"dataset": "synthetic", "root": str(root), "scene_deployment": "evaluate-scene/evaluate-scene",
                  "options": options.model_dump(mode="json")}
        cli("deployment", "run", "benchmark/benchmark", "--params", json.dumps(params), "--watch", "--watch-interval",
            "1", "--watch-timeout", "600", timeout=660)
        rows = pq.read_table(results / "results.parquet").to_pylist()
        assert {r["worker"] for r in rows} == {"w1", "w2"}          # both workers took scenes
        assert all(r["state"] == "Completed" for r in rows)
        assert_same_scores(rows, local_rows)
        assert "| synthetic | lift3d | 3 |" in (results / "summary.md").read_text()
        scene_runs = {"flow_runs": {"name": {}}, "deployments": {"name": {"any_": ["evaluate-scene"]}}}
        children = api(f"{api_url}/flow_runs/filter", "POST", scene_runs)
        # one child per scene, keyed by the scene's cache key, so a re-run of a killed parent waits on them
        keys = [c["idempotency_key"] for c in children]
        assert len(children) == 3 and len(set(keys)) == 3 and all(k.startswith("scene-") for k in keys)

        # Run again: every scene's child run completed, so none is started and the rows come from the cache.
        again, error = run_benchmark("synthetic", str(root), None, options,
                                     scene_deployment="evaluate-scene/evaluate-scene")
        assert error is None, error
        assert [r["state"] for r in again["rows"]] == ["Cached"] * 3
        rows = pq.read_table(results / "results.parquet").to_pylist()
        assert [r["state"] for r in rows] == ["Cached"] * 3 and {r["worker"] for r in rows} == {"w1", "w2"}
        assert len(api(f"{api_url}/flow_runs/filter", "POST", scene_runs)) == 3
    finally:
        for process in reversed(started):
            stop(process)
    assert all(p.poll() is not None for p in started)
