"""The K-Planes distortion field: layouts, start at the canonical scene, regularisers, L_distort."""

import pytest
import torch

from lift_core.config import DistortionFieldSettings
from lift_core.splatting.distortion import DistortionField, l_distort, plane_layout

AABB = torch.tensor([[-1.0, -1.0, 2.0], [1.0, 1.0, 4.0]])


def moved(field, heads=True, bias=False):
    """What training does to a field: its planes scaled at random and (`heads`) its heads' last layers drawn, so its
    offsets are no longer zero and depend on the stamp."""
    with torch.no_grad():
        for grids in field.grids:
            for g in grids:
                g.mul_(1 + 0.3 * torch.randn_like(g))
        if heads:
            for head in field.heads.values():
                head[-1].weight.normal_(0, 0.5)
                if bias:
                    head[-1].bias.normal_(0, 0.5)
    return field


def test_layouts_have_nine_and_ten_planes_and_no_stamp_stamp_plane_in_the_paper():
    paper, published = plane_layout("paper"), plane_layout("published")
    assert len(paper) == 9 and len(published) == 10
    assert ("t_i", "t_j") not in paper and ("t_i", "t_j") in published


def test_field_starts_at_zero_offsets_and_stamp_planes_at_one():
    field = DistortionField(DistortionFieldSettings(spatial_resolution=8, stamp_resolution=5, features=4, hidden=8),
                            AABB)
    means = torch.rand(20, 3) * 2 - 1 + torch.tensor([0.0, 0.0, 3.0])
    out = field(means, torch.tensor([0.5, -0.5]))
    assert set(out) == {"position", "rotation", "log_scale"}
    assert all(torch.equal(v, torch.zeros_like(v)) for v in out.values())
    for grids in field.grids:
        for (a, b), grid in zip(field.planes, grids):
            if "t_i" in (a, b) or "t_j" in (a, b):
                assert torch.equal(grid, torch.ones_like(grid))
    # With stamp planes at 1 the features do not depend on the stamp.
    assert torch.allclose(field.features(means, torch.tensor([0.9, 0.1])), field.features(means, torch.zeros(2)))


def test_offsets_depend_on_the_stamp_once_planes_and_heads_move_and_l_distort_sees_the_input_stamp():
    torch.manual_seed(0)
    field = DistortionField(DistortionFieldSettings(spatial_resolution=8, stamp_resolution=5, features=4, hidden=8),
                            AABB)
    means = torch.rand(20, 3) * 2 - 1 + torch.tensor([0.0, 0.0, 3.0])
    assert l_distort(field(means, torch.zeros(2))) == 0
    moved(field)
    a = field(means, torch.tensor([1.0, 0.0]))["position"]
    b = field(means, torch.tensor([-1.0, 0.5]))["position"]
    assert (a - b).abs().mean() > 1e-3
    loss = l_distort(field(means, torch.zeros(2)))
    loss.backward()
    assert loss > 0 and field.heads["position"][-1].weight.grad.abs().sum() > 0
    assert any(g.grad is not None and g.grad.abs().sum() > 0 for g in field.grids[0])


def test_an_input_anchored_field_is_exactly_zero_at_the_input_stamp_and_the_plain_field_minus_that_elsewhere():
    torch.manual_seed(0)
    settings = DistortionFieldSettings(spatial_resolution=8, stamp_resolution=5, features=4, hidden=8)
    plain = DistortionField(settings, AABB)
    moved(plain, bias=True)
    anchored = DistortionField(settings.model_copy(update={"input_anchored": True}), AABB)
    anchored.load_state_dict(plain.state_dict())
    means = torch.rand(20, 3) * 2 - 1 + torch.tensor([0.0, 0.0, 3.0])
    assert plain(means, torch.zeros(2))["position"].abs().min() > 0
    assert all(torch.equal(o, torch.zeros_like(o)) for o in anchored(means, torch.zeros(2)).values())
    t = torch.tensor([0.7, -0.4])
    for name, offset in anchored(means, t).items():
        assert torch.allclose(offset, plain(means, t)[name] - plain(means, torch.zeros(2))[name], atol=1e-6)


