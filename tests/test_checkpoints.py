"""The one checkpoint loader (lift_core/checkpoints.py): safetensors and weights-only torch files read; a file cut
short or overwritten is reported as damaged with the fix (download it again), never sent to `allow_pickle`; a file
that holds other pickled objects is refused unless allowed, and the classes a loader names safe are read."""

from __future__ import annotations

import argparse

import pytest
import torch
from safetensors.torch import save_file

from lift_core.checkpoints import CheckpointError, load_checkpoint


@pytest.fixture
def files(tmp_path):
    torch.save({"w": torch.ones(2)}, tmp_path / "plain.pt")
    torch.save({"w": torch.ones(2)}, tmp_path / "legacy.pt", _use_new_zipfile_serialization=False)
    torch.save({"model": {"w": torch.ones(2)}, "args": argparse.Namespace(model="x")}, tmp_path / "released.pth")
    save_file({"w": torch.ones(2)}, str(tmp_path / "plain.safetensors"))
    for name in ("plain.pt", "legacy.pt", "released.pth", "plain.safetensors"):
        data = (tmp_path / name).read_bytes()
        (tmp_path / f"cut-{name}").write_bytes(data[: len(data) // 2])
    return tmp_path


def test_plain_files_read_and_the_classes_a_loader_names_safe_too(files):
    for name in ("plain.pt", "legacy.pt", "plain.safetensors"):
        assert torch.equal(load_checkpoint(files / name, "depth.checkpoint")["w"], torch.ones(2)), name
    assert load_checkpoint(files / "released.pth", "matching.checkpoint", safe=[argparse.Namespace])["args"].model == "x"


def test_a_file_cut_short_is_damaged_not_pickled(files):
    for name in ("plain.pt", "legacy.pt", "released.pth", "plain.safetensors"):
        with pytest.raises(CheckpointError, match="is damaged or truncated.*download it again") as caught:
            load_checkpoint(files / f"cut-{name}", "matching.checkpoint", allow_setting="matching.allow_pickle",
                            safe=[argparse.Namespace])
        assert "allow_pickle" not in str(caught.value), name
    with pytest.raises(CheckpointError, match="matching.checkpoint = .*missing.pt: no such file"):
        load_checkpoint(files / "missing.pt", "matching.checkpoint")


def test_other_pickled_objects_are_refused_unless_allowed(files):
    with pytest.raises(CheckpointError, match="holds pickled Python objects.*set matching.allow_pickle: true"):
        load_checkpoint(files / "released.pth", "matching.checkpoint", allow_setting="matching.allow_pickle")
    with pytest.raises(CheckpointError, match="plain state dicts .* only"):
        load_checkpoint(files / "released.pth", "depth.checkpoint")
    assert load_checkpoint(files / "released.pth", "matching.checkpoint", allow_pickle=True)["args"].model == "x"
