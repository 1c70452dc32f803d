"""The CPU tile rasterizer against the brute-force dense reference, a float64 gradcheck, and an analytic Gaussian."""

import math

import pytest
import torch

from lift_core.splatting import rasterize as rasterize_module
from lift_core.splatting.rasterize import RasterSettings, rasterize


def random_scene(N, W, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = torch.stack([torch.rand(N, generator=g) * 3.2 - 1.6, torch.rand(N, generator=g) * 3.2 - 1.6,
                         torch.rand(N, generator=g) * 2 + 3], -1).to(dtype)
    scales = torch.exp(torch.rand(N, 3, generator=g) * math.log(5) + math.log(0.01)).to(dtype) * 2
    quats = torch.randn(N, 4, generator=g).to(dtype)
    opacities = (torch.rand(N, generator=g) * 0.9 + 0.05).to(dtype)
    colors = torch.rand(N, 3, generator=g).to(dtype)
    K = torch.tensor([[1.2 * W, 0, W / 2], [0, 1.2 * W, W / 2], [0, 0, 1]], dtype=dtype)
    return [means, quats, scales, opacities, colors], torch.eye(4, dtype=dtype), K


def render_and_grads(backend, params, viewmat, K, W, settings=None):
    params = [p.clone().requires_grad_(True) for p in params]
    out = rasterize(*params, viewmat, K, W, W, torch.ones(3, dtype=params[0].dtype), backend=backend,
                    settings=settings)
    target = torch.linspace(0, 1, W * W * 3, dtype=params[0].dtype).reshape(W, W, 3)
    loss = ((out.rgb - target) ** 2).sum() + out.alpha.sum() + 0.1 * out.depth.sum()
    loss.backward()
    return out, [p.grad for p in params]


@pytest.mark.parametrize("max_elements", [1 << 23, 5000])   # one batch, and many small batches
def test_tile_rasterizer_matches_dense_reference_values_and_gradients(max_elements):
    params, viewmat, K = random_scene(400, 40)
    dense, dense_grads = render_and_grads("dense", params, viewmat, K, 40)
    tiles, tile_grads = render_and_grads("torch", params, viewmat, K, 40, RasterSettings(max_elements=max_elements))
    assert dense.alpha.mean() > 0.2                      # the scene covers the image
    for a, b in ((dense.rgb, tiles.rgb), (dense.alpha, tiles.alpha), (dense.depth, tiles.depth)):
        assert (a - b).abs().max() <= 1e-5
    for a, b in zip(dense_grads, tile_grads):
        assert a.abs().max() > 0
        assert (a - b).abs().max() <= 1e-5


def test_saturation_pass_cuts_lists_without_changing_images_or_gradients():
    """An opaque, crowded scene saturates after a few layers: the lists are cut there and nothing changes."""
    params, viewmat, K = random_scene(3000, 32, seed=3)
    params[3] = torch.full_like(params[3], 0.9)                  # opaque: transmittance saturates early
    params[2] = params[2] * 3
    dense, dense_grads = render_and_grads("dense", params, viewmat, K, 32)
    lengths = {"cut": [], "full": []}
    mode = ["cut"]
    real_composite = rasterize_module._composite

    def spy(alpha, *args):
        lengths[mode[0]].append(alpha.shape[-1])        # the padded list length of each batch of tiles
        return real_composite(alpha, *args)

    rasterize_module._composite = spy
    try:
        cut, cut_grads = render_and_grads("torch", params, viewmat, K, 32, RasterSettings(saturation_pass_from=1))
        mode[0] = "full"
        render_and_grads("torch", params, viewmat, K, 32, RasterSettings(saturation_pass_from=0))
    finally:
        rasterize_module._composite = real_composite
    assert max(lengths["cut"]) < max(lengths["full"]), lengths      # the pass shortened the longest list
    for a, b in ((dense.rgb, cut.rgb), (dense.alpha, cut.alpha), (dense.depth, cut.depth)):
        assert (a - b).abs().max() <= 1e-5
    for a, b in zip(dense_grads, cut_grads):
        assert (a - b).abs().max() <= 1e-5
    assert (dense.alpha > 0.999).float().mean() > 0.5


def test_gradcheck_float64():
    params, viewmat, K = random_scene(6, 8, seed=3)

    def f(means, scales, opacities, colors):
        out = rasterize(means, params[1], scales, opacities, colors, viewmat, K, 8, 8, torch.ones(3, dtype=torch.float64))
        return out.rgb, out.alpha, out.depth

    inputs = tuple(p.clone().requires_grad_(True) for p in (params[0], params[2], params[3], params[4]))
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5)


def test_single_gaussian_matches_the_analytic_splat():
    f, z, s, opacity = 10.0, 2.0, 0.1, 0.8
    K = torch.tensor([[f, 0, 4.5], [0, f, 4.5], [0, 0, 1]], dtype=torch.float64)
    out = rasterize(torch.tensor([[0.0, 0.0, z]], dtype=torch.float64), torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64),
                    torch.full((1, 3), s, dtype=torch.float64), torch.tensor([opacity], dtype=torch.float64),
                    torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64), torch.eye(4, dtype=torch.float64), K, 9, 9,
                    torch.zeros(3, dtype=torch.float64))
    # The mean projects onto the centre of pixel (4, 4); one pixel to the right the splat has fallen by
    # exp(-0.5 / var) with var = (f s / z)^2 + 0.3 (gsplat's low-pass).
    var = (f * s / z) ** 2 + 0.3
    assert out.alpha[4, 4].item() == pytest.approx(opacity)
    assert out.alpha[4, 5].item() == pytest.approx(opacity * math.exp(-0.5 / var))
    assert out.depth[4, 4].item() == pytest.approx(z)
    assert out.rgb[4, 4].tolist() == pytest.approx([opacity, 0.0, 0.0])
    assert int(out.info.radii[0]) == math.ceil(3 * math.sqrt(var))


