"""The `vggt` multi-view matcher: this project's conversions held to the upstream `vggt` package's own functions, the
chunking and the chunk alignment on oracle chunks, and a tiny VGGT with random weights built from the package's classes
run end to end into a registration that calibration consumes."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from PIL import Image

from lift_core.alignment import AlignmentError, place_chunks, register_chunks
from lift_core.cameras import axis_angle_to_rotmat, make_c2w
from lift_core.config import AlignmentSettings, DepthSettings, MatchingSettings, TrajectorySettings
from lift_core.evaluation.registration import registration_errors, synthetic_source
from lift_core.matching import MatchingError, frame_chunks, run_multiview_matcher
from lift_core.matching import vggt as V
from lift_core.matching.base import sample_on_grid
from lift_core.matching.oracle import OracleMatcher
from lift_core.pipeline import calibrate_views
from tests.upstream import import_upstream, tiny_vggt


@pytest.fixture(scope="module")
def scene():
    return synthetic_source(0, TrajectorySettings.model_validate("tiny"), 64)     # 13 views, 64 x 64


def _oracle(scene):
    return OracleMatcher(scene.depth, scene.c2w, scene.K, (64, 64))


# --- conversions against upstream ------------------------------------------------------------------------------

@pytest.mark.upstream
def test_pose_encoding_matches_upstreams_conversion():
    pose_enc = import_upstream("vggt.utils.pose_enc")
    rng = np.random.default_rng(0)
    enc = np.concatenate([rng.normal(size=(2, 5, 3)), rng.normal(size=(2, 5, 4)),
                          rng.uniform(0.3, 2.5, size=(2, 5, 2))], axis=-1)
    for hw in ((392, 518), (518, 518)):
        extrinsics, intrinsics = pose_enc.pose_encoding_to_extri_intri(torch.from_numpy(enc), image_size_hw=hw)
        w2c, K = V.pose_encoding_to_cameras(enc, hw)
        np.testing.assert_allclose(w2c, extrinsics.double().numpy(), rtol=0, atol=1e-10)
        np.testing.assert_allclose(K, intrinsics.double().numpy(), rtol=1e-6)   # upstream builds K in float32


@pytest.mark.upstream
def test_unprojection_matches_upstreams():
    geometry = import_upstream("vggt.utils.geometry")
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.5, 4.0, size=(2, 14, 28))
    K = np.array([[[30.0, 0, 14], [0, 32, 7], [0, 0, 1]], [[25.0, 0, 14], [0, 25, 7], [0, 0, 1]]])
    ours = V.unproject_depth(depth, K)
    for n in range(2):
        np.testing.assert_allclose(ours[n], geometry.depth_to_cam_coords_points(depth[n], K[n]), rtol=1e-6)


def test_network_size_follows_upstreams_crop_rule():
    # vggt/utils/load_fn.py (mode "crop"): width 518, height round(H * 518 / W / 14) * 14, centre crop to 518.
    assert V.network_size((768, 1024)) == (518, 392, 0)
    assert V.network_size((576, 1024)) == (518, 294, 0)
    assert V.network_size((1024, 768)) == (518, 686, 84)


@pytest.mark.upstream
def test_prepared_frames_equal_upstreams_load_and_preprocess(tmp_path):
    load_fn = import_upstream("vggt.utils.load_fn")
    rng = np.random.default_rng(2)
    for shape in ((75, 100, 3), (120, 90, 3)):          # landscape, and portrait (cropped)
        image = (rng.random(shape) * 255).astype(np.uint8)
        path = tmp_path / f"{shape[0]}.png"
        Image.fromarray(image).save(path)
        upstream = load_fn.load_and_preprocess_images([str(path)], mode="crop").numpy()
        np.testing.assert_allclose(V.prepare_frames(image[None]), upstream, rtol=0, atol=1e-6)


# --- chunks ----------------------------------------------------------------------------------------------------

def test_frame_chunks_overlap_and_cover_every_view():
    assert frame_chunks(241, 100, 16) == [list(range(0, 100)), list(range(84, 184)), list(range(168, 241))]
    assert frame_chunks(13, 100, 16) == [list(range(13))]
    assert frame_chunks(10, 4, 1) == [[0, 1, 2, 3], [3, 4, 5, 6], [6, 7, 8, 9]]
    with pytest.raises(ValueError, match="overlap"):
        frame_chunks(10, 4, 4)
    with pytest.raises(ValueError, match="vggt_overlap"):
        MatchingSettings(vggt_chunk=8, vggt_overlap=8)


def _perturbed(chunks, seed):
    """Each chunk moved into a random frame of its own (rotation, translation, scale), as a network's output is."""
    rng = np.random.default_rng(seed)
    out = []
    for c in chunks:
        s = float(np.exp(rng.uniform(-1, 1)))
        T = make_c2w(axis_angle_to_rotmat(rng.normal(size=3), rng.uniform(0, np.pi)), rng.normal(size=3))
        c2w = np.einsum("ij,njk->nik", T, c.c2w)
        c2w[:, :3, 3] *= s
        out.append(dataclasses.replace(c, c2w=c2w, pts=(c.pts * s).astype(np.float32)))
    return out


