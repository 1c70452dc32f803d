"""The ablation's scenes: a synthetic scene rendered along a plan with its training frames distorted as an LVDM would
(`ablation_scene`), the same on a Gaussian ground truth deformed exactly as the field models (`gaussian_scene`), and
which held-out pixels the input view sees (`input_seen_masks`)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch

from lift_core.alignment import merge_point_cloud
from lift_core.cameras import in_image, pixel_rays, project_points, scale_intrinsics
from lift_core.config import DistortionSettings, RenderSettings, SceneSettings, TrainingSettings, TrajectorySettings
from lift_core.evaluation.ablation.offsets import SceneDeformation, TrueOffsets
from lift_core.evaluation.ablation.variants import variant_settings
from lift_core.splatting.gaussians import from_points
from lift_core.splatting.render import View, render_view
from lift_core.splatting.trainer import Trainer, scene_extent


@dataclass
class AblationScene:
    clean: list[View]          # training poses, undistorted
    distorted: list[View]      # the same poses, corrupted as an LVDM would
    test: list[View]           # held-out poses, undistorted
    points: np.ndarray
    colours: np.ndarray
    extent: float
    true_field: torch.nn.Module     # the distortion's exact offsets in the field's call (`TrueOffsets`,
                                    # or `SceneDeformation` on a Gaussian scene)


def ablation_scene(seed: int, trajectory: TrajectorySettings, size: int, distortion: DistortionSettings,
                   holdout: int = 5) -> AblationScene:
    """Render synthetic scene `seed` along the plan at size x size, every `holdout`-th view held out clean, the others
    distorted by `distortion`; see the package docstring."""
    from lift_core.generation.oracle import corrupted_view
    from lift_core.synthetic import default_intrinsics, make_scene, render
    from lift_core.trajectory import plan_trajectory

    plan = plan_trajectory(trajectory)
    settings = RenderSettings(width=size, height=size, supersample=2)
    scene = make_scene(SceneSettings(seed=seed))
    K = default_intrinsics(settings)
    Kt = torch.from_numpy(K).float()
    clean, distorted, test, depth, c2w_train, images, displacements = [], [], [], [], [], [], []
    for v in range(plan.num_views):
        held_out = v > 0 and v % holdout == 0
        frame = None if held_out else corrupted_view(scene, plan.c2w[v], K, settings, plan.stamps[v], distortion, v,
                                                     plan.c2w[0])
        view = render(scene, plan.c2w[v], K, settings) if held_out else frame.clean
        c2w = torch.from_numpy(plan.c2w[v]).float()
        stamp = torch.from_numpy(plan.stamps[v]).float()
        true_depth = torch.from_numpy(view.depth).float()

        def as_view(rgb, c2w=c2w, stamp=stamp, true_depth=true_depth, is_input=v == 0):
            return View(torch.from_numpy(rgb).float() / 255.0, c2w, Kt, stamp, true_depth, is_input)

        if held_out:
            test.append(as_view(view.rgb))
            continue
        clean.append(as_view(view.rgb))
        distorted.append(as_view(frame.rgb))
        displacements.append(frame.displacement)
        depth.append(cv2.resize(view.depth, (size // 2, size // 2), interpolation=cv2.INTER_NEAREST))
        c2w_train.append(plan.c2w[v])
        images.append(view.rgb)
    depth = np.stack(depth)
    K_half = scale_intrinsics(K, (size, size), (size // 2, size // 2))
    median = float(np.median(depth[depth > 0]))
    points, colours = merge_point_cloud(np.stack(images), np.stack(c2w_train), K_half, depth,
                                        np.ones_like(depth), 0.5, 0.03 * median)
    return AblationScene(clean, distorted, test, points, colours, scene_extent(plan.c2w[:, :3, 3], 0.1 * median),
                         TrueOffsets(distorted, displacements))


def gaussian_scene(scene: AblationScene, settings: TrainingSettings, distortion: DistortionSettings) -> AblationScene:
    """The ablation on a Gaussian ground truth: the Gaussians the `clean` variant trains on `scene` are the scene; its
    clean, distorted and held-out views are their renders at the same poses, the distorted ones deformed by
    `SceneDeformation` (`distortion`: displacement_px, displacement_cells and seed of its two fields). Depth
    supervision stays the clean renders' depth, as in `ablation_scene`."""
    from lift_core.generation.oracle import axis_fields

    truth, _ = Trainer(from_points(scene.points, scene.colours), scene.clean, variant_settings(settings, "clean"),
                       scene.extent).train()
    view = next(v for v in scene.clean if v.is_input)
    H, W = view.image.shape[:2]
    a, b, scale = axis_fields(distortion, W, H)
    deformation = SceneDeformation(np.concatenate([a, b], -1) * scale, view.c2w.double().numpy(),
                                   view.K.double().numpy())
    background = torch.tensor(settings.background)

    def rendered(v: View, offsets: dict | None = None, depth: torch.Tensor | None = None) -> View:
        out = render_view(truth, v, background, offsets)
        own = torch.where(out.alpha > 0.5, out.depth, torch.zeros_like(out.depth))
        return replace(v, image=out.rgb.clamp(0, 1), depth=own if depth is None else depth)

    with torch.no_grad():
        clean = [rendered(v) for v in scene.clean]
        distorted = [rendered(v, deformation(truth.means, v.stamp), c.depth) for v, c in zip(scene.clean, clean)]
        test = [rendered(v) for v in scene.test]
    return AblationScene(clean, distorted, test, scene.points, scene.colours, scene.extent, deformation)


def input_seen_masks(views: list[View], input_view: View, tolerance: float = 0.03) -> list[torch.Tensor]:
    """The pixels [H, W] of each view whose surface the input view sees: the view's depth unprojected lands inside
    the input frame, in front of it, within `tolerance` (relative) of the input view's depth there (not hidden
    behind something nearer). What one image can tell about a scene; the rest only generated frames show. Needs the
    depth of every view and of the input view (0 = unknown: not seen)."""
    reference = input_view.depth.double().numpy()
    H0, W0 = reference.shape
    c2w0, K0 = input_view.c2w.double().numpy(), input_view.K.double().numpy()
    masks = []
    for view in views:
        depth = view.depth.double().numpy()
        H, W = depth.shape
        rays = pixel_rays(view.K.double().numpy(), W, H).reshape(-1, 3)
        c2w = view.c2w.double().numpy()
        world = (rays * depth.reshape(-1, 1)) @ c2w[:3, :3].T + c2w[:3, 3]
        uv, z = project_points(world, c2w0, K0)
        inside = (depth.reshape(-1) > 0) & in_image(uv, z, W0, H0)
        px = uv[inside].astype(int)
        there = reference[px[:, 1], px[:, 0]]
        seen = inside.copy()
        seen[inside] = (there > 0) & (np.abs(there - z[inside]) <= tolerance * z[inside])
        masks.append(torch.from_numpy(seen.reshape(H, W)))
    return masks
