#!/usr/bin/env bash
# Build OpenSplat's CPU trainer (pierotofy/OpenSplat, AGPL-3.0) outside the project, for bench_vs_opensplat.py:
#   bash tests/benchmarks/build_opensplat.sh OPENSPLAT_SRC BUILD_DIR [DEPS_DIR]
# OPENSPLAT_SRC: a checkout of github.com/pierotofy/OpenSplat. Its CMakeLists.txt downloads nlohmann_json 3.11.3,
# nanoflann 1.5.5 and cxxopts 3.2.0 with FetchContent; without network, DEPS_DIR holds their sources at those
# versions (nlohmann_json/, nanoflann/, cxxopts/: github.com/nlohmann/json v3.11.3, jlblancoc/nanoflann v1.5.5,
# jarro2783/cxxopts v3.2.0; Debian's nanoflann is 1.4.3). OpenCV comes from Debian (libopencv-dev), libtorch from
# the project's pinned pip torch (its CMake prefix). The binary is BUILD_DIR/opensplat.
set -euo pipefail
src=$1 build=$2 deps=${3:-}
python=${PYTHON:-.venv/bin/python}
command -v cmake >/dev/null && dpkg -s libopencv-dev >/dev/null 2>&1 || apt-get install -y -q cmake libopencv-dev
torch_prefix=$("$python" -c "import torch.utils; print(torch.utils.cmake_prefix_path)")
offline=()
if [ -n "$deps" ]; then
    offline=(-DFETCHCONTENT_FULLY_DISCONNECTED=ON -DFETCHCONTENT_SOURCE_DIR_NLOHMANN_JSON="$deps/nlohmann_json"
             -DFETCHCONTENT_SOURCE_DIR_NANOFLANN="$deps/nanoflann" -DFETCHCONTENT_SOURCE_DIR_CXXOPTS="$deps/cxxopts")
fi
mkdir -p "$build"
cmake -S "$src" -B "$build" -DGPU_RUNTIME=CPU -DCMAKE_BUILD_TYPE=Release -DCMAKE_PREFIX_PATH="$torch_prefix" "${offline[@]}"
cmake --build "$build" --target opensplat -j "$(nproc)"
echo "$build/opensplat"
