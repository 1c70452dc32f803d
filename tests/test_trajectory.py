"""Articulated trajectory planner: counts, tree structure, poses and stamps; camera-path files of a user's clips."""

import numpy as np
import pytest

from lift_core.cameras import rotation_angle_deg
from lift_core.config import TrajectorySettings
from lift_core.trajectory import (
    CameraPathError,
    camera_path,
    camera_path_poses,
    direction_motion,
    paper_frame_count,
    plan_trajectory,
)


@pytest.fixture(scope="module")
def official():
    return plan_trajectory(TrajectorySettings.model_validate("official"))


def test_official_plan_counts(official):
    s = official.summary()
    assert (s["clips"], s["views"], s["levels"], s["chain_pairs"]) == (16, 241, 2, 240)
    assert s["directions"] == ["left", "right", "up", "down"]


def test_chain_pairs_count_is_views_minus_one_and_are_tree_edges(official):
    pairs = official.chain_pairs()
    assert len(pairs) == official.num_views - 1
    assert len({v for _, v in pairs}) == len(pairs)            # every view but the input has one predecessor
    for clip in official.clips:                                 # and it is the previous frame on its clip
        for a, b in zip(clip.views[:-1], clip.views[1:]):
            assert official.predecessor[b] == a


def test_clip_anchor_is_parent_last_frame_and_backtracking_skipped(official):
    for clip in official.clips:
        if clip.level == 1:
            assert clip.parent is None and clip.anchor == 0
        else:
            parent = official.clip(clip.parent)
            assert clip.anchor == parent.views[-1]
            assert {parent.direction, clip.direction} not in ({"left", "right"}, {"up", "down"})
    assert [c.id for c in official.clips if c.parent == "left"] == ["left/left", "left/up", "left/down"]


def test_without_skipping_and_with_three_levels():
    base = {"preset": "official", "frames_per_clip": 3}
    assert len(plan_trajectory(TrajectorySettings.model_validate({**base, "skip_backtracking": False})).clips) == 4 + 16
    plan = plan_trajectory(TrajectorySettings.model_validate({**base, "levels": 3}))
    assert len(plan.clips) == 4 + 12 + 36 and plan.num_views == 52 * 2 + 1


def test_input_view_is_identity_and_stamps_normalised(official):
    assert np.array_equal(official.c2w[0], np.eye(4))
    assert np.array_equal(official.stamps[0], [0.0, 0.0])
    assert official.stamps.min() == -1.0 and official.stamps.max() == 1.0
    end_left = official.clip("left/left").views[-1]
    assert np.allclose(official.stamps[end_left], [-1.0, 0.0])
    end_up_of_left = official.clip("left/up").views[-1]
    assert np.allclose(official.stamps[end_up_of_left], [-0.5, -0.5])


def test_orbit_keeps_looking_at_pivot_and_turns_the_official_angle(official):
    end = official.clip("left").views[-1]
    c2w = official.c2w[end]
    pivot = np.array([0.0, 0.0, 0.8])
    to_pivot = pivot - c2w[:3, 3]
    assert np.allclose(c2w[:3, 2], to_pivot / np.linalg.norm(to_pivot))
    assert np.linalg.norm(to_pivot) == pytest.approx(0.8)
    assert c2w[0, 3] < 0                                         # left is -x
    assert rotation_angle_deg(np.eye(3), c2w[:3, :3]) == pytest.approx(84.375)


def test_translation_clip_moves_up_without_rotating(official):
    clip = official.clip("up")
    c2w = official.c2w[clip.views[-1]]
    assert np.allclose(c2w[:3, :3], np.eye(3))
    assert np.allclose(c2w[:3, 3], [0.0, -15 * 0.0875, 0.0])    # OpenCV y is down, so up is -y


def test_clip_c2w_is_relative_to_anchor(official):
    clip = official.clip("left/up")
    rel = official.clip_c2w(clip)
    assert np.allclose(rel[0], np.eye(4))
    up = TrajectorySettings.model_validate("official").directions[2]
    assert np.allclose(rel[5], direction_motion(up, 5))


def test_paper_formula():
    assert paper_frame_count(1, 4) == 4 and paper_frame_count(2, 4) == 11


# --- camera-path files -----------------------------------------------------------------------------------------------

def _write(tmp_path, document, name="path.json"):
    import json

    path = tmp_path / name
    path.write_text(json.dumps(document))
    return path


def _from_file(path, **settings):
    return plan_trajectory(TrajectorySettings(file=str(path), **settings))


