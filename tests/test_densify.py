"""Adaptive density control: which Gaussians are cloned, split and pruned, opacity reset, optimiser state remapping."""

import torch

from lift_core.config import DensificationSettings
from lift_core.splatting.densify import DensifyStats, densify_and_prune, remap_adam_state, reset_opacity
from lift_core.splatting.gaussians import Gaussians


def four_gaussians():
    means = torch.tensor([[0.0, 0, 3], [1.0, 0, 3], [0.0, 1, 3], [1.0, 1, 3]])
    log_scales = torch.log(torch.tensor([[0.005] * 3, [0.5] * 3, [0.005] * 3, [0.005] * 3]))
    quats = torch.tensor([[1.0, 0, 0, 0]]).repeat(4, 1)
    opacity = torch.logit(torch.tensor([0.5, 0.5, 0.5, 0.001]))
    sh = torch.arange(4, dtype=torch.float32)[:, None, None].expand(4, 16, 3).clone()
    return Gaussians(means, quats, log_scales, opacity, sh)


def test_small_high_gradient_clones_large_splits_transparent_is_pruned():
    g = four_gaussians()
    stats = DensifyStats.zeros(4)
    # Gaussians 0 and 1 have high gradients, 2 a low one, 3 is nearly transparent.
    stats.accumulate(torch.tensor([[0.001, 0.0], [0.001, 0.0], [1e-6, 0.0], [0.001, 0.0]]), torch.ones(4))
    new, source = densify_and_prune(g, stats, DensificationSettings(), scene_extent=2.0, prune_large=False,
                                    generator=torch.Generator().manual_seed(0))
    # kept: 0, 2 (1 was split, 3 pruned); clone of 0; two halves of 1
    assert len(new) == 5
    assert source.tolist() == [0, 2, -1, -1, -1]
    assert torch.equal(new.means[2], g.means[0])                         # the clone copies its parent
    halves = new.log_scales[3:].exp()
    assert torch.allclose(halves, torch.full((2, 3), 0.5 / 1.6))          # split scales divided by 0.8 * 2
    assert torch.all((new.means[3:] - g.means[1]).norm(dim=-1) < 3 * 0.5)
    assert new.sh[3:, 0, 0].tolist() == [1.0, 1.0]


def test_large_screen_radius_is_pruned_only_after_a_reset():
    g = four_gaussians()
    stats = DensifyStats.zeros(4)
    stats.accumulate(torch.zeros(4, 2), torch.tensor([5, 50, 5, 5]))
    kept, _ = densify_and_prune(g, stats, DensificationSettings(), 2.0, prune_large=False)
    pruned, source = densify_and_prune(g, stats, DensificationSettings(), 2.0, prune_large=True)
    assert len(kept) == 3 and len(pruned) == 2 and source.tolist() == [0, 2]


def test_opacity_reset_clamps_and_adam_state_follows_the_gaussians():
    g = four_gaussians()
    reset_opacity(g, 0.01)
    assert torch.allclose(g.opacities, torch.tensor([0.01, 0.01, 0.01, 0.001]), atol=1e-6)
    p = torch.nn.Parameter(torch.arange(4.0)[:, None].repeat(1, 3))
    opt = torch.optim.Adam([p], lr=0.1)
    p.grad = torch.ones_like(p)
    opt.step()
    before = opt.state[p]["exp_avg"].clone()
    new = torch.nn.Parameter(torch.zeros(3, 3))
    remap_adam_state(opt, [p], [new], torch.tensor([2, 0, -1]))
    assert opt.param_groups[0]["params"][0] is new
    assert torch.equal(opt.state[new]["exp_avg"][0], before[2]) and torch.equal(opt.state[new]["exp_avg"][2], torch.zeros(3))
