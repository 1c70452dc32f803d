"""Pointmap matchers behind one protocol (`Matcher`) and the pair graphs they are run on."""

from lift_core.matching.base import Matcher, MatchingError, PairPointmaps, check_images, run_matcher
from lift_core.matching.pairs import pair_graph

__all__ = ["Matcher", "MatchingError", "PairPointmaps", "check_images", "pair_graph", "run_matcher"]
