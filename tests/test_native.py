"""The `native` CPU rasterizer (compiled projection and compositing, lift_core/splatting/native.py) held to the dense
reference: values and every gradient on random scenes with the awkward cases (behind the camera, off-screen, huge and
tiny Gaussians, saturated tiles), the compiled projection against the torch one, the torch backend in float32,
training, and the fall-back without numba."""

import math
import warnings

import pytest
import torch

from lift_core.splatting import native
from lift_core.splatting import rasterize as R
from tests.test_rasterize import random_scene

pytestmark = pytest.mark.skipif(not native.available(), reason="numba is not installed")


def awkward_scene(seed=0):
    """400 random Gaussians plus: 20 behind the camera, 20 far off-screen, 5 huge ones covering the image, 40 tiny
    ones, and a wall of 100 in front of the left half whose layers saturate its tiles."""
    params, viewmat, K = random_scene(400, 40, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    means, quats, scales, opacities, colors = params
    extra = []
    behind = torch.stack([torch.randn(20, generator=g), torch.randn(20, generator=g), -torch.rand(20, generator=g) - 0.5], -1)
    extra.append((behind, torch.full((20, 3), 0.2)))
    off = torch.stack([torch.rand(20, generator=g) * 20 + 10, torch.randn(20, generator=g), torch.full((20,), 4.0)], -1)
    extra.append((off, torch.full((20, 3), 0.3)))
    huge = torch.stack([torch.randn(5, generator=g) * 0.2, torch.randn(5, generator=g) * 0.2,
                        6.0 + 0.1 * torch.arange(5.0)], -1)          # distinct depths: no ties in the order
    extra.append((huge, torch.full((5, 3), 3.0)))
    tiny = torch.stack([torch.rand(40, generator=g) * 2 - 1, torch.rand(40, generator=g) * 2 - 1,
                        torch.rand(40, generator=g) + 3], -1)
    extra.append((tiny, torch.full((40, 3), 1e-3)))
    wall = torch.stack([-torch.rand(100, generator=g) * 0.3 - 0.3, torch.rand(100, generator=g) * 0.6 - 0.3,
                        torch.rand(100, generator=g) * 0.2 + 2.0], -1)
    extra.append((wall, torch.full((100, 3), 0.15)))
    for m, s in extra:
        n = len(m)
        means = torch.cat([means, m.double()])
        scales = torch.cat([scales, s.double()])
        quats = torch.cat([quats, torch.randn(n, 4, generator=g).double()])
        # At most 0.35: the 1/255 contour then lies inside 3 sigma, where the tile lists reach, so the dense
        # reference (every Gaussian at every pixel) is the exact answer for these too.
        op = torch.full((n,), 0.35) if s[0, 0] == 0.15 else torch.rand(n, generator=g) * 0.3 + 0.05
        opacities = torch.cat([opacities, op.double()])
        colors = torch.cat([colors, torch.rand(n, 3, generator=g).double()])
    return [means, quats, scales, opacities, colors], viewmat, K


def outputs_and_grads(backend, params, viewmat, K, W, dtype=torch.float64, H=None):
    H = W if H is None else H
    params = [p.to(dtype).clone().requires_grad_(True) for p in params]
    out = R.rasterize(*params, viewmat.to(dtype), K.to(dtype), W, H, torch.tensor([0.3, 0.6, 0.9], dtype=dtype),
                      backend=backend)
    out.info.means2d.retain_grad()
    target = torch.linspace(0, 1, W * H * 3, dtype=dtype).reshape(H, W, 3)
    loss = ((out.rgb - target) ** 2).sum() + 0.7 * out.alpha.sum() + 0.1 * out.depth.sum()
    loss.backward()
    return [out.rgb, out.alpha, out.depth], [p.grad for p in params] + [out.info.means2d.grad]


@pytest.mark.parametrize("seed", [0, 1])
def test_native_equals_the_dense_reference_in_values_and_every_gradient(seed):
    params, viewmat, K = awkward_scene(seed)
    ref_out, ref_grads = outputs_and_grads("dense", params, viewmat, K, 40)
    out, grads = outputs_and_grads("native", params, viewmat, K, 40)
    assert ref_out[1].max() > 0.9995 and ref_out[1].mean() > 0.3         # saturating pixels, a covered image
    for name, a, b in zip(["rgb", "alpha", "depth", "means", "quats", "scales", "opacities", "colors", "means2d"],
                          ref_out + ref_grads, out + grads):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5 * float(a.detach().abs().max()), msg=name)
    assert float(grads[0][400:420].abs().max()) == 0.0                   # behind the camera: no gradient
    assert float(grads[0][420:440].abs().max()) == 0.0                   # off-screen: none either


