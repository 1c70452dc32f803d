"""Splatting benchmarks.

- Real photographs: train on a COLMAP scene's views with their true cameras, score held-out views. Initial points are
  triangulated by the flow matcher on consecutive training views with the true cameras.
- The paper's ablation on synthetic ground truth (`synthetic_ablation`): a synthetic scene's views along a plan, the
  training frames corrupted by the oracle's LVDM-like displacement (growing with the stamp distance, zero at the input
  view), every `holdout`-th view held out and scored CLEAN, so a model that learns the distortions into its canonical
  Gaussians loses PSNR. All variants share the initial points (the true depth of the clean views, voxel-merged), the
  depth supervision (the true z-depth of each training pose) and the iteration budget. A diagnostic variant,
  `true-offsets`, trains the distortion stage with the displacement's exact offsets (`TrueOffsets`) instead of a
  learned field: the most a perfect field could recover in the same budget.
- The same ablation on a Gaussian scene (`gaussian_scene`): the Gaussians trained on the clean frames are the ground
  truth, and the training frames are their renders deformed in 3-D by `SceneDeformation`, offsets linear in the stamp:
  a distortion exactly of the form the distortion field models, which the image-space displacement is not.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from lift_core.alignment import merge_point_cloud
from lift_core.cameras import in_image, pixel_rays, project_points, scale_intrinsics
from lift_core.config import (
    DistortionSettings,
    EvaluationSettings,
    RenderSettings,
    SceneSettings,
    TrainingSettings,
    TrajectorySettings,
)
from lift_core.evaluation.metrics import image_scores, lpips_models, masked_psnr
from lift_core.evaluation.protocol import median_depth, refine_pose
from lift_core.evaluation.registration import GroundTruthScene
from lift_core.matching.flow import FlowMatcher
from lift_core.splatting.gaussians import from_points
from lift_core.splatting.render import View, render_view
from lift_core.splatting.trainer import Trainer, scene_extent


def triangulated_points(scene: GroundTruthScene, views: list[int], pointmap_size: int = 96):
    """Points [M, 3] and colours [M, 3] uint8 triangulated from flow between consecutive `views` with the true
    cameras (metric, in the scene's frame)."""
    matcher = FlowMatcher(pointmap_size, max(scene.images.shape[1:3]))
    pairs = list(zip(views[:-1], views[1:]))
    pms = matcher.match(scene.images, pairs, K=scene.K, w2c=np.linalg.inv(scene.c2w))
    h, w = pms[0].conf_i.shape
    H, W = scene.images.shape[1:3]
    K_pm = scale_intrinsics(scene.K, (W, H), (w, h))
    depth = np.stack([pm.pts_i[..., 2] for pm in pms]).astype(np.float32)
    index = [i for i, _ in pairs]
    valid = depth[depth > 0]
    return merge_point_cloud(scene.images[index], scene.c2w[index], K_pm, depth, np.stack([pm.conf_i for pm in pms]),
                             0.3, 0.005 * float(np.median(valid)))


def to_view(scene: GroundTruthScene, v: int) -> View:
    return View(torch.from_numpy(scene.images[v]).float() / 255.0, torch.from_numpy(scene.c2w[v]).float(),
                     torch.from_numpy(scene.K).float())


def score_views(gaussians, views: list[View], background: torch.Tensor,
                seen: list[torch.Tensor] | None = None, refine: EvaluationSettings | None = None) -> dict:
    """PSNR, SSIM and LPIPS (AlexNet; None when its weights are not installed) of the Gaussians on `views`, means over
    the views (no distortion offsets). With `seen` (one [H, W] mask a view, `input_seen_masks`), also
    "psnr_input_seen": the PSNR of the squared error pooled over the masked pixels of all the views. With `refine`
    (refine_iterations > 0), the paper's protocol: each view's pose is first refined against the frozen Gaussians
    (`protocol.refine_pose`), the scores are those at the refined poses, and the same scores at the true poses come
    as "<key>_before"."""
    scored = {"": views}
    if refine is not None and refine.refine_iterations > 0:
        scored = {"_before": views, "": []}
        for v in views:
            c2w = v.c2w.double().numpy()
            refined, _ = refine_pose(gaussians, v.image, v.K.double().numpy(), c2w, refine, background,
                                     median_depth(gaussians, np.linalg.inv(c2w)))
            scored[""].append(replace(v, c2w=torch.from_numpy(refined).float()))
    lpips = lpips_models(("alex",))
    row = {}
    for suffix, posed in scored.items():
        with torch.no_grad():
            renders = [render_view(gaussians, v, background).rgb.clamp(0, 1) for v in posed]
        scores = [image_scores(r, v.image, lpips) for r, v in zip(renders, posed)]
        row.update({key + suffix: None if scores[0][key] is None else float(np.mean([s[key] for s in scores]))
                    for key in ("psnr", "ssim", "lpips")})
        if seen is not None:
            row["psnr_input_seen" + suffix] = masked_psnr(renders, [v.image for v in posed], seen)
    return row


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


def splat_benchmark(scene: GroundTruthScene, test: list[int], settings: TrainingSettings,
                    max_seconds: float | None) -> dict:
    """Train vanilla 3DGS on all views but `test`; return the benchmark row with the PSNR-over-time curve."""
    start = time.perf_counter()
    train = [v for v in range(len(scene.images)) if v not in test]
    points, colours = triangulated_points(scene, train)
    gaussians = from_points(points, colours)
    test_views = [to_view(scene, v) for v in test]
    trainer = Trainer(gaussians, [to_view(scene, v) for v in train], settings, scene_extent(scene.c2w[train, :3, 3]),
                      eval_views=test_views)
    remaining = None if max_seconds is None else max_seconds - (time.perf_counter() - start)
    result, log = trainer.train(max_seconds=remaining)
    return {"variant": "vanilla", "train_views": len(train), "test_views": len(test), "iterations": trainer.step,
            **score_views(result, test_views, torch.tensor(settings.background)),
            "seconds": round(time.perf_counter() - start, 1), "gaussians": len(result), "initial_points": len(points),
            "device": log["device"],
            "curve": [{"step": e["step"], "seconds": e["seconds"], "psnr": round(e.get("psnr", float("nan")), 3)}
                      for e in log["eval"]]}


# --- the paper's ablation on synthetic data ------------------------------------------------------------------------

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
    """The ablation's training settings: `iterations` in all, `vanilla_iterations` of them vanilla (default half; the
    paper: 3k of 3k + 14k), then with the field; densifying until the field stage. The field trains a few hundred
    iterations here instead of 14k, so at 10x the paper's field learning rates (at 1x it learns only a
    stamp-independent offset in 400 iterations; docs/splatting.md), and the input view of the `train_views` is drawn as
    often as in the published code."""
    half = iterations // 2 if vanilla_iterations is None else vanilla_iterations
    if not 0 < half <= iterations:
        raise ValueError(f"ablation: vanilla iterations {half} must be in 1..{iterations} (the iterations in all)")
    return TrainingSettings(vanilla_iterations=half, distortion_iterations=iterations - half, sh_degree=0,
                            eval_every=10**9, device=device,
                            w_distort=w_distort, lr_field_planes=1.6e-2, lr_field_mlp=1.6e-3, checkpoint_every=10**9,
                            input_view_weight=input_view_weight(train_views),
                            densification={"start": 100, "stop": half, "every": 100, "reset_opacity_every": 10**9},
                            field={"spatial_resolution": 32, "multires": [1, 2], "stamp_resolution": 9,
                                   "features": 16, "hidden": 32})


def read_at_pixels(field: torch.Tensor, uv: np.ndarray) -> torch.Tensor:
    """Bilinear values [N, C] of a pixel field [1, C, H, W] at image points uv [N, 2] (pixel centres at +0.5; beyond
    the border, the border's values)."""
    H, W = field.shape[2:]
    grid = torch.from_numpy(uv / [W, H] * 2 - 1).float().view(1, -1, 1, 2)
    return F.grid_sample(field, grid, align_corners=False, padding_mode="border")[0, :, :, 0].T


class ExactOffsets(torch.nn.Module):
    """A distortion's exact offsets in the distortion field's call, in place of a learned field: nothing to learn,
    nothing to regularise. Subclasses give the offsets at one stamp (`at`); the call takes one stamp [2] or several
    [S, 2], as the field's does."""

    def at(self, means: torch.Tensor, stamp: torch.Tensor) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def forward(self, means: torch.Tensor, stamps: torch.Tensor) -> dict[str, torch.Tensor]:
        if stamps.dim() == 1:
            return self.at(means, stamps)
        each = [self.at(means, stamp) for stamp in stamps]
        return {name: torch.stack([o[name] for o in each]) for name in each[0]}

    def regularisers(self) -> dict[str, torch.Tensor]:
        return {"plane_tv": torch.zeros(()), "stamp_smoothness": torch.zeros(())}


class TrueOffsets(ExactOffsets):
    """The exact per-frame position offsets of the benchmark's displacement, in place of a learned distortion field (a
    diagnostic, not a method). A Gaussian whose mean projects to pixel u of a frame moves, at the same camera depth, to
    u - d(u), where the corrupted frame shows it (d: that frame's displacement, `generation.oracle.displacement`).
    Frames are looked up by their stamp: frames sharing one (a plan's corner reached along two chains) must share the
    pose and the displacement."""

    def __init__(self, views: list[View], displacements: list[np.ndarray]):
        super().__init__()
        self.frames = {}
        for view, d in zip(views, displacements, strict=True):
            key = tuple(view.stamp.tolist())
            d = torch.from_numpy(d).permute(2, 0, 1)[None].float()
            if key in self.frames:
                seen, seen_d = self.frames[key]
                if not (torch.equal(seen.c2w, view.c2w) and torch.equal(seen.K, view.K) and torch.equal(seen_d, d)):
                    raise ValueError(f"true offsets: frames with stamp {key} differ in pose or displacement; the "
                                     "offsets are looked up by stamp, so each stamp needs one frame")
            self.frames[key] = (view, d)

    def at(self, means: torch.Tensor, stamp: torch.Tensor) -> dict[str, torch.Tensor]:
        view, d = self.frames[tuple(stamp.tolist())]
        c2w, K = view.c2w.double().numpy(), view.K.double().numpy()
        uv, z = project_points(means.detach().cpu().double().numpy(), c2w, K)
        shift = read_at_pixels(d, uv)
        moved = np.c_[uv - shift.double().numpy(), np.ones(len(uv))] @ np.linalg.inv(K).T * z[:, None]
        world = torch.from_numpy(moved @ c2w[:3, :3].T + c2w[:3, 3]).to(means)
        n = len(means)
        return {"position": world - means.detach(), "rotation": means.new_zeros(n, 4),
                "log_scale": means.new_zeros(n, 3)}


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
    """Render synthetic scene `seed` along the plan at size x size; see the module docstring."""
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


class SceneDeformation(ExactOffsets):
    """A 3-D distortion of a scene in the distortion field's call: at stamp t every point X moves by t_i a(X) +
    t_j b(X), where a and b are the input view's two pixel fields (`oracle.axis_fields`, as coherence "scene" uses
    them) read where X projects in the input view and lifted to world offsets parallel to the input image plane at X's
    depth there. Seen from the input camera a point moves by exactly t_i A + t_j B pixels; seen from the others by the
    same 3-D offset. Zero at the input stamp, linear in the stamp, the same for every camera: a field of exactly the
    form the distortion field models (a diagnostic ground truth, not a method)."""

    def __init__(self, fields: np.ndarray, input_c2w: np.ndarray, K: np.ndarray):
        """fields: [H, W, 4] the two axis fields in pixels (A then B) over the input view; input_c2w, K: its camera."""
        super().__init__()
        self.fields = torch.from_numpy(np.ascontiguousarray(fields, np.float32)).permute(2, 0, 1)[None]
        self.c2w = np.asarray(input_c2w, np.float64)
        self.K = np.asarray(K, np.float64)

    def at(self, means: torch.Tensor, stamp: torch.Tensor) -> dict[str, torch.Tensor]:
        uv, z = project_points(means.detach().cpu().double().numpy(), self.c2w, self.K)
        ab = read_at_pixels(self.fields, uv).double()
        t = stamp.detach().cpu().double()
        d = t[0] * ab[:, :2] + t[1] * ab[:, 2:]                                       # pixels in the input view
        depth = torch.from_numpy(np.clip(z, 1e-6, None))[:, None]
        cam = torch.cat([d[:, :1] / self.K[0, 0], d[:, 1:] / self.K[1, 1], torch.zeros_like(depth)], 1) * depth
        n = len(means)
        return {"position": (cam @ torch.from_numpy(self.c2w[:3, :3]).T).to(means), "rotation": means.new_zeros(n, 4),
                "log_scale": means.new_zeros(n, 3)}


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


def synthetic_ablation(scene: AblationScene, settings: TrainingSettings, variants: list[str],
                       on_row=None, refine: EvaluationSettings | None = None) -> list[dict]:
    """Train each variant (names of ABLATION_VARIANTS or DIAGNOSTIC_VARIANTS) with the same budget; return one
    benchmark row each (`on_row` is called with each row as it is finished). `refine`: score after test-pose
    refinement, as `score_views` does."""
    rows = []
    seen = input_seen_masks(scene.test, next(v for v in scene.clean if v.is_input))
    for name in variants:
        variant = variant_settings(settings, name)
        start = time.perf_counter()
        field = scene.true_field if name == "true-offsets" else None
        trainer = Trainer(from_points(scene.points, scene.colours), scene.clean if name == "clean" else scene.distorted,
                          variant, scene.extent, field=field)
        result, _ = trainer.train()
        rows.append({"variant": name, "train_views": len(scene.clean), "test_views": len(scene.test),
                     "iterations": trainer.step,
                     **score_views(result, scene.test, torch.tensor(variant.background), seen, refine),
                     "seconds": round(time.perf_counter() - start, 1), "gaussians": len(result),
                     "device": trainer.log["device"]})
        if on_row is not None:
            on_row(rows[-1])
    return rows
