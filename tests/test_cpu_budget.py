"""One CPU budget: each scene's torch and numba threads (`tasks.accelerator.cpu_threads`), kernels launched from
several threads at once (numba's thread-safe layers, or turns under workqueue), and the kernels made ready once."""

from __future__ import annotations

import contextvars
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from lift_core import pipeline
from lift_core.splatting import native
from tasks.accelerator import cpu_threads, machine_cores, scene_threads

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.skipif(not native.available(), reason="numba is not installed")


def in_thread(body):
    """body() run in a fresh thread (the context copied, as Prefect's thread runner does); its result."""
    out = {}
    context = contextvars.copy_context()
    thread = threading.Thread(target=lambda: out.setdefault("value", context.run(body)))
    thread.start()
    thread.join()
    return out["value"]


def counts():
    return torch.get_num_threads(), native.threads()


def test_cpu_threads_sets_the_calling_threads_torch_and_numba_counts_and_gives_them_back():
    cores = machine_cores()
    if cores < 2:
        pytest.skip("needs two cores to tell one thread from all")

    def body():
        before = counts()
        with pipeline.cpu_threads(1):
            inside = counts()
        return before, inside, counts()

    started, release, seen = threading.Event(), threading.Event(), {}

    def neighbour():                      # a thread already running keeps its own counts
        seen["before"] = counts()
        started.set()
        release.wait()
        seen["after"] = counts()

    thread = threading.Thread(target=neighbour)
    thread.start()
    started.wait()
    before, inside, after = in_thread(body)
    release.set()
    thread.join()
    assert inside == (1, 1)
    assert after == before == (cores, cores)
    assert seen["after"] == seen["before"] == (cores, cores)


def test_a_scene_gets_the_cores_divided_by_the_scenes_at_once_and_its_tasks_inherit_its_share():
    cores = machine_cores()
    assert scene_threads(None, 1) == cores
    assert scene_threads(None, 2) == max(1, cores // 2)
    assert scene_threads(None, 4 * cores) == 1
    assert scene_threads(3, 2) == 3                       # the user's setting wins

    def scene():
        with cpu_threads(1) as n:
            return n, scene_threads(), in_thread(lambda: (scene_threads(), _task_counts()))

    def _task_counts():
        with cpu_threads():                               # what a submitted stage task does
            return counts()

    n, inherited, (task_share, task_counts) = in_thread(scene)
    assert (n, inherited, task_share, task_counts) == (1, 1, 1, (1, 1))
    assert in_thread(scene_threads) == cores              # outside a scene: the machine's


def scene_of(seed: int, n: int = 300):
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([2.0, 1.5, 0.5]) + torch.tensor([0.0, 0.0, 3.0])
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=1)
    scales = torch.rand(n, 3, generator=g) * 0.08 + 0.01
    opacities = torch.rand(n, generator=g) * 0.8 + 0.1
    colors = torch.rand(n, 3, generator=g)
    return means, quats, scales, opacities, colors


def render_and_grad(seed: int) -> list[np.ndarray]:
    """A 70 x 45 render of a random scene (partial edge tiles) and its gradients, camera included."""
    from lift_core.splatting.rasterize import rasterize_native

    means, quats, scales, opacities, colors = (t.requires_grad_() for t in scene_of(seed))
    viewmat = torch.eye(4, requires_grad=True)
    K = torch.tensor([[60.0, 0.0, 35.0], [0.0, 60.0, 22.5], [0.0, 0.0, 1.0]])
    with pipeline.cpu_threads(1):
        out = rasterize_native(means, quats, scales, opacities, colors, viewmat, K, 70, 45)
        (out.rgb.square().sum() + out.depth.sum()).backward()
    return [x.detach().numpy().copy() for x in (out.rgb, out.depth, means.grad, scales.grad, viewmat.grad)]


def test_kernels_launched_from_two_threads_at_once_give_what_they_give_one_after_the_other():
    alone = [render_and_grad(seed) for seed in (1, 2)]
    together: dict[int, list] = {}
    barrier = threading.Barrier(2)

    def run(seed):
        barrier.wait()
        for _ in range(5):
            together[seed] = render_and_grad(seed)

    threads = [threading.Thread(target=run, args=(seed,)) for seed in (1, 2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for seed, expected in zip((1, 2), alone):
        for a, b in zip(together[seed], expected):
            np.testing.assert_array_equal(a, b)


TWO_THREADS = """
import threading
import numpy as np
import torch
from lift_core.splatting import native
from lift_core.splatting.gaussians import knn_mean_distance
from tests.test_cpu_budget import render_and_grad
expected = render_and_grad(1)
cloud = torch.rand(3000, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
scales = knn_mean_distance(cloud).numpy()
errors = []
def run():
    for _ in range(20):
        if not all(np.array_equal(a, b) for a, b in zip(render_and_grad(1), expected)):
            errors.append("differs")
def initialise():      # a scene starting its training (the point initialisation's kNN kernel) beside one rendering
    for _ in range(20):
        if not np.array_equal(knn_mean_distance(cloud).numpy(), scales):
            errors.append("knn differs")
threads = [threading.Thread(target=body) for body in (run, run, initialise)]
[t.start() for t in threads]
[t.join() for t in threads]
print(native.threading_layer(), len(errors))
"""


def test_under_numbas_workqueue_layer_threads_take_turns_instead_of_aborting_the_process():
    """Two threads rendering and one initialising points (the kNN kernel) at once: without the launch rule on every
    parallel kernel, numba's workqueue layer aborts the process."""
    env = {**os.environ, "NUMBA_THREADING_LAYER": "workqueue", "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-c", TWO_THREADS], env=env, cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["workqueue", "0"]


READY = """
import time
import torch
from lift_core.splatting import gaussians, native, rasterize
print("imported", flush=True)
with torch.no_grad():                    # a process whose first render only scores or renders
    first = rasterize.prepare_native()
ready = time.time()
kernels = (native._forward, native._backward, native._fill, native._project_forward,
           native._project_backward, gaussians._grid_knn)
print(all(k.stats.cache_hits or k.stats.cache_misses for k in kernels), first is None or first > 0,
      rasterize.prepare_native(), ready)
"""


def test_prepare_native_readies_every_kernel_once_per_process_taking_its_turn_at_the_cache():
    """Every kernel (the kNN one too) is loaded or compiled by the first call, under torch.no_grad too (its
    warm-up takes a gradient), and a later call does nothing; while another process holds the kernel cache's lock
    (compiling), a process's prepare waits for it."""
    import fcntl

    from lift_core.splatting import native

    lock = open(Path(native.cache_dir()) / "prepare.lock", "a")
    fcntl.flock(lock, fcntl.LOCK_EX)                # as a process compiling the kernels holds it
    try:
        child = subprocess.Popen([sys.executable, "-c", READY], env={**os.environ, "PYTHONPATH": str(ROOT)},
                                 cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert child.stdout.readline() == "imported\n"
        time.sleep(1.0)
    finally:
        released = time.time()
        fcntl.flock(lock, fcntl.LOCK_UN)
        lock.close()
    stdout, stderr = child.communicate(timeout=300)
    assert child.returncode == 0, stderr[-2000:]
    *checks, ready = stdout.split()
    assert checks == ["True", "True", "None"] and float(ready) >= released      # ready only once the lock was free
