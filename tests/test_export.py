"""The run folder's files other tools train from: the COLMAP model carries the registration's points with their
tracks (read by pycolmap, COLMAP's own bindings) and transforms.json names the point cloud as nerfstudio's
dataparser reads it (`ply_file_path`, relative to the folder; nerfstudio 1.x nerfstudio_dataparser.py)."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
from plyfile import PlyData

from lift_core.alignment import Registration
from lift_core.cameras import make_c2w, nerfstudio_to_c2w
from lift_core.evaluation.colmap import write_colmap_text
from lift_core.export import point_tracks, write_point_cloud, write_transforms_json


def plane_registration(h=24, w=32, views=3):
    """Views side by side looking at the plane z = 4 (true depth maps), and points on the plane: a 5 x 5 grid every
    view sees, one point only the first view sees, one point behind every camera."""
    K = np.array([[30.0, 0, w / 2], [0, 30.0, h / 2], [0, 0, 1]])
    c2w = np.stack([make_c2w(np.eye(3), np.array([0.3 * v, 0.0, 0.0])) for v in range(views)])
    depth = np.full((views, h, w), 4.0, np.float32)
    gx, gy = np.meshgrid(np.linspace(0.0, 0.6, 5), np.linspace(-0.5, 0.5, 5))
    grid = np.stack([gx.ravel(), gy.ravel(), np.full(25, 4.0)], -1)
    only_first = np.array([[-2.0, 0.0, 4.0]])          # x/z = -0.5: inside view 0 only (its image spans +-0.53)
    behind = np.array([[0.0, 0.0, -3.0]])
    points = np.concatenate([grid, only_first, behind]).astype(np.float32)
    colours = (np.arange(len(points) * 3).reshape(-1, 3) % 256).astype(np.uint8)
    return Registration(c2w, K, depth, np.ones_like(depth), points, colours)


def test_points_and_tracks_read_back_by_pycolmap(tmp_path):
    reg = plane_registration()
    W, H = 64, 48                                        # frames at twice the pointmap resolution
    tracks = point_tracks(reg, W, H)
    K = reg.K * np.array([[2.0], [2.0], [1.0]])
    write_colmap_text(tmp_path, [f"{v:04d}.png" for v in range(3)], reg.c2w, K, W, H, tracks)
    model = pycolmap.Reconstruction(str(tmp_path))
    assert model.num_points3D() == 27 and model.num_images() == 3
    lengths = {pid: len(p.track.elements) for pid, p in model.points3D.items()}
    assert [lengths[k] for k in range(1, 26)] == [3] * 25      # the grid: seen by every view
    assert lengths[26] == 1 and lengths[27] == 0               # one view only; behind every camera: none
    assert [e.image_id for e in model.points3D[26].track.elements] == [1]
    for pid, point in model.points3D.items():
        np.testing.assert_allclose(point.xyz, reg.points[pid - 1], atol=1e-5)
        assert tuple(point.color) == tuple(reg.colours[pid - 1])
        for element in point.track.elements:
            observed = model.images[element.image_id].points2D[element.point2D_idx]
            assert observed.point3D_id == pid
            # the observation is the centre of the pointmap pixel (2 x 2 frame pixels) the point projects into
            cam = point.xyz - reg.c2w[element.image_id - 1, :3, 3]
            projected = (K @ cam)[:2] / cam[2]
            assert np.abs(projected - observed.xy).max() <= 1.0 + 1e-6
        if lengths[pid]:
            assert 0 <= point.error <= np.sqrt(2) + 1e-6


def test_a_depth_that_disagrees_leaves_the_view_out_of_the_track():
    reg = plane_registration()
    reg.depth[1] *= 1.1                                  # view 1's depth 10 % off: beyond the 2 % tolerance
    tracks = point_tracks(reg, 32, 24)
    assert 1 not in set(tracks.image.tolist()) and {0, 2} <= set(tracks.image.tolist())


def test_transforms_json_names_the_point_cloud_in_the_cameras_frame(tmp_path):
    reg = plane_registration()
    write_point_cloud(tmp_path / "points.ply", reg.points, reg.colours)
    names = [f"frames/{v:04d}.png" for v in range(3)]
    write_transforms_json(tmp_path / "transforms.json", names, reg.c2w, reg.K, 32, 24, ply="points.ply")
    meta = json.loads((tmp_path / "transforms.json").read_text())
    # the keys nerfstudio's dataparser reads (camera model, intrinsics, size, frames) and the top-level
    # ply_file_path, which it resolves against the dataset folder
    for key in ("camera_model", "fl_x", "fl_y", "cx", "cy", "w", "h", "frames", "ply_file_path"):
        assert key in meta
    ply = PlyData.read(str(tmp_path / meta["ply_file_path"]))["vertex"]
    xyz = np.stack([ply["x"], ply["y"], ply["z"]], -1)
    assert {"red", "green", "blue"} <= {p.name for p in ply.properties}
    np.testing.assert_allclose(xyz, reg.points, atol=1e-6)
    # the points are in the world of transform_matrix: through frame 0's camera the grid lands inside the image
    c2w = nerfstudio_to_c2w(np.array(meta["frames"][0]["transform_matrix"]))
    cam = (xyz[:25] - c2w[:3, 3]) @ c2w[:3, :3]
    u = meta["fl_x"] * cam[:, 0] / cam[:, 2] + meta["cx"]
    v = meta["fl_y"] * cam[:, 1] / cam[:, 2] + meta["cy"]
    assert np.all(cam[:, 2] > 0) and np.all((u >= 0) & (u < meta["w"]) & (v >= 0) & (v < meta["h"]))