@pytest.mark.parametrize("W,H", [(45, 29), (29, 45)])
def test_native_equals_the_dense_reference_on_images_with_partial_edge_tiles(W, H):
    """Neither side a multiple of the 8-pixel tile, wider than tall and taller than wide: a swap of the tile
    columns and rows, or a lost edge tile, changes the image and its gradients."""
    params, viewmat, K = awkward_scene(3)
    K = K.clone()
    K[0, 2], K[1, 2] = W / 2 - 3.0, H / 2 + 2.0                  # off-centre: the image is not symmetric
    ref_out, ref_grads = outputs_and_grads("dense", params, viewmat, K, W, H=H)
    out, grads = outputs_and_grads("native", params, viewmat, K, W, H=H)
    assert out[0].shape == (H, W, 3) and ref_out[1][-1].max() > 0.1 and ref_out[1][:, -1].max() > 0.1   # edges drawn
    for name, a, b in zip(["rgb", "alpha", "depth", "means", "quats", "scales", "opacities", "colors", "means2d"],
                          ref_out + ref_grads, out + grads):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5 * float(a.detach().abs().max()), msg=name)


@pytest.mark.parametrize("case", ["no Gaussians", "all behind the camera", "all off-screen"])
def test_a_scene_with_nothing_to_draw_renders_the_background_with_zero_gradients(case):
    params, viewmat, K = random_scene(50, 24, seed=7)
    means = params[0].clone()
    if case == "no Gaussians":
        params = [p[:0] for p in params]
    else:
        means[:, 2] = -2.0 if case == "all behind the camera" else means[:, 2]
        if case == "all off-screen":
            means[:, 0] += 100.0
        params = [means, *params[1:]]
    for backend in ("dense", "native"):
        out, grads = outputs_and_grads(backend, params, viewmat, K, 27, H=17)
        assert out[0].shape == (17, 27, 3)
        assert torch.equal(out[0], torch.tensor([0.3, 0.6, 0.9], dtype=torch.float64).expand(17, 27, 3))
        assert not out[1].detach().any() and not out[2].detach().any()
        assert all(g is None or not g.any() for g in grads), backend


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_images_and_every_gradient_are_bit_identical_on_one_thread_and_on_two(dtype):
    """Compositing splits tiles over threads, each list entry's gradient is written by its tile alone and the entries
    are added per Gaussian in one fixed order: the thread count changes nothing, not one bit (the awkward scene at
    40 x 40 and at 97 x 61, partial tiles)."""
    from tasks.accelerator import cpu_threads

    params, viewmat, K = awkward_scene(seed=2)
    for W, H in ((40, 40), (97, 61)):
        runs = []
        for threads in (1, 2):
            with cpu_threads(threads):
                images, grads = outputs_and_grads("native", params, viewmat, K, W, dtype, H=H)
            runs.append([t.detach() for t in images] + grads)
        assert all(torch.equal(a, b) for a, b in zip(*runs)), (W, H)