def test_a_preset_written_as_a_camera_path_reads_back_as_the_same_plan(official, tmp_path):
    document = camera_path(official)
    assert document["format"] == "lift3d-camera-path" and len(document["clips"]) == 16
    plan = _from_file(_write(tmp_path, document))
    assert [(c.id, c.level, c.direction, c.parent, c.views) for c in plan.clips] == \
        [(c.id, c.level, c.direction, c.parent, c.views) for c in official.clips]
    np.testing.assert_allclose(plan.c2w, official.c2w, atol=1e-11)
    np.testing.assert_array_equal(plan.stamps, official.stamps)
    np.testing.assert_array_equal(plan.predecessor, official.predecessor)
    # Directions left out are read off the motion, and give the same stamps.
    for clip in document["clips"]:
        del clip["direction"]
    again = _from_file(_write(tmp_path, document, "bare.json"))
    assert [c.direction for c in again.clips] == [c.direction for c in official.clips]
    np.testing.assert_array_equal(again.stamps, official.stamps)


def test_a_clip_removed_by_hand_leaves_the_rest_of_the_tree(official, tmp_path):
    document = camera_path(official)
    document["clips"] = [c for c in document["clips"] if c["id"] != "up/left"]
    plan = _from_file(_write(tmp_path, document))
    s = plan.summary()
    assert (s["clips"], s["views"], s["chain_pairs"]) == (15, 226, 225)
    assert "up/left" not in [c.id for c in plan.clips]


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["clips"][1]["poses"][3][0].__setitem__(0, 1.5), r"clip 'right', frame 3: not a rigid"),
    (lambda d: d["clips"][2]["poses"][0][0].__setitem__(3, 0.2), r"clip 'up', frame 0: differs from its anchor"),
    (lambda d: d["clips"][4].__setitem__("parent", "nowhere"), r"clip 'left/left': parent 'nowhere' is not a clip"),
    (lambda d: d["clips"][5].__setitem__("poses", d["clips"][5]["poses"][:8]), r"clip 'left/up': 8 frames, but"),
    (lambda d: d["clips"][6].__setitem__("anchor_frame", 16), r"clip 'left/down': anchor_frame 16 is not a frame"),
    (lambda d: d["clips"][7].__setitem__("id", "left"), r"clip 'left': the id is used twice"),
])
def test_a_wrong_camera_path_is_refused_naming_clip_and_frame(official, tmp_path, edit, message):
    document = camera_path(official)
    edit(document)
    with pytest.raises(CameraPathError, match=message):
        _from_file(_write(tmp_path, document))


def test_a_nerfstudio_camera_path_becomes_chained_clips_from_its_first_camera(official, tmp_path):
    from lift_core.cameras import axis_angle_to_rotmat, c2w_to_nerfstudio, make_c2w

    left = official.clip("left")
    poses = official.c2w[list(left.views) + list(official.clip("left/up").views[1:])]       # 31 cameras
    world = make_c2w(axis_angle_to_rotmat([0.3, 1.0, -0.2], 0.7), [1.0, -2.0, 0.5])      # nerfstudio's own world
    cameras = [{"camera_to_world": c2w_to_nerfstudio(world @ p).reshape(-1).tolist(), "fov": 50, "aspect": 1.5}
               for p in poses]
    plan = _from_file(_write(tmp_path, {"camera_type": "perspective", "camera_path": cameras}), frames_per_clip=11)
    assert [(c.id, c.parent, len(c.views)) for c in plan.clips] == [("path-0", None, 11), ("path-1", "path-0", 11),
                                                                   ("path-2", "path-1", 11)]
    np.testing.assert_allclose(plan.c2w, poses, atol=1e-9)
    directions = [c.direction for c in plan.clips]      # read off each clip's motion (the middle one turns a corner)
    assert directions[0] == "left" and directions[2] == "up"
    np.testing.assert_allclose(camera_path_poses(tmp_path / "path.json"), poses, atol=1e-9)


def test_a_missing_camera_path_names_the_fix(tmp_path):
    with pytest.raises(CameraPathError, match=r"no such file; write one with `lift3d plan --json --poses`"):
        _from_file(tmp_path / "none.json")
    with pytest.raises(ValueError, match="at least one direction"):
        TrajectorySettings(directions=())


def test_a_video_path_is_brought_into_the_registrations_scale(official):
    from lift_core.export import registered_path

    registered = official.c2w.copy()
    registered[:, :3, 3] *= 2.5                      # the registration's world: the plan's at another scale
    poses = official.c2w[list(official.clip("right").views)]
    out = registered_path(poses, official, registered)
    np.testing.assert_allclose(out[:, :3, :3], poses[:, :3, :3])
    np.testing.assert_allclose(out[:, :3, 3], 2.5 * poses[:, :3, 3], rtol=1e-12)
