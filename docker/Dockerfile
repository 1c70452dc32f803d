# CUDA worker image for LiftImage3D-as-a-workflow: the project with its cuda (gsplat) and models (diffusers,
# transformers) extras. Checkpoints are mounted at /checkpoints, never baked in; the workspace lives at /workspace.
# Build from the repository root:  docker build -f docker/Dockerfile -t lift3d-worker .
FROM nvidia/cuda:12.4.1-cudnn-devel-ubuntu22.04

ENV DEBIAN_FRONTEND=noninteractive \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    LIFT3D_WORKSPACE=/workspace \
    LIFT3D_REPO=/opt/lift3d \
    TORCH_CUDA_ARCH_LIST="8.0;8.6;8.9;9.0"

RUN apt-get update && apt-get install -y --no-install-recommends \
        software-properties-common git ffmpeg libgl1 libglib2.0-0 \
    && add-apt-repository -y ppa:deadsnakes/ppa && apt-get update \
    && apt-get install -y --no-install-recommends python3.11 python3.11-venv python3.11-dev \
    && rm -rf /var/lib/apt/lists/*

RUN python3.11 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

# torch first and pinned, from the CUDA 12.4 index, so the project's install never resolves another build.
RUN pip install --upgrade pip && pip install torch==2.5.1 --index-url https://download.pytorch.org/whl/cu124

WORKDIR /opt/lift3d
COPY pyproject.toml README.md ./
COPY lift_core lift_core
COPY tasks tasks
COPY flows flows
COPY configs configs
COPY prefect.yaml prefect.yaml
RUN pip install -e ".[cuda,models]"

# The CPU rasterizer's compiled kernels (scoring renders on the CPU): compiled here once, for the build machine's CPU,
# into a folder the compose file keeps in a volume, so that containers on another CPU compile once and keep that too.
ENV NUMBA_CACHE_DIR=/var/cache/lift3d/numba
RUN python -c "from lift_core.splatting.rasterize import prepare_native; prepare_native()"

VOLUME ["/checkpoints", "/workspace"]
CMD ["prefect", "worker", "start", "--pool", "lift3d-process"]
