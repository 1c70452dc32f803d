"""docker/: the structure of the compose file and the worker image. No Docker engine or compose plugin runs on the CI
machine, so `docker compose config` cannot; these checks catch what it would (a missing service, a path the image copies
that does not exist, a worker polling a pool no deployment uses)."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parent.parent


def test_compose_runs_postgres_a_prefect_server_on_it_and_a_gpu_worker():
    compose = yaml.safe_load((REPO / "docker" / "compose.yaml").read_text())
    services = compose["services"]
    assert set(services) == {"postgres", "server", "worker"}
    assert "postgresql+asyncpg://" in services["server"]["environment"]["PREFECT_API_DATABASE_CONNECTION_URL"]
    assert services["server"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    worker = services["worker"]
    assert worker["environment"]["PREFECT_API_URL"] == "http://server:4200/api"
    assert (REPO / "docker" / worker["build"]["context"] / worker["build"]["dockerfile"]).is_file()
    assert any(v.endswith(":/checkpoints:ro") for v in worker["volumes"])
    cache = re.search(r"^ENV NUMBA_CACHE_DIR=(\S+)", (REPO / "docker" / "Dockerfile").read_text(), flags=re.M)[1]
    assert f"numba-cache:{cache}" in [v.split("#")[0].strip() for v in worker["volumes"]]     # compiled kernels kept
    assert "numba-cache" in compose["volumes"]
    assert worker["deploy"]["resources"]["reservations"]["devices"][0]["capabilities"] == ["gpu"]
    pool = yaml.safe_load((REPO / "prefect.yaml").read_text())["deployments"][0]["work_pool"]["name"]
    assert f"--pool {pool}" in worker["command"]
    limit = worker["environment"]["LIFT3D_GPU_LIMIT"]          # the global concurrency limit its GPU stages hold
    assert f"prefect gcl create {limit} --limit 1" in worker["command"]


def test_worker_image_copies_only_paths_that_exist_and_installs_the_cuda_and_models_extras():
    dockerfile = (REPO / "docker" / "Dockerfile").read_text()
    assert dockerfile.startswith("#") and "FROM nvidia/cuda:" in dockerfile
    copied = re.findall(r"^COPY (\S+)", dockerfile, flags=re.M)
    assert copied and all((REPO / path).exists() for path in copied)
    assert 'pip install -e ".[cuda,models]"' in dockerfile
    assert "torch==" in dockerfile.split('pip install -e')[0]        # torch pinned before the project
    assert "prepare_native()" in dockerfile.split("ENV NUMBA_CACHE_DIR=")[1]        # kernels compiled into the cache