def test_chunks_realign_to_the_truth(scene):
    chunks = frame_chunks(len(scene.images), 5, 2)                     # 4 chunks
    matched = _perturbed(run_multiview_matcher(_oracle(scene), scene.images, chunks), seed=3)
    c2w, pts, conf, log = place_chunks(matched, len(scene.images), min_conf=0.2)
    np.testing.assert_allclose(c2w[0], np.eye(4), atol=1e-9)
    # The world is view 0's camera at chunk 0's scale: the truth, scaled by one factor.
    truth = scene.c2w
    s = np.linalg.norm(c2w[1:, :3, 3], axis=1).sum() / np.linalg.norm(truth[1:, :3, 3], axis=1).sum()
    np.testing.assert_allclose(c2w[:, :3, :3], truth[:, :3, :3], atol=1e-4)
    np.testing.assert_allclose(c2w[:, :3, 3] / s, truth[:, :3, 3], atol=1e-4)
    assert [entry["shared"] for entry in log] == [0, 2, 2, 2]
    assert max(entry["residual_rel"] for entry in log) < 1e-5


def test_chunk_registration_recovers_focal_and_depth(scene):
    matched = run_multiview_matcher(_oracle(scene), scene.images, frame_chunks(len(scene.images), 6, 3))
    reg = register_chunks(scene.images, matched, AlignmentSettings())
    errors = registration_errors(reg.c2w, scene.c2w)
    assert errors["rot_err_deg_max"] < 1e-3 and errors["center_err_rel_max"] < 1e-5
    assert reg.K[0, 0] == pytest.approx(scene.K[0, 0], rel=1e-3)            # scene images are 64 x 64, like the maps
    ratio = reg.depth[scene.depth > 0] / scene.depth[scene.depth > 0]
    assert np.ptp(ratio) < 1e-4 * ratio.mean()                              # depth up to the one world scale
    assert reg.log["chunks"][1]["shared"] == 3 and len(reg.points) > 100


def test_a_chunk_sharing_nothing_is_refused(scene):
    matched = run_multiview_matcher(_oracle(scene), scene.images, [list(range(7)), list(range(7, 13))])
    with pytest.raises(AlignmentError, match="shares no view.*vggt_overlap"):
        place_chunks(matched, len(scene.images), 0.2)
    with pytest.raises(MatchingError, match=r"views \[12\] are in no chunk"):
        run_multiview_matcher(_oracle(scene), scene.images, [list(range(12))])


# --- the network through upstream code -----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny():
    return tiny_vggt()


@pytest.fixture
def small_input(monkeypatch):
    """The network's input 224 wide instead of upstream's 518 (VGGT takes any multiple of 14): 6x fewer tokens, so
    a CPU runs the tiny network in seconds. The preprocessing test above holds the 518 rule."""
    monkeypatch.setattr(V, "TARGET_WIDTH", 224)


