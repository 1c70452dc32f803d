"""The ablation's variants and their training settings: the paper's table (`ABLATION_VARIANTS`), diagnostics outside
it (`DIAGNOSTIC_VARIANTS`), the budget and the published code's input-view share."""

from __future__ import annotations

from lift_core.config import TrainingSettings, load_config

ABLATION_VARIANTS: dict[str, dict] = {
    "clean": {"use_distortion_field": False},          # trained on undistorted frames: the upper bound
    "vanilla": {"use_distortion_field": False},
    "distortion-aware": {},
    "no-l-distort": {"use_l_distort": False},
    "one-axis-stamp": {"one_axis_stamp": True},
    "no-depth": {"use_depth": False},
}
# Not part of the paper's table (not run by --ablation): the distortion stage with the true offsets, an upper bound;
# a field whose offsets are exactly zero at the input stamp instead of pulled there by L_distort ("field": settings of
# the distortion field).
DIAGNOSTIC_VARIANTS: dict[str, dict] = {"true-offsets": {"use_l_distort": False},
                                        "anchored-field": {"use_l_distort": False, "field": {"input_anchored": True}}}
# The published code appends 50 copies of the input view to its 241 training views: the input view is drawn 51 times
# in 291.
PUBLISHED_INPUT_SHARE = 51 / 291


def input_view_weight(train_views: int, share: float = PUBLISHED_INPUT_SHARE) -> float:
    """The sampling weight (TrainingSettings.input_view_weight) that draws the input view with probability `share`
    among `train_views` views (the input view one of them)."""
    if train_views < 2 or not 0 < share < 1:
        raise ValueError(f"input view weight: needs at least 2 training views and a share in (0, 1), got "
                         f"{train_views} views and share {share}")
    return max(share * (train_views - 1) / (1 - share), 1.0)


def ablation_settings(iterations: int, train_views: int, w_distort: float = 0.01, vanilla_iterations: int | None = None,
                      device: str = "auto") -> TrainingSettings:
    """The ablation's training settings: the `ablation` preset's (configs/ablation.yaml: the field at 10x the paper's
    learning rates, since it trains a few hundred iterations instead of 14k), `iterations` in all, `vanilla_iterations`
    of them vanilla (default half; the paper: 3k of 3k + 14k), then with the field; densifying until the field stage;
    the input view of the `train_views` drawn as often as in the published code."""
    half = iterations // 2 if vanilla_iterations is None else vanilla_iterations
    if not 0 < half <= iterations:
        raise ValueError(f"ablation: vanilla iterations {half} must be in 1..{iterations} (the iterations in all)")
    preset = load_config("ablation").training
    return preset.model_copy(update={
        "vanilla_iterations": half, "distortion_iterations": iterations - half, "device": device,
        "w_distort": w_distort, "input_view_weight": input_view_weight(train_views),
        "densification": preset.densification.model_copy(update={"stop": half})})


def variant_settings(settings: TrainingSettings, name: str) -> TrainingSettings:
    """The training settings of variant `name` (ABLATION_VARIANTS or DIAGNOSTIC_VARIANTS) on the common `settings`:
    variants without a field train vanilla for the whole budget."""
    update = dict({**ABLATION_VARIANTS, **DIAGNOSTIC_VARIANTS}[name])
    if update.get("use_distortion_field") is False:
        update.update(vanilla_iterations=settings.vanilla_iterations + settings.distortion_iterations,
                      distortion_iterations=0)
    if "field" in update:
        update["field"] = settings.field.model_copy(update=update["field"])
    return settings.model_copy(update=update)