def test_projection_clamps_the_jacobian_outside_the_view_as_gsplat():
    f, W = 10.0, 9
    K = torch.tensor([[f, 0, 4.5], [0, f, 4.5], [0, 0, 1]], dtype=torch.float64)
    quat, scale = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64), torch.full((1, 3), 0.5, dtype=torch.float64)
    # x/z = 0.9 lies beyond the limit (W - cx) / f + 0.3 * W / (2 f) = 0.585: the Jacobian is taken at 0.585
    x, z = 0.9, 1.0
    proj = rasterize_module.project(torch.tensor([[x, 0.0, z]], dtype=torch.float64), quat, scale,
                                    torch.tensor([0.5], dtype=torch.float64), torch.eye(4, dtype=torch.float64), K, W, W)
    J = torch.tensor([[f / z, 0, -f * 0.585 / z], [0, f / z, 0]], dtype=torch.float64)
    cov = J @ (torch.eye(3, dtype=torch.float64) * 0.25) @ J.T + torch.eye(2, dtype=torch.float64) * 0.3
    assert proj.conics[0].tolist() == pytest.approx(torch.linalg.inv(cov)[[0, 0, 1], [0, 1, 1]].tolist())
    assert proj.means2d[0].tolist() == pytest.approx([f * x / z + 4.5, 4.5])      # the mean is not clamped
    # Close to the camera plane and far to the side, the unclamped Jacobian (-f x / z^2 = -2000) would spread the
    # Gaussian over the whole image; clamped it stays off screen and is culled.
    out = rasterize(torch.tensor([[2.0, 0.0, 0.1]], dtype=torch.float64), quat, scale,
                    torch.tensor([0.9], dtype=torch.float64), torch.ones(1, 3, dtype=torch.float64),
                    torch.eye(4, dtype=torch.float64), K, W, W, torch.zeros(3, dtype=torch.float64))
    assert int(out.info.radii[0]) == 0
    assert out.alpha.abs().max().item() == 0.0


def test_bench_raster_prints_the_agreed_keys(capsys):
    import json

    from flows.cli import main

    assert main(["bench", "raster", "--backend", "all", "--n", "200", "--size", "32", "--repeats", "1",
                 "--json"]) == 0
    row = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert row["n"] == 200 and row["size"] == 32 and set(row["backends"]) >= {"native", "torch"}
    for timing in row["backends"].values():
        assert set(timing) == {"seconds", "fwd_seconds", "bwd_seconds"} and timing["seconds"] > 0
    assert main(["bench", "raster", "--backend", "torch", "--n", "200", "--size", "32", "--repeats", "1",
                 "--json"]) == 0
    assert list(json.loads(capsys.readouterr().out.strip().splitlines()[-1])["backends"]) == ["torch"]


def test_gsplat_adapter_maps_gsplat_outputs_onto_the_shared_convention(monkeypatch):
    """No GPU here: a stand-in `gsplat` returns the dense reference in gsplat's layout (premultiplied RGB + ED,
    [C, H, W, 1] alphas, per-axis radii); the adapter must give back the dense reference's own output."""
    import sys
    import types

    from lift_core.splatting.rasterize import project, rasterize_dense

    def fake_rasterization(means, quats, scales, opacities, colors, viewmats, Ks, width, height, **kwargs):
        assert viewmats.shape == (1, 4, 4) and Ks.shape == (1, 3, 3) and kwargs["render_mode"] == "RGB+ED"
        out = rasterize_dense(means, quats, scales, opacities, colors, viewmats[0], Ks[0], width, height,
                              torch.zeros(3, dtype=means.dtype))
        proj = project(means, quats, scales, opacities, viewmats[0], Ks[0], width, height)
        render = torch.cat([out.rgb, out.depth[..., None]], -1)[None]
        meta = {"means2d": proj.means2d[None], "conics": proj.conics[None], "depths": proj.depths[None],
                "radii": torch.stack([proj.radii, proj.radii // 2], -1)[None]}
        return render, out.alpha[None, ..., None], meta

    monkeypatch.setitem(sys.modules, "gsplat", types.SimpleNamespace(rasterization=fake_rasterization))
    params, viewmat, K = random_scene(40, 24)
    background = torch.tensor([0.2, 0.5, 1.0], dtype=torch.float64)
    via_adapter = rasterize(*params, viewmat, K, 24, 24, background, backend="gsplat")
    reference = rasterize(*params, viewmat, K, 24, 24, background, backend="dense")
    for name in ("rgb", "alpha", "depth"):
        assert torch.allclose(getattr(via_adapter, name), getattr(reference, name), atol=1e-12), name
    assert torch.equal(via_adapter.info.radii, reference.info.radii)


def test_gsplat_backend_without_gsplat_says_how_to_install_it(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "gsplat", None)
    params, viewmat, K = random_scene(5, 16)
    with pytest.raises(RuntimeError, match=r"\.\[cuda\]"):
        rasterize(*params, viewmat, K, 16, 16, backend="gsplat")