@pytest.mark.upstream
def test_tiny_vggt_end_to_end_into_calibration(scene, tiny, small_input):
    settings = MatchingSettings(backend="vggt", pointmap_size=32, vggt_chunk=8, vggt_overlap=3, min_conf=0.0)
    matcher = V.VggtMatcher(settings, model=tiny)
    images = scene.images[:10]
    calls = []
    chunks = run_multiview_matcher(matcher, images, frame_chunks(10, 8, 3), on_chunk=lambda d, t: calls.append(d))
    assert calls == [1, 2] and [list(c.frames) for c in chunks] == [list(range(8)), list(range(5, 10))]
    for c in chunks:
        assert c.pts.shape == (len(c.frames), 32, 32, 3) and c.conf.shape == (len(c.frames), 32, 32)
        assert np.isfinite(c.pts).all() and (c.pts[..., 2] > 0).all() and (c.conf > 0).all()
        np.testing.assert_allclose(np.linalg.det(c.c2w[:, :3, :3]), 1.0, atol=1e-6)
    # Meta's own decoding on the same network's output (vggt.utils.pose_enc.pose_encoding_to_extri_intri, then
    # vggt.utils.geometry.unproject_depth_map_to_point_map, as its README's recipe): every frame's camera, and its
    # world points sampled onto the chunk's grid, are the chunk's.
    pose_enc, geometry = import_upstream("vggt.utils.pose_enc"), import_upstream("vggt.utils.geometry")
    frames = V.prepare_frames(images)
    for c in chunks:
        with torch.no_grad():
            pred = tiny(torch.from_numpy(frames[list(c.frames)]))
        extrinsics, intrinsics = pose_enc.pose_encoding_to_extri_intri(pred["pose_enc"], image_size_hw=(224, 224))
        np.testing.assert_allclose(np.linalg.inv(c.c2w)[:, :3], extrinsics[0].double().numpy(), atol=1e-5)
        world = geometry.unproject_depth_map_to_point_map(pred["depth"][0], extrinsics[0], intrinsics[0])
        for n in range(len(c.frames)):
            theirs, inside = sample_on_grid(world[n], (224 / 64, 224 / 64), (0, 0), (64, 64), (32, 32))
            ours = c.pts[n] @ c.c2w[n, :3, :3].T + c.c2w[n, :3, 3]
            assert inside.all()
            np.testing.assert_allclose(ours, theirs, rtol=1e-4, atol=1e-5)

    reg = register_chunks(images, chunks, AlignmentSettings(min_conf=0.0))
    np.testing.assert_allclose(reg.c2w[0], np.eye(4), atol=1e-9)
    assert reg.depth.shape == (10, 32, 32) and reg.K[0, 0] > 0 and len(reg.points) > 0
    mono = np.stack([1.0 / np.maximum(d, 1e-3) for d in scene.depth[:10]]).astype(np.float32)
    depth, fits = calibrate_views(mono, "disparity", reg.depth, reg.conf, DepthSettings())
    assert depth.shape == (10, 64, 64) and np.isfinite(depth).all() and len(fits) == 10


@pytest.mark.upstream
def test_checkpoints_load_strictly(tmp_path, tiny):
    from safetensors.torch import save_file

    state = {k: v.clone() for k, v in tiny.state_dict().items()}
    state["track_head.fc.weight"] = torch.zeros(2, 2)                      # VGGT-1B's model.pt carries these
    torch.save(state, tmp_path / "model.pt")
    save_file(state, str(tmp_path / "model.safetensors"))
    for name in ("model.pt", "model.safetensors"):
        loaded = V.load_model(tmp_path / name, build=tiny_vggt_unseeded)
        for key, value in tiny.state_dict().items():
            assert torch.equal(loaded.state_dict()[key], value), key
    del state["depth_head.norm.weight"]
    torch.save(state, tmp_path / "broken.pt")
    with pytest.raises(MatchingError, match="do not fit VGGT-1B.*depth_head.norm.weight"):
        V.load_model(tmp_path / "broken.pt", build=tiny_vggt_unseeded)
    with pytest.raises(MatchingError, match="does not exist"):
        V.VggtMatcher(MatchingSettings(backend="vggt", checkpoint=str(tmp_path / "none.pt")))


def tiny_vggt_unseeded():
    return tiny_vggt(seed=99)


@pytest.mark.upstream
def test_bench_registration_counts_forward_passes(tmp_path, scene, tiny, small_input, monkeypatch, capsys):
    from flows.cli import main

    torch.save(tiny.state_dict(), tmp_path / "model.pt")
    monkeypatch.setattr(V, "build_model", tiny_vggt_unseeded)
    (tmp_path / "c.yaml").write_text(json.dumps({"matching": {"checkpoint": str(tmp_path / "model.pt"),
                                                              "vggt_chunk": 8, "vggt_overlap": 3, "min_conf": 0.0},
                                                 "alignment": {"min_conf": 0.0}}))
    code = main(["bench", "registration", "--synthetic", "0", "--plan", "tiny", "--size", "64", "--matcher", "vggt",
                 "--pointmap-size", "32", "--config", str(tmp_path / "c.yaml"), "--json"])
    row = json.loads(capsys.readouterr().out)
    assert code == 0 and row["status"] == "ok"
    assert row["matcher"] == "vggt" and row["frames"] == 13 and row["chunks"] == 2 and row["matcher_calls"] == 2
    assert row["pairs"] == 0 and row["weight_free"] is False