def test_features_at_several_stamps_are_those_at_each_stamp():
    torch.manual_seed(0)
    field = DistortionField(DistortionFieldSettings(spatial_resolution=8, stamp_resolution=5, features=4, hidden=8,
                                                    layout="published"), AABB)
    moved(field, heads=False)
    means = torch.rand(20, 3) * 2 - 1 + torch.tensor([0.0, 0.0, 3.0])
    stamps = torch.tensor([[0.7, -0.4], [0.0, 0.0], [-1.0, 0.5]])
    together = field.features(means, stamps)
    assert together.shape == (3, 20, 4 * 2)
    for stamp, features in zip(stamps, together):
        assert torch.equal(features, field.features(means, stamp))
    assert (together[0] - together[2]).abs().max() > 1e-3


@pytest.mark.parametrize("anchored", [False, True])
def test_offsets_at_several_stamps_are_those_at_each_stamp(anchored):
    torch.manual_seed(0)
    field = DistortionField(DistortionFieldSettings(spatial_resolution=8, stamp_resolution=5, features=4, hidden=8,
                                                    input_anchored=anchored), AABB)
    moved(field)
    means = torch.rand(20, 3) * 2 - 1 + torch.tensor([0.0, 0.0, 3.0])
    stamps = torch.tensor([[0.7, -0.4], [0.0, 0.0], [-1.0, 0.5]])
    together = field(means, stamps)
    for name, dim in (("position", 3), ("rotation", 4), ("log_scale", 3)):
        assert together[name].shape == (3, 20, dim)
        for stamp, offsets in zip(stamps, together[name]):
            assert torch.allclose(offsets, field(means, stamp)[name], atol=1e-6)
        assert (together[name][0] - together[name][2]).abs().max() > 1e-3
    assert (together["position"][1].abs().max() == 0) == anchored


def plain_field(field, means, stamps):
    """The field as its docstring states it, one plane and one head at a time: each plane's bilinear samples at the
    points' normalised coordinates and the stamps, multiplied per scale, scales concatenated, the trunk, and each head
    as its own module."""
    import torch.nn.functional as F

    S, N = len(stamps), len(means)
    xyz = 2.0 * (means - field.aabb[0]) / (field.aabb[1] - field.aabb[0]) - 1.0
    axis = {"x": xyz[None, :, 0].expand(S, N), "y": xyz[None, :, 1].expand(S, N), "z": xyz[None, :, 2].expand(S, N),
            "t_i": stamps[:, :1].expand(S, N), "t_j": stamps[:, 1:].expand(S, N)}
    scales = []
    for grids in field.grids:
        product = 1.0
        for (a, b), grid in zip(field.planes, grids):
            uv = torch.stack([axis[a], axis[b]], -1).reshape(1, S * N, 1, 2)
            sampled = F.grid_sample(grid, uv, mode="bilinear", padding_mode="border", align_corners=True)
            product = product * sampled.reshape(grid.shape[1], S, N)
        scales.append(product)
    h = field.trunk(torch.cat(scales).permute(1, 2, 0))
    return {name: head(h) for name, head in field.heads.items()}


