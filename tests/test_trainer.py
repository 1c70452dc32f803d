"""Trainer: it fits a synthetic view, resumes from its checkpoint, guards against NaN, and returns canonical Gaussians."""


import numpy as np
import pytest
import torch

from lift_core.config import RenderSettings, SceneSettings, TrainingSettings
from lift_core.splatting.gaussians import from_points
from lift_core.splatting.losses import psnr
from lift_core.splatting.render import View, render_view
from lift_core.splatting.trainer import Trainer, training_device
from lift_core.synthetic import default_intrinsics, make_scene, render

RS = RenderSettings(width=32, height=32, supersample=1)


def tiny_problem():
    scene = make_scene(SceneSettings(seed=2))
    K = default_intrinsics(RS)
    view = render(scene, np.eye(4), K, RS)
    rays = np.stack(np.meshgrid(np.arange(32) + 0.5, np.arange(32) + 0.5), -1).reshape(-1, 2)
    pts = np.concatenate([(rays - 16) / K[0, 0], np.ones((1024, 1))], 1) * view.depth.reshape(-1, 1)
    gaussians = from_points(pts[::4], np.full((256, 3), 128, np.uint8))
    train_view = View(torch.from_numpy(view.rgb).float() / 255, torch.eye(4), torch.from_numpy(K).float(),
                           depth=torch.from_numpy(view.depth), is_input=True)
    return gaussians, train_view


SETTINGS = TrainingSettings(vanilla_iterations=30, distortion_iterations=20, eval_every=10, checkpoint_every=10,
                            densification={"start": 10, "stop": 40, "every": 10, "reset_opacity_every": 1000},
                            field={"spatial_resolution": 8, "stamp_resolution": 4, "features": 4, "hidden": 8})


def test_training_reduces_the_error_and_returns_canonical_gaussians(tmp_path):
    gaussians, view = tiny_problem()
    trainer = Trainer(gaussians, [view], SETTINGS, scene_extent=4.0, eval_views=[view])
    start = trainer.evaluate()["psnr"]
    result, log = trainer.train()
    assert trainer.step == 50 and log["eval"][-1]["psnr"] > start + 3
    assert not any(p.requires_grad for p in (result.means, result.sh))
    assert log["nan_skips"] == 0 and [g["count"] for g in log["gaussians"]][-1] == len(result)


def test_scores_and_the_returned_model_come_before_densification():
    gaussians, view = tiny_problem()
    settings = SETTINGS.model_copy(update={
        "vanilla_iterations": 100, "distortion_iterations": 0, "use_distortion_field": False, "eval_every": 50,
        "densification": SETTINGS.densification.model_copy(update={"start": 50, "stop": 100, "every": 50,
                                                                   "grad_threshold": 1e-12})})
    trainer = Trainer(gaussians, [view], settings, scene_extent=4.0, eval_views=[view])
    initial = len(trainer.g)
    result, log = trainer.train()
    counts = {g["step"]: g["count"] for g in log["gaussians"]}
    # step 50 densifies (every Gaussian passes the threshold), after it was logged and scored
    assert counts[50] == initial and counts[100] > initial
    # the last step does not densify: the model returned is the one scored at step 100
    assert len(result) == counts[100]
    with torch.no_grad():
        assert psnr(render_view(result, view, trainer.background).rgb.clamp(0, 1), view.image) == \
            log["eval"][-1]["psnr"]


def test_position_rate_decays_to_its_final_value_and_higher_sh_bands_step_a_twentieth():
    gaussians, view = tiny_problem()
    settings = SETTINGS.model_copy(update={"vanilla_iterations": 5, "distortion_iterations": 0,
                                           "use_distortion_field": False, "sh_degree": 1})
    trainer = Trainer(gaussians, [view], settings, scene_extent=4.0)
    trainer.g.sh_degree = 1
    before = trainer.g.sh.detach().clone()
    trainer._iteration()
    step = (trainer.g.sh.detach() - before).abs()
    # Adam's first step moves every coefficient with a gradient by the rate itself
    moved_dc, moved_rest = step[:, 0][step[:, 0] > 0], step[:, 1:4][step[:, 1:4] > 0]
    assert len(moved_dc) and len(moved_rest)
    assert moved_dc.mean().item() == pytest.approx(settings.lr_sh, rel=1e-3)
    assert moved_rest.mean().item() == pytest.approx(settings.lr_sh / 20, rel=1e-3)
    lrs = {g["name"]: g["lr"] for g in trainer.optimizer.param_groups}
    assert lrs["means"] == pytest.approx(settings.lr_means * 4.0)
    trainer.step = 4                                  # the last iteration of 5
    trainer._iteration()
    lrs = {g["name"]: g["lr"] for g in trainer.optimizer.param_groups}
    assert lrs["means"] == pytest.approx(settings.lr_means_final * 4.0)