def test_the_gradient_blocks_change_no_bit_and_bound_the_backwards_rows(monkeypatch):
    """The backward holds one block of tiles' gradient rows at a time (native.gradient_blocks): a budget of one byte
    (a block per tile) gives the gradients of the default budget (one block) bit for bit, and the rows a block
    needs stay within the budget's window plus the longest list."""
    params, viewmat, K = awkward_scene(seed=4)
    _, whole = outputs_and_grads("native", params, viewmat, K, 45, torch.float32, H=29)
    monkeypatch.setattr(native, "GRADIENT_BUDGET_BYTES", 1)
    _, blocked = outputs_and_grads("native", params, viewmat, K, 45, torch.float32, H=29)
    assert all(torch.equal(a, b) for a, b in zip(whole, blocked))
    counts = torch.randint(0, 300, (500,), generator=torch.Generator().manual_seed(0)).numpy()
    counts[17] = 5000
    for budget in (1, 40 * 1000, 40 * 10**6):
        blocks, rows = native.gradient_blocks(counts, 4, budget)
        sizes = [int(counts[a:b].sum()) for a, b in zip(blocks[:-1], blocks[1:])]
        assert blocks[0] == 0 and blocks[-1] == len(counts) and (blocks[1:] > blocks[:-1]).all()
        assert rows == max(sizes) <= max(1, budget // 40) + counts.max()


def test_compiled_projection_equals_the_torch_projection_and_its_gradients():
    """Every output and the gradients of a random linear function of them (the camera pose's included), for Gaussians
    behind the camera, at the near plane, beyond the Jacobian's clamp, with a zero quaternion, seen by a rotated camera
    with fx != fy."""
    g = torch.Generator().manual_seed(3)
    n = 600
    means = torch.randn(n, 3, generator=g, dtype=torch.float64) * 2 + torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64)
    means[:30, 2] = -1.0
    means[30:60, 2] = 0.005
    means[60:90, 0] = 40.0
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    quats[0] = 0.0
    scales = torch.exp(torch.randn(n, 3, generator=g, dtype=torch.float64) - 2)
    c, s_ = math.cos(0.3), math.sin(0.3)
    viewmat = torch.tensor([[1, 0, 0, 0.1], [0, c, -s_, -0.2], [0, s_, c, 0.5], [0, 0, 0, 1]], dtype=torch.float64)
    K = torch.tensor([[100.0, 0, 64], [0, 110, 50], [0, 0, 1]], dtype=torch.float64)
    weights = [torch.randn(n, k, generator=g, dtype=torch.float64) for k in (2, 3)] + [
        torch.randn(n, generator=g, dtype=torch.float64)]
    results = []
    for compiled in (False, True):
        leaves = [p.clone().requires_grad_(True) for p in (means, quats, scales, viewmat)]
        if compiled:
            out = native.project(*leaves, K, 128, 100)
        else:
            p = R.project(leaves[0], leaves[1], leaves[2], torch.ones(n, dtype=torch.float64), leaves[3], K, 128, 100)
            out = (p.means2d, p.conics, p.depths, p.radii)
        sum((o * w).sum() for o, w in zip(out[:3], weights)).backward()
        results.append((out, [x.grad for x in leaves]))
    (ref, ref_grads), (got, grads) = results
    assert torch.equal(got[3], ref[3]) and int((ref[3] == 0).sum()) > 60       # the same culled and kept
    assert float(ref_grads[3][:3].abs().min()) > 0 and not ref_grads[3][3].any()   # every pose entry matters
    for name, a, b in zip(["means2d", "conics", "depths", "d_means", "d_quats", "d_scales", "d_viewmat"],
                          list(ref[:3]) + ref_grads, list(got[:3]) + grads):
        torch.testing.assert_close(b, a, rtol=1e-9, atol=1e-9 * float(a.detach().abs().max()), msg=name)


def test_a_camera_that_needs_a_gradient_gets_one_from_the_native_backend():
    params, viewmat, K = random_scene(200, 32, seed=5)
    grads = []
    for backend in ("torch", "native"):
        vm = viewmat.clone().requires_grad_(True)
        out = R.rasterize(*params, vm, K, 32, 32, torch.ones(3, dtype=torch.float64), backend=backend)
        out.rgb.sum().backward()
        grads.append(vm.grad)
    assert float(grads[0].abs().max()) > 0
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-6, atol=1e-9)


def test_native_equals_the_torch_backend_in_float32():
    params, viewmat, K = awkward_scene(2)
    ref_out, ref_grads = outputs_and_grads("torch", params, viewmat, K, 40, torch.float32)
    out, grads = outputs_and_grads("native", params, viewmat, K, 40, torch.float32)
    for a, b in zip(ref_out + ref_grads, out + grads):
        assert b.dtype == torch.float32
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-4 * float(a.detach().abs().max()))


