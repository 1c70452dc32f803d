"""Pair graphs: counts and structure of chain, star, window-K and complete."""

import pytest

from lift_core.config import TrajectorySettings
from lift_core.matching.pairs import chain_predecessor, pair_graph
from lift_core.trajectory import plan_trajectory


def test_chain_pairs_count_is_frames_minus_one_on_the_plan_tree():
    plan = plan_trajectory(TrajectorySettings.model_validate("official"))
    pairs = pair_graph("chain", plan.predecessor)
    assert len(pairs) == plan.num_views - 1 == 240
    assert pairs == plan.chain_pairs()


def test_star_window_and_complete_counts():
    pred = chain_predecessor(10)
    assert pair_graph("star", pred) == [(0, v) for v in range(1, 10)]
    assert len(pair_graph("complete", pred)) == 45
    window = pair_graph("window-3", pred)
    assert len(window) == 9 + 8 + 7 and all(1 <= j - i <= 3 for i, j in window)


def test_window_follows_the_tree_not_the_index():
    plan = plan_trajectory(TrajectorySettings.model_validate({"preset": "official", "frames_per_clip": 3}))
    first_of_right = plan.clip("right").views[1]
    ancestors = [i for i, j in pair_graph("window-2", plan.predecessor) if j == first_of_right]
    assert ancestors == [0]          # its index neighbour (the last view of `left`) is not an ancestor


@pytest.mark.parametrize("name", ["chains", "window-0", "window-x", "swin-3", ""])
def test_unknown_graph_names_the_allowed_ones(name):
    with pytest.raises(ValueError, match="allowed: chain, star, window-K"):
        pair_graph(name, chain_predecessor(3))
