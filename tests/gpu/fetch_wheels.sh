#!/usr/bin/env bash
# Run here (with network to PyPI), in the repository root, before the device checks: downloads into .whl/ (ignored by
# git: add `/.whl/` to .git/info/exclude) the packages the GPU machine's image lacks for tests/gpu/device_checks.sh:
# gsplat 1.5.3 (pure Python; it compiles its CUDA kernels on first use) and pydantic with its helpers, for the
# image's Python 3.12. Everything else the checks import (torch, numpy, opencv, yaml, tqdm, pytest, ninja,
# jaxtyping, rich) is in that image.
set -euo pipefail
mkdir -p .whl
python3 -m pip download -q --no-deps -d .whl gsplat==1.5.3
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d .whl \
    "pydantic==$(python3 -c 'import pydantic; print(pydantic.VERSION)')" \
    "pydantic_core==$(python3 -c 'import pydantic_core; print(pydantic_core.__version__)')" \
    typing-inspection annotated-types
ls .whl
