"""One stage at a time on each accelerator (docs/workflow.md, "Accelerators"), and each scene's share of the CPU.

The stages that run networks (generate-clip, estimate-depth, match-views, train) hold the CUDA devices their settings
name while they compute (`lift_core.pipeline.stage_devices`). In one process that is a lock per device, taken without
the Prefect API, so that the clips of a level never run two models on one GPU at once; work on the CPU holds nothing.
Across processes and machines (work-pool runs, Dask workers sharing a GPU) nothing is held unless the user names a
Prefect global concurrency limit in LIFT3D_GPU_LIMIT (`prefect gcl create gpu --limit 1`, then LIFT3D_GPU_LIMIT=gpu
where the runs start): such a stage then also holds one slot of it while it computes, through the server's API. Its
wait for a slot hears a stop request every few seconds and ends with an error after LIFT3D_GPU_WAIT_S (a day unless
set). A cached stage holds nothing: the cache answers before the stage's body runs.

On the CPU a scene (a lift, or an evaluated scene with its lift) runs its torch and numba work on `threads` threads
(`cpu_threads`): the cores this process may use divided by the scenes it runs at once, unless the user sets it. The
benchmark's thread runner runs `workers` scenes at once; Dask workers one per worker thread on their host; anything
else one.
Both libraries keep the setting per thread, so the scene's flow sets it in its own thread and each task it submits to
a thread runner sets it again in the runner's thread (`cpu_threads()` there reads it from the context Prefect copies
into that thread).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager
from contextvars import ContextVar

from prefect import get_run_logger
from prefect.concurrency._asyncio import ConcurrencySlotAcquisitionError  # raised by sync's too; not re-exported
from prefect.concurrency.sync import concurrency

from lift_core.config import TrainingSettings
from lift_core.pipeline import cpu_threads as threads_in_this_thread
from lift_core.splatting import native
from lift_core.splatting.rasterize import prepare_native, resolve_backend
from lift_core.splatting.trainer import training_device
from tasks.progress import check_stop

GPU_LIMIT = "LIFT3D_GPU_LIMIT"      # names a Prefect global concurrency limit held by GPU stages across processes
_LOCKS: dict[str, threading.Lock] = {}
_LOCKS_GUARD = threading.Lock()
WAIT_STEP_S = 0.5                   # how often a stage waiting for a device looks for a stop request
GPU_WAIT = "LIFT3D_GPU_WAIT_S"      # the longest a stage waits for a LIFT3D_GPU_LIMIT slot, in seconds
DEFAULT_GPU_WAIT_S = 24 * 3600.0
SLOT_STEP_S = 2.0                   # how long one ask for a slot waits before the stage looks for a stop request
_SCENE_THREADS: ContextVar[int | None] = ContextVar("lift3d_scene_threads", default=None)


def machine_cores() -> int:
    """The cores this process may run on (its affinity mask: taskset, a container's cpuset)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _scenes_at_once() -> int:
    """Scenes sharing this machine's cores when nobody said: on a Dask worker, one per thread of the workers on its
    host (a thread runs one task, as Dask counts cores: `dask worker --nworkers 2` gives each half the threads), else
    one."""
    if "distributed" in sys.modules:
        from distributed import get_client, get_worker

        try:
            worker = get_worker()
        except ValueError:            # not on a Dask worker
            return 1
        workers = get_client().scheduler_info(n_workers=-1)["workers"].values()
        return max(worker.state.nthreads, sum(w["nthreads"] for w in workers if w["host"] == worker.host))
    return 1


def scene_threads(threads: int | None = None, scenes: int | None = None) -> int:
    """CPU threads for one scene: `threads` when given; else the enclosing scene's (a lift inside an evaluated
    scene); else this process's cores divided by `scenes` (default: `_scenes_at_once`), at least one."""
    if threads is not None:
        return threads
    if (inherited := _SCENE_THREADS.get()) is not None:
        return inherited
    return max(1, machine_cores() // (scenes or _scenes_at_once()))


@contextmanager
def cpu_threads(threads: int | None = None) -> Iterator[int]:
    """Within: this thread's torch and numba work on `scene_threads(threads)` threads, and the tasks it submits told
    so (their own `cpu_threads()`); yield that number. The thread's own settings come back after."""
    n = scene_threads(threads)
    token = _SCENE_THREADS.set(n)
    try:
        with threads_in_this_thread(n):
            yield n
    finally:
        _SCENE_THREADS.reset(token)


def _lock(device: str) -> threading.Lock:
    with _LOCKS_GUARD:
        return _LOCKS.setdefault(device, threading.Lock())


@contextmanager
def holding(devices: Sequence[str]) -> Iterator[None]:
    """Within: `devices` (CUDA device names, as `stage_devices` gives them) held by this stage; a stop request ends
    the wait for them (StopRequested)."""
    if not devices:
        yield
        return
    with ExitStack() as stack:
        for device in sorted(set(devices)):     # one order everywhere: two stages never wait on each other
            lock = _lock(device)
            while not lock.acquire(timeout=WAIT_STEP_S):
                check_stop()
            stack.callback(lock.release)
        limit = os.environ.get(GPU_LIMIT)
        if limit:
            _hold_slot(stack, limit)
        yield


def _hold_slot(stack: ExitStack, limit: str) -> None:
    """Take one slot of the global concurrency limit `limit` into `stack`, asking the server again every
    SLOT_STEP_S seconds and hearing a stop request between asks; after LIFT3D_GPU_WAIT_S seconds without one, an
    error that says so."""
    wait = float(os.environ.get(GPU_WAIT, DEFAULT_GPU_WAIT_S))
    deadline = time.monotonic() + wait
    while True:
        try:
            stack.enter_context(concurrency(limit, occupy=1, strict=True,
                                            timeout_seconds=min(SLOT_STEP_S, max(0.1, deadline - time.monotonic()))))
            return
        except ConcurrencySlotAcquisitionError as exc:
            raise RuntimeError(f"{GPU_LIMIT}={limit}: the Prefect server has no global concurrency limit of that "
                               f"name ({exc}); create it (prefect gcl create {limit} --limit 1) or unset "
                               f"{GPU_LIMIT}") from None
        except TimeoutError:
            check_stop()
            if time.monotonic() >= deadline:
                raise RuntimeError(f"{GPU_LIMIT}={limit}: no slot came free in {wait:g} s ({GPU_WAIT}); another "
                                   "run holds the GPU (`prefect gcl inspect " f"{limit}` says which), or raise "
                                   f"{GPU_WAIT}") from None


def rasterizer_ready(training: TrainingSettings | None = None) -> None:
    """Before a stage renders on the CPU (`training`'s device and rasterizer; None: scoring, which renders on the
    CPU with the `auto` rasterizer): the native rasterizer's kernels ready in this process
    (`rasterize.prepare_native`), and when that compiled them, one log line saying how long it took and where numba
    keeps them."""
    device, backend = training_device(training.device, training.rasterizer) if training else \
        ("cpu", resolve_backend("auto"))
    if str(device) != "cpu" or backend != "native":
        return
    seconds = prepare_native()
    if seconds is not None:
        get_run_logger().info(f"compiled the native rasterizer's kernels in {seconds:.1f} s: once for this code, "
                              f"numba, Python and CPU; numba keeps them in {native.cache_dir()} (NUMBA_CACHE_DIR "
                              "sets where)")
