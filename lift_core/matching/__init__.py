"""Pointmap matchers behind one protocol (`Matcher`) and the pair graphs they are run on."""

from lift_core.matching.base import Matcher, MatchingError, PairPointmaps, check_images, run_matcher
from lift_core.matching.pairs import pair_graph

__all__ = ["Matcher", "MatchingError", "PairPointmaps", "check_images", "make_matcher", "pair_graph", "run_matcher"]


def make_matcher(settings) -> Matcher:
    """Return the matcher named by `settings.backend` (MatchingSettings). The oracle is built by callers that hold
    the ground truth."""
    if settings.backend == "flow":
        from lift_core.matching.flow import FlowMatcher

        return FlowMatcher(settings.pointmap_size, settings.image_size, settings.focal_prior_px,
                           min_conf=0.0 if settings.min_conf is None else settings.min_conf)
    if settings.backend == "mast3r":
        from lift_core.matching.mast3r import Mast3rMatcher

        return Mast3rMatcher(settings)
    raise MatchingError(f"matching.backend {settings.backend!r} needs ground truth; build OracleMatcher directly")