@pytest.mark.parametrize("layout, multires", [("paper", (1, 2)), ("published", (1, 3))])
def test_the_field_equals_its_planes_and_heads_taken_one_at_a_time(layout, multires):
    """The grouped plane sampling and the heads run as two products against `plain_field`, in float64: offsets and
    the gradients of the Gaussians, of every plane and of every layer. Stamp resolution 5 against spatial 4 x 1 or
    4 x 3, so the published layout's t_i-t_j plane has a shape of its own."""
    torch.manual_seed(3)
    settings = DistortionFieldSettings(spatial_resolution=4, stamp_resolution=5, features=3, hidden=6,
                                       multires=multires, layout=layout)
    field = moved(DistortionField(settings, AABB), bias=True).double()
    with torch.no_grad():
        for grids in field.grids:
            for g in grids:
                g.add_(0.2 * torch.randn_like(g))            # stamp planes off 1 too
    means = (torch.rand(40, 3, dtype=torch.float64) * 2.2 - 1.1 + torch.tensor([0.0, 0.0, 3.0])).requires_grad_()
    stamps = torch.tensor([[0.7, -0.4], [-1.0, 0.5], [0.2, 0.9]], dtype=torch.float64)
    runs = []
    for run in (field, lambda m, t: plain_field(field, m, t)):
        field.zero_grad()
        means.grad = None
        out = run(means, stamps)
        weights = torch.Generator().manual_seed(4)
        sum((out[k] * torch.randn(out[k].shape, generator=weights, dtype=torch.float64)).sum()
            for k in ("position", "rotation", "log_scale")).backward()
        runs.append([out[k].detach() for k in ("position", "rotation", "log_scale")] + [means.grad.clone()]
                    + [p.grad.clone() for p in field.parameters()])
    assert len(runs[0]) == 4 + len(list(field.parameters()))
    for ours, plain in zip(*runs):
        assert plain.abs().max() > 0
        torch.testing.assert_close(ours, plain, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("anchored", [False, True])
def test_the_field_in_checkpointed_chunks_gives_the_offsets_and_gradients_of_one_pass(anchored, monkeypatch):
    """Chunks of 7 Gaussians, each recomputed in the backward, against one chunk of all 50, in float64: the offsets,
    the Gaussians' gradient and every plane's and layer's gradient agree to rounding; a pass without gradients
    (rendering) chunks too."""
    from lift_core.splatting import distortion

    torch.manual_seed(1)
    field = moved(DistortionField(DistortionFieldSettings(spatial_resolution=8, stamp_resolution=5, features=4,
                                                          hidden=8, input_anchored=anchored), AABB), bias=True).double()
    means = (torch.rand(50, 3, dtype=torch.float64) * 2 - 1 + torch.tensor([0.0, 0.0, 3.0])).requires_grad_(True)
    stamps = torch.tensor([[0.7, -0.4], [-1.0, 0.5], [0.2, 0.9]], dtype=torch.float64)
    runs = []
    rows = (len(stamps) + anchored) * 3 * 8 * 8            # bytes of the heads' hidden layers at one Gaussian
    for chunk in (50, 7):
        monkeypatch.setattr(distortion, "CHUNK_BYTES", chunk * rows)
        assert field.chunk_size(len(stamps) + anchored, 8) == chunk
        field.zero_grad()
        means.grad = None
        out = field(means, stamps)
        weights = torch.Generator().manual_seed(2)
        sum((o * torch.randn(o.shape, generator=weights, dtype=o.dtype)).sum() for o in out.values()).backward()
        with torch.no_grad():
            plain = field(means, stamps)
        assert all(torch.equal(plain[k], out[k].detach()) for k in out)
        runs.append([out[k].detach() for k in out] + [means.grad] + [p.grad for p in field.parameters()
                                                                       if p.grad is not None])
    assert len(runs[0]) == len(runs[1]) > 20
    for whole, chunked in zip(*runs):
        torch.testing.assert_close(chunked, whole, rtol=1e-10, atol=1e-12)


def test_regularisers_are_named_and_vanish_on_constant_planes():
    field = DistortionField(DistortionFieldSettings(spatial_resolution=8, stamp_resolution=5, features=2, hidden=8,
                                                    layout="published"), AABB)
    reg = field.regularisers()
    assert set(reg) == {"plane_tv", "stamp_smoothness"}
    assert reg["stamp_smoothness"] == 0 and reg["plane_tv"] > 0
    with torch.no_grad():
        for grids in field.grids:
            for g in grids:
                g.fill_(0.3)
    assert field.regularisers()["plane_tv"] == 0


def test_stamps_that_need_a_gradient_are_refused_by_name():
    """The chunked field gives the stamps no gradient, so stamps that ask for one are an error, not a silent zero."""
    field = DistortionField(DistortionFieldSettings(spatial_resolution=4, stamp_resolution=5, features=3, hidden=6),
                            AABB)
    means = torch.rand(10, 3) + torch.tensor([0.0, 0.0, 3.0])
    with pytest.raises(ValueError, match="stamps"):
        field(means, torch.tensor([0.3, -0.2], requires_grad=True))
    with torch.no_grad():
        assert field(means, torch.tensor([0.3, -0.2], requires_grad=True))["position"].shape == (10, 3)