@pytest.mark.parametrize("seed,W,H", [(0, 40, 40), (1, 40, 40), (3, 45, 29), (3, 29, 45)])
def test_native_in_float32_is_the_dense_float64_reference_to_1e_4_in_images_and_1e_3_in_gradients(seed, W, H):
    """The compositing's float32 arithmetic (what training runs) against the dense reference in float64: images to a
    relative 1e-4 and every gradient to 1e-3 (the floors: 1e-6 and 1e-5 of each array's largest value)."""
    params, viewmat, K = awkward_scene(seed)
    ref_out, ref_grads = outputs_and_grads("dense", params, viewmat, K, W, H=H)
    out, grads = outputs_and_grads("native", params, viewmat, K, W, torch.float32, H=H)
    names = ["rgb", "alpha", "depth", "means", "quats", "scales", "opacities", "colors", "means2d"]
    for i, (name, a, b) in enumerate(zip(names, ref_out + ref_grads, out + grads)):
        assert b.dtype == torch.float32
        rtol, floor = (1e-4, 1e-6) if i < 3 else (1e-3, 1e-5)
        torch.testing.assert_close(b.detach().double(), a.detach(), rtol=rtol, atol=floor * float(a.detach().abs().max()),
                                   msg=name)


def test_training_with_either_cpu_backend_reaches_the_same_loss():
    params, viewmat, K = random_scene(300, 32, dtype=torch.float32, seed=4)
    target = torch.linspace(0, 1, 32 * 32 * 3).reshape(32, 32, 3)
    losses = {}
    for backend in ("torch", "native"):
        leaves = [p.clone().requires_grad_(True) for p in params]
        optimizer = torch.optim.Adam(leaves, lr=0.01)
        for _ in range(5):
            optimizer.zero_grad()
            out = R.rasterize(leaves[0], leaves[1], leaves[2], leaves[3].clamp(0.01, 0.99), leaves[4], viewmat, K,
                              32, 32, torch.ones(3), backend=backend)
            loss = ((out.rgb - target) ** 2).mean()
            loss.backward()
            optimizer.step()
        losses[backend] = loss.item()
    assert math.isclose(losses["native"], losses["torch"], rel_tol=1e-4)


@pytest.mark.slow
def test_threads_rendering_at_once_run_under_numbas_workqueue_layer():
    """Three threads rendering at once, under the threading layer numba falls back to without TBB or OpenMP, which
    aborts the process on a concurrent launch (`_LAUNCH` serialises the kernels): every thread's image equals the
    single-threaded one."""
    import subprocess
    import sys
    from pathlib import Path

    script = """
import threading, torch
from tests.test_rasterize import random_scene
from lift_core.splatting import rasterize as R
import numba
params, viewmat, K = random_scene(3000, 48, seed=1)
def render():
    return R.rasterize(*params, viewmat, K, 48, 40, torch.ones(3, dtype=torch.float64), backend="native").rgb
alone = render()
assert numba.threading_layer() == "workqueue", numba.threading_layer()
outs = []
def work():
    for _ in range(10):
        outs.append(render())
threads = [threading.Thread(target=work) for _ in range(3)]
[t.start() for t in threads]
[t.join() for t in threads]
assert len(outs) == 30 and all(torch.equal(o, alone) for o in outs)
print("same")
"""
    repo = Path(__file__).resolve().parent.parent
    proc = subprocess.run([sys.executable, "-c", script], cwd=repo, capture_output=True, text=True, timeout=600,
                          env={"PATH": "/usr/bin:/bin", "HOME": str(repo), "PYTHONPATH": str(repo),
                               "NUMBA_THREADING_LAYER": "workqueue"})
    assert proc.returncode == 0 and proc.stdout.strip() == "same", proc.stderr[-2000:]


def test_without_numba_auto_falls_back_to_torch_with_one_warning(monkeypatch):
    monkeypatch.setattr(native, "njit", None)
    monkeypatch.setattr(R, "_WARNED", False)
    with pytest.warns(UserWarning, match="numba is not installed"):
        assert R.resolve_backend("auto") == "torch"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert R.resolve_backend("auto") == "torch"                       # once only
    with pytest.raises(RuntimeError, match="pip install numba, or set training.rasterizer to auto or torch"):
        R.resolve_backend("native")
