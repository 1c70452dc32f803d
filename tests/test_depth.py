"""Monocular depth backends (ONNX and transformers with a tiny random Depth Anything V2) and calibration."""

import numpy as np
import pytest
import torch

from lift_core.config import DepthSettings, MatchingSettings
from lift_core.depth import CalibrationError, DepthError, calibrate, make_depth_estimator
from lift_core.depth.depth_anything import preprocess
from lift_core.evaluation.depth_benchmark import calibration_benchmark
from lift_core.matching import MatchingError
from lift_core.matching.mast3r import Mast3rMatcher

transformers = pytest.importorskip("transformers")


@pytest.fixture(scope="module")
def tiny_depth_anything():
    """A randomly initialised Depth Anything V2 of the real architecture, a few layers deep."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    backbone = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64,
                            patch_size=14, image_size=56, out_features=["stage1", "stage2", "stage3", "stage4"],
                            reshape_hidden_states=False)
    config = DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32, neck_hidden_sizes=[16] * 4,
                                 fusion_hidden_size=16, head_hidden_size=8, depth_estimation_type="relative",
                                 reassemble_factors=[4, 2, 1, 0.5])
    torch.manual_seed(0)
    return DepthAnythingForDepthEstimation(config).eval()


class _Wrapper(torch.nn.Module):
    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, pixel_values):
        return self.model(pixel_values=pixel_values).predicted_depth


@pytest.fixture(scope="module")
def onnx_path(tiny_depth_anything, tmp_path_factory):
    path = tmp_path_factory.mktemp("onnx") / "depth_anything_v2_tiny.onnx"
    torch.onnx.export(_Wrapper(tiny_depth_anything), (torch.rand(1, 3, 56, 56),), str(path),
                      input_names=["pixel_values"], output_names=["predicted_depth"], dynamo=False, opset_version=17)
    return path


@pytest.fixture(scope="module")
def image():
    rng = np.random.default_rng(0)
    return (rng.random((40, 60, 3)) * 255).astype(np.uint8)


def test_onnx_adapter_agrees_with_torch(tiny_depth_anything, onnx_path, image):
    estimator = make_depth_estimator(DepthSettings(backend="onnx", checkpoint=str(onnx_path)))
    out = estimator.estimate(image)
    assert out.map.shape == (40, 60) and out.kind == "disparity" and not out.weight_free
    with torch.no_grad():
        ref = tiny_depth_anything(pixel_values=torch.from_numpy(preprocess(image, (56, 56)))).predicted_depth.numpy()
    import cv2

    ref = cv2.resize(ref[0], (60, 40), interpolation=cv2.INTER_LINEAR)
    assert np.abs(out.map - ref).max() < 1e-4
    assert out.map.std() > 0


def test_transformers_adapter_loads_a_saved_folder(tiny_depth_anything, tmp_path, image):
    tiny_depth_anything.save_pretrained(tmp_path / "da2")
    estimator = make_depth_estimator(DepthSettings(backend="transformers", checkpoint=str(tmp_path / "da2"),
                                                   input_size=28))
    out = estimator.estimate(image)
    with torch.no_grad():
        ref = tiny_depth_anything(pixel_values=torch.from_numpy(preprocess(image, (42, 28)))).predicted_depth
    import cv2

    ref = cv2.resize(ref.numpy()[0], (60, 40), interpolation=cv2.INTER_LINEAR)
    assert out.map.shape == (40, 60) and np.abs(out.map - ref).max() < 1e-5


def test_onnx_model_that_is_not_a_depth_model_is_refused(tmp_path):
    path = tmp_path / "linear.onnx"
    torch.onnx.export(torch.nn.Linear(4, 2), (torch.rand(1, 4),), str(path), dynamo=False)
    with pytest.raises(DepthError, match="a depth model takes one \\[1, 3, H, W\\] image"):
        make_depth_estimator(DepthSettings(backend="onnx", checkpoint=str(path)))
    (tmp_path / "junk.onnx").write_text("not a model")
    with pytest.raises(DepthError, match="not a loadable ONNX model"):
        make_depth_estimator(DepthSettings(backend="onnx", checkpoint=str(tmp_path / "junk.onnx")))


def test_missing_checkpoints_name_the_file_and_the_setting(tmp_path):
    with pytest.raises(DepthError, match=r"absent.onnx does not exist.*depth.checkpoint"):
        make_depth_estimator(DepthSettings(backend="onnx", checkpoint=str(tmp_path / "absent.onnx")))
    with pytest.raises(MatchingError, match=r"mast3r.pth does not exist.*matching.checkpoint"):
        Mast3rMatcher(MatchingSettings(backend="mast3r", checkpoint=str(tmp_path / "mast3r.pth")))
    (tmp_path / "mast3r.pth").write_bytes(b"x")
    with pytest.raises(MatchingError, match="MASt3R is not installed"):
        Mast3rMatcher(MatchingSettings(backend="mast3r", checkpoint=str(tmp_path / "mast3r.pth")))


def test_prior_is_a_labelled_weak_disparity(image):
    out = make_depth_estimator(DepthSettings()).estimate(image)
    assert out.kind == "disparity" and out.weight_free and out.backend == "prior"
    assert out.map[-1, 0] > out.map[0, 0]        # the ground below is nearer than the top of the image


def test_calibration_in_disparity_space_beats_the_published_linear_fit_on_a_wide_range():
    wide = calibration_benchmark(0, 1.5, 8.0)
    assert wide["absrel_paper_space"] <= 0.03
    assert wide["absrel_published_variant"] > 3 * wide["absrel_paper_space"]
    narrow = calibration_benchmark(0, 3.0, 4.0)
    assert narrow["absrel_paper_space"] <= 0.03 and narrow["absrel_published_variant"] <= 0.03


def test_calibration_recovers_exact_depth_from_an_affine_disparity():
    depth = np.linspace(1.0, 6.0, 400, dtype=np.float32).reshape(20, 20)
    mono = 3.0 / depth + 0.4
    out, info = calibrate(mono, "disparity", depth)
    assert np.abs(out - depth).max() < 1e-4 and info["space"] == "disparity"


def test_calibration_ignores_a_flat_majority_of_the_map():
    # A weak prior is constant over most of the image (its background): the scale comes from the rest.
    depth = np.full((20, 20), 5.0, np.float32)
    depth[14:] = np.linspace(1.0, 4.0, 120, dtype=np.float32).reshape(6, 20)
    mono = 2.0 / depth + 0.1
    out, info = calibrate(mono, "disparity", depth)
    assert abs(info["scale"] - 0.5) < 1e-4 and np.abs(out - depth).max() < 1e-3


def test_calibration_rejects_a_map_of_the_wrong_kind():
    depth = np.linspace(1.0, 6.0, 400, dtype=np.float32).reshape(20, 20)
    with pytest.raises(CalibrationError, match="not positive.*check that its kind"):
        calibrate(depth * 2.0, "disparity", depth)   # a depth map mislabelled as disparity


def test_oracle_depth_returns_truth_as_depth_and_checks_the_size():
    from lift_core.depth.oracle import OracleDepth

    truth = np.linspace(1, 2, 12, dtype=np.float32).reshape(3, 4)
    out = OracleDepth(truth).estimate(np.zeros((3, 4, 3), np.uint8))
    assert out.kind == "depth" and np.array_equal(out.map, truth)
    with pytest.raises(ValueError, match="oracle depth is"):
        OracleDepth(truth).estimate(np.zeros((4, 4, 3), np.uint8))


def test_a_view_that_cannot_be_calibrated_falls_back_to_its_coarse_depth():
    from lift_core.config import DepthSettings
    from lift_core.pipeline import calibrate_views

    depth = np.linspace(1.0, 6.0, 400, dtype=np.float32).reshape(20, 20)
    mono = np.stack([3.0 / depth + 0.4, depth * 2.0])          # view 1 runs opposite to the coarse depth
    out, fits = calibrate_views(mono, "disparity", np.stack([depth, depth]), np.ones((2, 20, 20), np.float32),
                                DepthSettings())
    assert np.abs(out[0] - depth).max() < 1e-4 and "scale" in fits[0]
    assert fits[1]["fallback"] == "coarse depth" and "not positive" in fits[1]["reason"]
    assert np.array_equal(out[1], depth)
