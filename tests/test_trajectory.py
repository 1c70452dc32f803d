"""Articulated trajectory planner: counts, tree structure, poses and stamps."""

import numpy as np
import pytest

from lift_core.cameras import rotation_angle_deg
from lift_core.config import TrajectorySettings
from lift_core.trajectory import direction_motion, paper_frame_count, plan_trajectory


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
