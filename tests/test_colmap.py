"""COLMAP text models: the real fountain-P11 cameras read right, and written models read back exactly."""

import numpy as np
import pytest

from lift_core.cameras import make_c2w, quat_wxyz_to_rotmat
from lift_core.evaluation.colmap import ColmapError, read_colmap_text, write_colmap_text


def test_fountain_cameras_converge_on_the_fountain(fountain):
    model = read_colmap_text(fountain / "sparse" / "0")
    assert [im.name for im in model.images] == [f"{i:04d}.jpg" for i in range(11)]
    K = model.cameras[1].K()
    assert K[0, 0] == pytest.approx(689.87) and K[1, 2] == pytest.approx(251.8275)
    c2w = np.stack([im.c2w for im in model.images])
    centres, axes = c2w[:, :3, 3], c2w[:, :3, 2]
    # The point closest to all optical axes (least squares) is the fountain: in front of every camera, 8-10 m away.
    A = sum(np.eye(3) - np.outer(a, a) for a in axes)
    b = sum((np.eye(3) - np.outer(a, a)) @ c for a, c in zip(axes, centres))
    target = np.linalg.solve(A, b)
    depth = np.einsum("ij,ij->i", target - centres, axes)
    assert np.all(depth > 6.0) and np.all(depth < 12.0)
    # Consecutive views are neighbours on one arc (no jumps from a wrong quaternion order).
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert steps.max() < 2.5 * np.median(steps)


def test_written_model_reads_back(tmp_path):
    rng = np.random.default_rng(0)
    c2w = make_c2w(quat_wxyz_to_rotmat(rng.normal(size=(5, 4))), rng.normal(size=(5, 3)))
    K = np.array([[100.0, 0, 32], [0, 101.0, 24], [0, 0, 1]])
    names = [f"{i}.png" for i in range(5)]
    write_colmap_text(tmp_path, names, c2w, K, 64, 48)
    model = read_colmap_text(tmp_path)
    assert [im.name for im in model.images] == names
    assert np.abs(np.stack([im.c2w for im in model.images]) - c2w).max() < 1e-9
    assert np.allclose(model.cameras[3].K(), K)


def test_malformed_model_names_file_and_line(tmp_path):
    with pytest.raises(ColmapError, match="cameras.txt: file not found"):
        read_colmap_text(tmp_path)
    (tmp_path / "cameras.txt").write_text("1 PINHOLE 64 48 100 100 32\n")
    with pytest.raises(ColmapError, match=r"cameras.txt:1: PINHOLE takes 4 params, got 3"):
        read_colmap_text(tmp_path)


def _write_binary(folder, cameras, images, model_ids):
    """A COLMAP binary model written byte by byte as COLMAP does (independently of the reader)."""
    import struct

    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "cameras.bin", "wb") as fh:
        fh.write(struct.pack("<Q", len(cameras)))
        for cam in cameras:
            fh.write(struct.pack("<iiQQ", cam.id, model_ids[cam.model], cam.width, cam.height))
            fh.write(struct.pack(f"<{len(cam.params)}d", *cam.params))
    with open(folder / "images.bin", "wb") as fh:
        fh.write(struct.pack("<Q", len(images)))
        for k, (image_id, q, t, camera_id, name) in enumerate(images):
            fh.write(struct.pack("<i7di", image_id, *q, *t, camera_id) + name.encode() + b"\0")
            fh.write(struct.pack("<Q", k))                       # k 2-D points, to skip
            for p in range(k):
                fh.write(struct.pack("<ddq", 1.5 * p, 2.5 * p, p - 1))
    (folder / "rigs.bin").write_bytes(b"\x01newer COLMAP files are ignored")


def test_binary_model_reads_like_the_text_model_of_the_same_cameras(fountain, tmp_path):
    from lift_core.cameras import c2w_to_colmap
    from lift_core.evaluation.colmap import read_colmap

    text = read_colmap_text(fountain / "sparse" / "0")
    images = []
    for im in text.images:
        q, t = c2w_to_colmap(im.c2w)
        images.append((im.id, q, t, im.camera_id, im.name))
    _write_binary(tmp_path / "bin", list(text.cameras.values()), images, {"PINHOLE": 1, "SIMPLE_RADIAL": 2,
                                                                           "OPENCV": 4, "SIMPLE_PINHOLE": 0})
    binary = read_colmap(tmp_path / "bin")
    assert [im.name for im in binary.images] == [im.name for im in text.images]
    assert np.abs(np.stack([im.c2w for im in binary.images]) - np.stack([im.c2w for im in text.images])).max() < 1e-9
    assert np.allclose(binary.cameras[1].K(), text.cameras[1].K())


def test_binary_camera_models_by_id_and_errors(tmp_path):
    from lift_core.evaluation.colmap import CAMERA_MODEL_IDS, CAMERA_MODEL_PARAMS, ColmapCamera, read_colmap

    cams = [ColmapCamera(i + 1, m, 64, 48, tuple(float(10 + j) for j in range(CAMERA_MODEL_PARAMS[m])))
            for i, m in enumerate(CAMERA_MODEL_IDS)]
    ids = {m: i for i, m in enumerate(CAMERA_MODEL_IDS)}
    _write_binary(tmp_path / "all", cams, [(1, (1.0, 0, 0, 0), (0.0, 0, 0), 2, "a.png")], ids)
    model = read_colmap(tmp_path / "all")
    assert [c.model for c in model.cameras.values()] == list(CAMERA_MODEL_IDS)
    assert model.cameras[5].params == tuple(float(10 + j) for j in range(8))          # OPENCV: 8 parameters
    assert np.allclose(model.images[0].c2w, np.eye(4))
    _write_binary(tmp_path / "bad", [cams[0]], [], {"SIMPLE_PINHOLE": 99})
    with pytest.raises(ColmapError, match="unknown model id 99"):
        read_colmap(tmp_path / "bad")
    data = (tmp_path / "all" / "images.bin").read_bytes()
    (tmp_path / "all" / "images.bin").write_bytes(data[:20])
    with pytest.raises(ColmapError, match="ends early"):
        read_colmap(tmp_path / "all")
