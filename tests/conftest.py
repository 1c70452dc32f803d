"""Shared fixtures: where the real test data lives (../shared/data beside the repository, or $LIFT3D_SHARED_DATA)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def shared_data_dir() -> Path:
    return Path(os.environ.get("LIFT3D_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    root = shared_data_dir()
    if not root.is_dir():
        pytest.fail(f"real test data not found at {root}; set LIFT3D_SHARED_DATA to the shared/data folder")
    return root


@pytest.fixture(scope="session")
def fountain(shared_data) -> Path:
    return shared_data / "strecha-fountain-p11"
