"""Bad input to `lift3d lift` gets a clear message naming the problem and the fix, and exit code 2, before any stage
runs (no Prefect server is started for these)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from flows.cli import main
from lift_core.config import ConfigError, LiftConfig, with_overrides
from lift_core.images import ImageError, fit_to_size, read_input_image


def write(path, image):
    assert cv2.imwrite(str(path), image)
    return path


@pytest.fixture
def rgb(tmp_path):
    rng = np.random.default_rng(0)
    return write(tmp_path / "ok.png", rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))


def lift_error(capsys, *args) -> str:
    assert main(["lift", *map(str, args), "--config", "tiny", "--workspace", "/nonexistent/never-created"]) == 2
    return capsys.readouterr().err


def test_a_valid_photo_is_read_as_rgb_with_its_digest(rgb):
    image, digest = read_input_image(rgb)
    assert image.shape == (120, 160, 3) and image.dtype == np.uint8 and len(digest) == 64
    assert np.array_equal(image[..., ::-1], cv2.imread(str(rgb)))


def test_a_file_that_is_not_an_image(tmp_path, capsys):
    path = tmp_path / "notes.png"
    path.write_text("these are not pixels")
    assert "not a readable image" in lift_error(capsys, path)


def test_a_missing_file(tmp_path, capsys):
    assert "no such file" in lift_error(capsys, tmp_path / "absent.jpg")


def test_a_truncated_png(rgb, tmp_path, capsys):
    data = rgb.read_bytes()
    cut = tmp_path / "cut.png"
    cut.write_bytes(data[: len(data) // 2])
    err = lift_error(capsys, cut)
    assert "truncated" in err and "download it again" in err


def test_rgba_16_bit_and_grayscale_are_refused_with_the_fix(tmp_path, capsys):
    rng = np.random.default_rng(1)
    rgba = write(tmp_path / "rgba.png", rng.integers(0, 255, (80, 80, 4), dtype=np.uint8))
    deep = write(tmp_path / "deep.png", rng.integers(0, 65535, (80, 80, 3), dtype=np.uint16))
    gray = write(tmp_path / "gray.png", rng.integers(0, 255, (80, 80), dtype=np.uint8))
    assert "alpha channel" in lift_error(capsys, rgba)
    assert "16-bit" in lift_error(capsys, deep)
    assert "grayscale" in lift_error(capsys, gray)
    for path in (rgba, deep, gray):
        with pytest.raises(ImageError, match="8-bit RGB"):
            read_input_image(path)


def test_too_small_and_too_large_images(tmp_path, capsys):
    tiny = write(tmp_path / "tiny.png", np.zeros((10, 10, 3), np.uint8))
    huge = write(tmp_path / "huge.jpg", np.zeros((9000, 9000, 3), np.uint8))
    assert "10x10 is too small" in lift_error(capsys, tiny)
    err = lift_error(capsys, huge)
    assert "9000x9000 is too large" in err and "downscale" in err


def test_an_unknown_config_key_names_the_key_and_the_allowed_ones(rgb, capsys):
    err = lift_error(capsys, rgb, "--set", "training.speed=3")
    assert "unknown key 'training.speed'" in err and "vanilla_iterations" in err
    with pytest.raises(ConfigError, match="'nope' is not a settings section"):
        with_overrides(LiftConfig(), ["nope.x=1"])
    with pytest.raises(ConfigError, match="expected key=value"):
        with_overrides(LiftConfig(), ["training.seed"])


def test_a_missing_checkpoint_names_the_setting(rgb, tmp_path, capsys):
    err = lift_error(capsys, rgb, "--set", "depth.backend=onnx", "--set", f"depth.checkpoint={tmp_path}/da2.onnx")
    assert "depth.checkpoint" in err and "da2.onnx: does not exist" in err
    err = lift_error(capsys, rgb, "--set", "matching.backend=mast3r")
    assert "matching.checkpoint is not set" in err


@pytest.mark.skipif(torch.cuda.is_available(), reason="the machine has a GPU")
def test_a_cuda_training_device_on_a_machine_without_one_fails_before_anything_runs(rgb, capsys):
    err = lift_error(capsys, rgb, "--set", "training.device=cuda")
    assert "training.device is 'cuda' but torch sees no CUDA GPU" in err and "set training.device to cpu" in err


def test_overrides_parse_yaml_values():
    config = with_overrides(LiftConfig(), ["training.vanilla_iterations=12", "trajectory=tiny",
                                           "training.background=[1, 1, 1]"])
    assert config.training.vanilla_iterations == 12 and config.trajectory.frames_per_clip == 4
    assert config.training.background == (1.0, 1.0, 1.0)


def test_fit_to_size_crops_the_centre_to_the_aspect():
    image = np.zeros((100, 300, 3), np.uint8)
    image[:, 100:200] = 255                        # a white centre third
    out = fit_to_size(image, 50, 50)
    assert out.shape == (50, 50, 3) and out.min() == 255
