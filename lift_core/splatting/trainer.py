"""Distortion-aware 3DGS training (paper, stage 4): a vanilla stage on canonical Gaussians, then a stage in which the
distortion field offsets the Gaussians per generated frame. Only the canonical Gaussians are returned.

Loss of an iteration: the mean over its `batch_views` views of (1 - l) L1 + l D-SSIM on RGB, + w_lpips LPIPS,
+ w_depth L1 on depth (where a calibrated depth is given, relative to its mean); then, once, + w_tv (plane TV + stamp
smoothness) + w_distort L_distort. Views are drawn in epochs (`Trainer._next_views`).
A killed run resumes from its last checkpoint (the full state: Gaussians, field, optimisers, step, random state); a
damaged one (cut short, overwritten: `archive_damage`) is removed and named in the log's `damaged_checkpoint`, and the
run starts afresh.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from lift_core.checkpoints import archive_damage
from lift_core.config import TrainingSettings
from lift_core.splatting.densify import DensifyStats, densify_and_prune, remap_adam_state, reset_opacity
from lift_core.splatting.distortion import DistortionField, field_box, l_distort
from lift_core.splatting.gaussians import PARAMS, Gaussians
from lift_core.splatting.losses import psnr, ssim
from lift_core.splatting.rasterize import RenderOutput, resolve_backend
from lift_core.splatting.render import View, render_view
from lift_core.store import replaced_whole


def training_device(setting: str, rasterizer: str = "auto") -> tuple[torch.device, str]:
    """(device, rasterizer backend) for TrainingSettings.device and .rasterizer: "cpu" trains with a CPU tile
    rasterizer (`rasterizer`: native when numba imports, else torch, for "auto"), "cuda" with gsplat; device "auto"
    picks cuda when torch sees a GPU and gsplat imports, else cpu."""
    cuda = torch.cuda.is_available()
    try:
        import gsplat  # noqa: F401
        has_gsplat = True
    except ImportError:
        has_gsplat = False
    if setting == "auto":
        setting = "cuda" if cuda and has_gsplat else "cpu"
    if setting == "cpu":
        return torch.device("cpu"), resolve_backend(rasterizer)
    if setting != "cuda":
        raise ValueError(f"training.device {setting!r}: allowed: auto, cpu, cuda")
    if not cuda:
        raise ValueError("training.device is 'cuda' but torch sees no CUDA GPU; set training.device to cpu or auto")
    if not has_gsplat:
        raise ValueError("training.device is 'cuda' but gsplat is not installed: pip install -e '.[cuda]' (gsplat "
                         "1.5.3), or set training.device to cpu")
    return torch.device("cuda"), "gsplat"


def view_on(view: View, device: torch.device) -> View:
    """The view with its tensors on `device`."""
    moved = {f.name: getattr(view, f.name) for f in dataclasses.fields(view)}
    return View(**{k: v.to(device) if torch.is_tensor(v) else v for k, v in moved.items()})


def scene_extent(centres: np.ndarray, floor: float = 0.0) -> float:
    """3DGS's scene extent: 1.1 x the largest distance of a camera centre [N, 3] from their mean (at least `floor`,
    for views that barely move); position learning rates and densification thresholds scale with it."""
    centres = np.asarray(centres)
    return max(float(1.1 * np.linalg.norm(centres - centres.mean(0), axis=1).max()), floor)


def field_optimizer(field: torch.nn.Module, settings: TrainingSettings) -> torch.optim.Adam:
    """Adam over a distortion field: its planes at lr_field_planes, its MLP and heads at lr_field_mlp."""
    return torch.optim.Adam([
        {"params": [p for n, p in field.named_parameters() if n.startswith("grids")], "lr": settings.lr_field_planes,
         "initial_lr": settings.lr_field_planes},
        {"params": [p for n, p in field.named_parameters() if not n.startswith("grids")], "lr": settings.lr_field_mlp,
         "initial_lr": settings.lr_field_mlp},
    ])


def exponential_decay(initial: float, final: float, progress: float) -> float:
    """A learning rate decayed exponentially from `initial` (progress 0) to `final` (progress 1; clamped to [0, 1])."""
    return initial * (final / initial) ** min(max(progress, 0.0), 1.0)


def field_lr_factor(settings: TrainingSettings, step: int) -> float:
    """The field's learning rates at `step` as a fraction of their initial ones: an exponential decay from 1 at the
    first distortion-stage iteration to lr_field_final at the last."""
    return exponential_decay(1.0, settings.lr_field_final,
                             (step - settings.vanilla_iterations) / max(settings.distortion_iterations - 1, 1))


class Trainer:
    """Trains `gaussians` in place (their tensors become the optimised parameters) on `views`; see the module
    docstring. `checkpoint` is a file path: an existing one is resumed from, and it is rewritten every
    `checkpoint_every` iterations and at the end. `field` replaces the distortion field the settings would build: any
    module with the same call and `regularisers()` (the ablation benchmark's true offsets). Training runs on
    `settings.device` (`training_device`); the Gaussians returned are on the CPU."""

    def __init__(self, gaussians: Gaussians, views: list[View], settings: TrainingSettings, scene_extent: float,
                 checkpoint: str | Path | None = None, eval_views: list[View] | None = None,
                 lpips: Callable | None = None, progress: Callable[[int, int, dict], None] | None = None,
                 field: torch.nn.Module | None = None):
        if not views:
            raise ValueError("training needs at least one view")
        self.s = settings
        self.device, self.backend = training_device(settings.device, settings.rasterizer)
        self.views = [view_on(v, self.device) for v in views]
        self.eval_views = [view_on(v, self.device) for v in eval_views or []]
        # the field's stamp of each view; the one-axis ablation puts the views in order along t_i
        n = len(self.views)
        self.stamps = [torch.tensor([2.0 * i / max(n - 1, 1) - 1.0, 0.0], device=self.device)
                       if settings.one_axis_stamp else v.stamp for i, v in enumerate(self.views)]
        self.extent = scene_extent
        self.checkpoint = Path(checkpoint) if checkpoint else None
        self.lpips = lpips.to(self.device) if isinstance(lpips, torch.nn.Module) else lpips
        self.progress = progress
        self.g = gaussians
        for name in PARAMS:
            setattr(self.g, name, torch.nn.Parameter(getattr(self.g, name).detach().to(self.device, copy=True)))
        self.g.sh_degree = 0
        self.background = torch.tensor(settings.background, device=self.device)
        self.rng = torch.Generator().manual_seed(settings.seed)
        torch.manual_seed(settings.seed)
        uses_field = settings.use_distortion_field and settings.distortion_iterations > 0
        self.field = field if uses_field else None
        if uses_field and field is None:
            self.field = DistortionField(settings.field, field_box(self.g.means.detach()))
        if self.field is not None:
            self.field = self.field.to(self.device)
        self.optimizer = self._gaussian_optimizer()
        trainable = self.field is not None and next(self.field.parameters(), None) is not None
        self.field_optimizer = field_optimizer(self.field, settings) if trainable else None
        self.stats = DensifyStats.zeros(len(self.g), self.device)
        self.queue: list[int] = []          # what is left of the current epoch of views (`_next_views`)
        self.step = 0
        self.log: dict = {"loss": [], "eval": [], "gaussians": [], "nan_skips": 0, "resumed_from": None,
                          "device": str(self.device), "rasterizer": self.backend}
        self.started = time.perf_counter()
        if self.checkpoint is not None and self.checkpoint.is_file():
            if damage := archive_damage(self.checkpoint):    # cut short or overwritten: start afresh, saying so
                self.log["damaged_checkpoint"] = f"{self.checkpoint}: {damage}"
                self.checkpoint.unlink()
            else:
                self._load()

    # --- optimisation state -------------------------------------------------------------------------------------

    def _gaussian_optimizer(self) -> torch.optim.Adam:
        s = self.s
        return torch.optim.Adam([
            {"params": [self.g.means], "lr": s.lr_means * self.extent, "name": "means"},
            {"params": [self.g.quats], "lr": s.lr_quats, "name": "quats"},
            {"params": [self.g.log_scales], "lr": s.lr_scales, "name": "log_scales"},
            {"params": [self.g.opacity_logits], "lr": s.lr_opacity, "name": "opacity_logits"},
            {"params": [self.g.sh], "lr": s.lr_sh, "name": "sh"},
        ], eps=1e-15)

    def _set_position_lr(self) -> None:
        """3DGS's exponential decay of the position learning rate from lr_means to lr_means_final over the run."""
        s = self.s
        lr = exponential_decay(s.lr_means, s.lr_means_final,
                               self.step / max(s.vanilla_iterations + s.distortion_iterations - 1, 1))
        for group in self.optimizer.param_groups:
            if group["name"] == "means":
                group["lr"] = lr * self.extent

    def _state(self) -> dict:
        return {"step": self.step, "gaussians": {n: getattr(self.g, n).detach() for n in PARAMS},
                "sh_degree": self.g.sh_degree, "optimizer": self.optimizer.state_dict(),
                "field": None if self.field is None else self.field.state_dict(),
                "field_optimizer": None if self.field_optimizer is None else self.field_optimizer.state_dict(),
                "stats": (self.stats.grad_sum, self.stats.count, self.stats.max_radius), "rng": self.rng.get_state(),
                "torch_rng": torch.get_rng_state(), "queue": list(self.queue), "log": self.log}

    def save(self) -> None:
        """Write the full training state atomically (a crash mid-write keeps the previous checkpoint)."""
        if self.checkpoint is None:
            return
        with replaced_whole(self.checkpoint) as tmp:     # each writer its own temporary file; the last wins whole
            torch.save(self._state(), tmp)

    def _load(self) -> None:
        state = torch.load(self.checkpoint, map_location="cpu", weights_only=True)
        for n in PARAMS:
            setattr(self.g, n, torch.nn.Parameter(state["gaussians"][n].to(self.device, copy=True)))
        self.g.sh_degree = state["sh_degree"]
        self.optimizer = self._gaussian_optimizer()
        self.optimizer.load_state_dict(state["optimizer"])
        if self.field_optimizer is not None and state["field_optimizer"] is not None:
            self.field.load_state_dict(state["field"])
            self.field_optimizer.load_state_dict(state["field_optimizer"])
        self.stats = DensifyStats(*state["stats"]).to(self.device)
        self.rng.set_state(state["rng"])
        torch.set_rng_state(state["torch_rng"])
        self.queue = list(state.get("queue", []))     # checkpoints written before epochs start a fresh one
        self.step = state["step"]
        self.log = state["log"]
        self.log["resumed_from"] = self.step

    # --- one iteration --------------------------------------------------------------------------------------------

    def _next_views(self) -> list[int]:
        """The next batch_views view indices, drawn without replacement from epochs (as 3DGS and the published code
        pop a random camera off a stack refilled when empty): an epoch holds every view once and each input view
        input_view_weight times in all (its fractional part the chance of one more copy), in random order. Every
        frame is then seen equally often, which independent draws would leave to chance."""
        batch = []
        while len(batch) < self.s.batch_views:
            if not self.queue:
                extra = self.s.input_view_weight - 1.0
                copies = int(extra) + int(float(torch.rand((), generator=self.rng)) < extra - int(extra))
                epoch = [i for i, v in enumerate(self.views) for _ in range(1 + (copies if v.is_input else 0))]
                self.queue = [epoch[i] for i in torch.randperm(len(epoch), generator=self.rng).tolist()]
            batch.append(self.queue.pop())
        return batch

    def _view_loss(self, index: int, offsets: dict | None = None) -> tuple[torch.Tensor, dict, RenderOutput]:
        """The image and depth loss of view `index` rendered with `offsets` (the field's at its stamp, in the
        distortion stage), its terms and the rasterizer output."""
        s = self.s
        view = self.views[index]
        out = render_view(self.g, view, self.background, offsets, self.backend)
        out.info.means2d.retain_grad()
        target = view.target()
        l1 = (out.rgb - target).abs().mean()
        loss = (1 - s.lambda_dssim) * l1 + s.lambda_dssim * (1 - ssim(out.rgb, target))
        terms = {"l1": l1.item()}
        if s.w_lpips > 0 and self.lpips is not None:
            lp = self.lpips(out.rgb, target).mean()
            loss = loss + s.w_lpips * lp
            terms["lpips"] = lp.item()
        if s.use_depth and s.w_depth > 0 and view.depth is not None:
            known = (view.depth > 0) & (out.alpha > 0.5)
            if known.any():
                d = ((out.depth - view.depth).abs()[known]).mean() / view.depth[known].mean()
                loss = loss + s.w_depth * d
                terms["depth"] = d.item()
        return loss, terms, out

    def _iteration(self) -> dict:
        s = self.s
        distortion_stage = self.field is not None and self.step >= s.vanilla_iterations
        indices = self._next_views()
        pull = distortion_stage and s.use_l_distort and s.w_distort > 0
        if distortion_stage:     # one field call for the batch's stamps and, for L_distort, the input stamp (0, 0)
            stamps = [self.stamps[i] for i in indices] + ([self.stamps[indices[0]].new_zeros(2)] if pull else [])
            field_out = self.field(self.g.means, torch.stack(stamps))
        losses, outs, logged = [], [], {}
        for k, index in enumerate(indices):
            offsets = {name: o[k] for name, o in field_out.items()} if distortion_stage else None
            loss, view_terms, out = self._view_loss(index, offsets)
            losses.append(loss)
            outs.append(out)
            for key, value in view_terms.items():
                logged.setdefault(key, []).append(value)
        loss = torch.stack(losses).mean()
        terms = {key: float(np.mean(values)) for key, values in logged.items()}     # over the views that have them
        if distortion_stage:
            reg = self.field.regularisers()
            loss = loss + s.w_tv * (reg["plane_tv"] + reg["stamp_smoothness"])
        if pull:
            ld = l_distort({name: o[-1] for name, o in field_out.items()})
            loss = loss + s.w_distort * ld
            terms["l_distort"] = ld.item()
        self.optimizer.zero_grad(set_to_none=True)
        if self.field_optimizer is not None:
            self.field_optimizer.zero_grad(set_to_none=True)
        if not torch.isfinite(loss):
            self.log["nan_skips"] += 1          # NaN guard: skip the step, keep the state
            return {"loss": float("nan")}
        loss.backward()
        grads_ok = all(p.grad is None or torch.isfinite(p.grad).all() for p in (getattr(self.g, n) for n in PARAMS))
        if not grads_ok:
            self.log["nan_skips"] += 1
            return {"loss": loss.item()}
        for index, out in zip(indices, outs):
            if out.info.means2d.grad is not None:
                # in pixels, and undoing the batch mean so the thresholds mean what they mean at one view (as gsplat)
                H, W = self.views[index].image.shape[:2]
                scale = torch.tensor([W / 2, H / 2], device=self.device) * len(indices)
                self.stats.accumulate(out.info.means2d.grad * scale, out.info.radii)
        self._set_position_lr()
        rest = self.g.sh[:, 1:].detach().clone() if self.g.sh_degree > 0 else None
        self.optimizer.step()
        if rest is not None:
            # 3DGS trains the higher SH bands at a twentieth of the DC rate; Adam's step is linear in the rate
            with torch.no_grad():
                self.g.sh[:, 1:] = rest + (self.g.sh[:, 1:] - rest) / 20.0
        if distortion_stage and self.field_optimizer is not None:
            factor = field_lr_factor(s, self.step)
            for group in self.field_optimizer.param_groups:
                group["lr"] = group["initial_lr"] * factor
            self.field_optimizer.step()
        return {"loss": loss.item(), **terms}

    def _densify(self) -> None:
        d = self.s.densification
        step = self.step
        if not (d.start <= step <= d.stop) or step == 0:
            return
        if step % d.every == 0:
            old = [getattr(self.g, n) for n in PARAMS]
            new_g, source = densify_and_prune(self.g, self.stats, d, self.extent,
                                              prune_large=step > d.reset_opacity_every, generator=self.rng)
            new = [torch.nn.Parameter(getattr(new_g, n)) for n in PARAMS]
            for n, p in zip(PARAMS, new):
                setattr(self.g, n, p)
            remap_adam_state(self.optimizer, old, new, source)
            self.stats = DensifyStats.zeros(len(self.g), self.device)
        if step % d.reset_opacity_every == 0:
            reset_opacity(self.g, d.reset_opacity_to)

    def evaluate(self) -> dict:
        """PSNR and SSIM of the canonical Gaussians on the evaluation views (no distortion offsets)."""
        if not self.eval_views:
            return {}
        with torch.no_grad():
            outs = [render_view(self.g, v, self.background, backend=self.backend).rgb.clamp(0, 1)
                    for v in self.eval_views]
            return {"psnr": float(np.mean([psnr(o, v.target()) for o, v in zip(outs, self.eval_views)])),
                    "ssim": float(np.mean([float(ssim(o, v.target())) for o, v in zip(outs, self.eval_views)]))}

    def train(self, max_seconds: float | None = None) -> tuple[Gaussians, dict]:
        """Run to the end (or `max_seconds`); return (canonical Gaussians, training log)."""
        s = self.s
        total = s.vanilla_iterations + s.distortion_iterations
        while self.step < total:
            terms = self._iteration()
            self.step += 1
            # Logged and evaluated before densifying (as 3DGS does): fresh clones double their parent's opacity until
            # the next steps adapt them, so a score taken just after would understate the model.
            if self.step % 50 == 0 or self.step == total:
                self.log["loss"].append({"step": self.step, **terms})
                self.log["gaussians"].append({"step": self.step, "count": len(self.g)})
            if self.step % s.eval_every == 0 or self.step == total:
                self.log["eval"].append({"step": self.step, "seconds": round(time.perf_counter() - self.started, 1),
                                         **self.evaluate()})
            if max_seconds is not None and time.perf_counter() - self.started > max_seconds:
                self.log["stopped_early_at"] = self.step     # before densifying: the model returned is a settled one
                break
            with torch.no_grad():
                if self.step < total:          # densifying after the last step would return unsettled clones
                    self._densify()
                if self.step % s.sh_up_every == 0 and self.g.sh_degree < s.sh_degree:
                    self.g.sh_degree += 1
            if self.step % s.checkpoint_every == 0:
                self.save()
            if self.progress is not None:
                try:
                    self.progress(self.step, total, terms)
                except BaseException:      # stopped through the callback: the next run resumes from this step
                    self.save()
                    raise
        self.save()
        canonical = Gaussians(*(getattr(self.g, n).detach().to("cpu", copy=True) for n in PARAMS),
                              sh_degree=self.g.sh_degree)
        return canonical, self.log
