"""The paper's distortion-field ablation on synthetic ground truth (docs/ablation.md): a synthetic scene's views along a
plan, the training frames corrupted by the oracle's LVDM-like displacement (growing with the stamp distance, zero at
the input view), every `holdout`-th view held out and scored CLEAN, so a model that learns the distortions into its
canonical Gaussians loses PSNR. All variants share the initial points (the true depth of the clean views,
voxel-merged), the depth supervision (the true z-depth of each training pose) and the iteration budget. The diagnostic
`true-offsets` trains the distortion stage with the displacement's exact offsets (`TrueOffsets`) instead of a learned
field: the most a perfect field could recover in the same budget. On a Gaussian scene (`gaussian_scene`) the Gaussians
trained on the clean frames are the ground truth and the training frames are their renders deformed in 3-D by
`SceneDeformation`, a distortion exactly of the form the distortion field models.
"""

from lift_core.evaluation.ablation.offsets import ExactOffsets, SceneDeformation, TrueOffsets
from lift_core.evaluation.ablation.run import synthetic_ablation
from lift_core.evaluation.ablation.scenes import AblationScene, ablation_scene, gaussian_scene, input_seen_masks
from lift_core.evaluation.ablation.variants import (
    ABLATION_VARIANTS,
    DIAGNOSTIC_VARIANTS,
    PUBLISHED_INPUT_SHARE,
    ablation_settings,
    input_view_weight,
    variant_settings,
)

__all__ = ["ABLATION_VARIANTS", "DIAGNOSTIC_VARIANTS", "PUBLISHED_INPUT_SHARE", "AblationScene", "ExactOffsets",
           "SceneDeformation", "TrueOffsets", "ablation_scene", "ablation_settings", "gaussian_scene",
           "input_seen_masks", "input_view_weight", "synthetic_ablation", "variant_settings"]