def test_field_rates_decay_from_their_initial_values_to_the_final_fraction_over_the_distortion_stage():
    gaussians, view = tiny_problem()
    view.stamp = torch.tensor([0.5, 0.0])
    settings = SETTINGS.model_copy(update={"lr_field_final": 0.25})
    trainer = Trainer(gaussians, [view], settings, scene_extent=4.0)

    def rates():
        return [g["lr"] for g in trainer.field_optimizer.param_groups]

    trainer.step = settings.vanilla_iterations                    # the first field iteration
    trainer._iteration()
    assert rates() == pytest.approx([settings.lr_field_planes, settings.lr_field_mlp])
    trainer.step = settings.vanilla_iterations + settings.distortion_iterations // 2
    trainer._iteration()
    halfway = 0.25 ** ((settings.distortion_iterations // 2) / (settings.distortion_iterations - 1))
    assert rates() == pytest.approx([settings.lr_field_planes * halfway, settings.lr_field_mlp * halfway])
    trainer.step = settings.vanilla_iterations + settings.distortion_iterations - 1    # the last
    trainer._iteration()
    assert rates() == pytest.approx([settings.lr_field_planes * 0.25, settings.lr_field_mlp * 0.25])


def test_views_are_drawn_in_epochs_each_view_once_and_the_input_view_its_weight():
    gaussians, view = tiny_problem()
    others = [View(view.image, view.c2w, view.K, torch.tensor([0.1 * k, 0.0])) for k in (1, 2, 3)]
    trainer = Trainer(gaussians, [view, *others], SETTINGS.model_copy(update={"input_view_weight": 3.0}), 4.0)
    for _ in range(4):                              # four epochs of 3 + 3 draws, whatever the order
        drawn = [trainer._next_views()[0] for _ in range(6)]
        assert sorted(drawn) == [0, 0, 0, 1, 2, 3] and trainer.queue == []
    trainer = Trainer(gaussians, [view, *others], SETTINGS.model_copy(update={"input_view_weight": 2.25}), 4.0)
    drawn = [trainer._next_views()[0] for _ in range(4000)]
    # 1 + 1.25 copies an epoch on average: the input view is 2.25 of 5.25 draws
    assert drawn.count(0) / len(drawn) == pytest.approx(2.25 / 5.25, abs=0.02)
    assert all(drawn.count(k) / len(drawn) == pytest.approx(1 / 5.25, abs=0.02) for k in (1, 2, 3))


def test_a_batch_of_views_averages_their_losses_and_counts_each_view_for_densification():
    gaussians, view = tiny_problem()
    shifted = torch.eye(4)
    shifted[0, 3] = 0.05
    second = View(view.image.flip(1), shifted, view.K, depth=view.depth)
    settings = SETTINGS.model_copy(update={"batch_views": 2, "use_distortion_field": False, "input_view_weight": 1.0})
    batch = Trainer(gaussians, [view, second], settings, 4.0)
    single = Trainer(tiny_problem()[0], [view, second], settings, 4.0)     # the same state, to take views one by one
    losses, grad_norms, seen = [], [], []
    for index in (0, 1):
        loss, _, out = single._view_loss(index)
        loss.backward()
        losses.append(loss.item())
        grad_norms.append((out.info.means2d.grad * torch.tensor([16.0, 16.0])).norm(dim=-1) * (out.info.radii > 0))
        seen.append(out.info.radii > 0)
    assert batch._iteration()["loss"] == pytest.approx(sum(losses) / 2, rel=1e-6)
    # each view's gradient as if it were alone (the batch mean undone), and each view counted
    assert torch.allclose(batch.stats.grad_sum, grad_norms[0] + grad_norms[1], rtol=1e-5, atol=1e-9)
    assert torch.equal(batch.stats.count, seen[0].float() + seen[1].float())
    assert (batch.stats.count == 2).any()


def test_one_axis_stamp_ablation_orders_the_views_along_t_i_and_trains():
    gaussians, view = tiny_problem()
    views = [view, View(view.image, view.c2w, view.K, torch.tensor([0.5, 0.5])),
             View(view.image, view.c2w, view.K, torch.tensor([-0.5, 0.2]))]
    trainer = Trainer(gaussians, views, SETTINGS.model_copy(update={"one_axis_stamp": True}), scene_extent=4.0)
    assert [stamp.tolist() for stamp in trainer.stamps] == [[-1.0, 0.0], [0.0, 0.0], [1.0, 0.0]]
    trainer.train()
    assert trainer.step == 50


def test_a_killed_run_resumes_from_its_checkpoint(tmp_path):
    gaussians, view = tiny_problem()
    ckpt = tmp_path / "train.pt"
    first = Trainer(gaussians, [view], SETTINGS, 4.0, checkpoint=ckpt)
    first.train(max_seconds=0.0)           # stops after one iteration, as a killed run would leave it
    assert ckpt.is_file()
    gaussians2, _ = tiny_problem()
    second = Trainer(gaussians2, [view], SETTINGS, 4.0, checkpoint=ckpt)
    assert second.step == first.step and second.log["resumed_from"] == first.step
    assert torch.equal(second.g.means, first.g.means.detach()) and second.queue == first.queue
    second.train()
    assert second.step == 50
    # A checkpoint cut short (a full disk, a copy stopped halfway) is named and training starts afresh.
    first.save()
    ckpt.write_bytes(ckpt.read_bytes()[:-64])
    third = Trainer(tiny_problem()[0], [view], SETTINGS, 4.0, checkpoint=ckpt)
    assert third.step == 0 and third.log["resumed_from"] is None and not ckpt.exists()
    assert third.log["damaged_checkpoint"].startswith(f"{ckpt}: not a whole archive")


def test_a_run_stopped_through_its_progress_callback_checkpoints_that_step_and_resumes_equal(tmp_path):
    """A callback that raises (a stop request) leaves a checkpoint of the step it was called at, after that step's
    densification; the resumed run ends where an uninterrupted one does."""
    settings = SETTINGS.model_copy(update={"vanilla_iterations": 25, "distortion_iterations": 0,
                                           "checkpoint_every": 1000})

    class Stop(Exception):
        pass

    def stop_at_12(step, total, terms):
        if step == 12:
            raise Stop

    gaussians, view = tiny_problem()
    reference, _ = Trainer(gaussians, [view], settings, 4.0).train()
    ckpt = tmp_path / "train.pt"
    gaussians, view = tiny_problem()
    with pytest.raises(Stop):
        Trainer(gaussians, [view], settings, 4.0, checkpoint=ckpt, progress=stop_at_12).train()
    gaussians, view = tiny_problem()
    resumed = Trainer(gaussians, [view], settings, 4.0, checkpoint=ckpt)
    assert resumed.log["resumed_from"] == 12
    result, _ = resumed.train()
    assert len(result) == len(reference)
    torch.testing.assert_close(result.means, reference.means, rtol=1e-5, atol=1e-6)


def test_nan_loss_is_skipped_not_applied():
    gaussians, view = tiny_problem()
    broken = View(view.image * float("nan"), view.c2w, view.K)
    trainer = Trainer(gaussians, [broken], SETTINGS.model_copy(update={"vanilla_iterations": 3,
                                                                       "distortion_iterations": 0}), 4.0)
    before = trainer.g.means.detach().clone()
    trainer.train()
    assert trainer.log["nan_skips"] == 3 and torch.equal(trainer.g.means.detach(), before)


def test_the_distortion_stage_loss_is_each_view_offset_at_its_stamp_plus_regularisers_and_l_distort():
    gaussians, view = tiny_problem()
    shifted = torch.eye(4)
    shifted[0, 3] = 0.05
    second = View(view.image.flip(1), shifted, view.K, stamp=torch.tensor([0.6, -0.3]), depth=view.depth)
    settings = SETTINGS.model_copy(update={"batch_views": 2, "input_view_weight": 1.0, "w_distort": 0.5,
                                           "w_tv": 0.1})
    trainer = Trainer(gaussians, [view, second], settings, 4.0)
    trainer.step = settings.vanilla_iterations
    with torch.no_grad():                         # a field that training has moved off the canonical scene
        for grids in trainer.field.grids:
            for g in grids:
                g.mul_(1 + 0.3 * torch.randn(g.shape, generator=torch.Generator().manual_seed(3)))
        for head in trainer.field.heads.values():
            head[-1].weight.normal_(0, 0.05, generator=torch.Generator().manual_seed(4))
    trainer._next_views = lambda: [1, 0]
    means = trainer.g.means
    views = [trainer._view_loss(i, trainer.field(means, trainer.stamps[i]))[0].item() for i in (1, 0)]
    reg = trainer.field.regularisers()
    pull = sum(o.abs().mean() for o in trainer.field(means, torch.zeros(2)).values()).item()
    assert pull > 1e-3
    expected = sum(views) / 2 + 0.1 * (reg["plane_tv"] + reg["stamp_smoothness"]).item() + 0.5 * pull
    terms = trainer._iteration()
    assert terms["loss"] == pytest.approx(expected, rel=1e-5)
    assert terms["l_distort"] == pytest.approx(pull, rel=1e-5)


def test_a_given_field_replaces_the_learned_one_and_a_parameterless_one_trains():
    from lift_core.evaluation.ablation import TrueOffsets

    gaussians, view = tiny_problem()
    zero = np.zeros((*view.image.shape[:2], 2), np.float32)
    field = TrueOffsets([view], [zero])
    settings = SETTINGS.model_copy(update={"vanilla_iterations": 2, "distortion_iterations": 3})
    trainer = Trainer(gaussians, [view], settings, 4.0, field=field)
    assert trainer.field is field and trainer.field_optimizer is None
    trainer.train()
    assert trainer.step == 5 and trainer.log["nan_skips"] == 0


def test_the_training_device_picks_the_rasterizer_and_names_the_fix_for_a_missing_gpu():
    from lift_core.splatting import native

    cpu = "native" if native.available() else "torch"
    assert training_device("cpu") == (torch.device("cpu"), cpu)
    assert training_device("cpu", "torch") == (torch.device("cpu"), "torch")
    try:
        import gsplat  # noqa: F401
        gsplat_ok = True
    except ImportError:
        gsplat_ok = False
    auto = training_device("auto")
    assert auto == ((torch.device("cuda"), "gsplat") if torch.cuda.is_available() and gsplat_ok
                    else (torch.device("cpu"), cpu))
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA GPU; set training.device to cpu or auto"):
            training_device("cuda")
    with pytest.raises(ValueError, match="allowed: auto, cpu, cuda"):
        training_device("tpu")


def test_the_log_says_where_training_ran_and_the_model_comes_back_on_the_cpu():
    gaussians, view = tiny_problem()
    settings = SETTINGS.model_copy(update={"vanilla_iterations": 2, "distortion_iterations": 2, "device": "cpu",
                                           "rasterizer": "torch"})
    result, log = Trainer(gaussians, [view], settings, 4.0).train()
    assert (log["device"], log["rasterizer"]) == ("cpu", "torch") and result.means.device.type == "cpu"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU and gsplat (the cuda extra)")
def test_cuda_training_with_gsplat_densifies_trains_the_field_and_matches_the_cpu_fit():
    pytest.importorskip("gsplat")
    gaussians, view = tiny_problem()
    scores = {}
    for device in ("cpu", "cuda"):
        trainer = Trainer(gaussians, [view], SETTINGS.model_copy(update={"device": device}), 4.0, eval_views=[view])
        result, log = trainer.train()
        assert result.means.device.type == "cpu" and log["nan_skips"] == 0
        assert [g["count"] for g in log["gaussians"]][-1] > len(gaussians)       # it densified
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in trainer.field.parameters())
        scores[device] = log["eval"][-1]["psnr"]
    assert abs(scores["cuda"] - scores["cpu"]) < 1.0      # float32 kernels differ; the fit must not


def test_views_kept_as_uint8_train_to_the_gaussians_of_views_in_float():
    """Training keeps its views' images as uint8 (`View.target` converts each when its loss needs it): the same
    image as float in [0, 1] trains to the same Gaussians, bit for bit, and the uint8 view takes a quarter of the
    memory."""
    view = tiny_problem()[1]
    as_bytes = View(torch.round(view.image * 255).to(torch.uint8), view.c2w, view.K, depth=view.depth, is_input=True)
    assert torch.equal(as_bytes.target(), view.image)
    assert as_bytes.image.nbytes * 4 == view.image.nbytes
    results = [Trainer(tiny_problem()[0], [v], SETTINGS, scene_extent=4.0, eval_views=[v]).train()[0]
               for v in (view, as_bytes)]
    assert torch.equal(results[0].means, results[1].means) and torch.equal(results[0].sh, results[1].sh)
