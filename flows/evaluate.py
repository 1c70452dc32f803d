"""The evaluation flows (docs/evaluation.md):

- `evaluate_scene`: one dataset scene -> choose and store the views -> lift the input view (the `lift` flow) ->
  align, refine the ground-truth poses, score -> one row (also written to <out>/scenes/<scene>/row.json); also the
  `evaluate-scene` deployment, one run per scene when a benchmark fans out to a work pool;
- `benchmark`: a dataset root and a scene list -> the `benchmark-scenes` subflow, one `scene-result` task per scene
  (in this process `workers` at a time, on a Dask cluster, or each as an `evaluate-scene` deployment run), each cached
  as a whole (an interrupted benchmark runs only the scenes it had not finished), a failed scene recorded as a row with
  its error while the others go on -> results.parquet, summary.md, summary.html (each scene's row with its input,
  ground-truth view and render side by side, from <out>/scenes/<scene>/comparison.png) and Prefect table and
  markdown artifacts.
"""

# No `from __future__ import annotations`: a flow shipped to a Dask worker is pickled by value, and Prefect
# validates its parameters from the annotations, which must then be objects, not names.

import json
import platform
import sys
import threading
import time
from pathlib import Path

from prefect import flow, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.client.orchestration import get_client
from prefect.context import FlowRunContext
from prefect.deployments import run_deployment
from prefect.futures import PrefectFlowRunFuture
from prefect.states import Cancelling
from prefect.task_runners import ThreadPoolTaskRunner
from prefect.transactions import CommitMode, transaction
from pydantic import Field

import lift_core
from flows.lift import LiftOptions, RunOptions, flow_error, lift
from lift_core.config import LiftConfig, with_overrides
from lift_core.evaluation.datasets import DatasetError, read_scene, scene_folders
from lift_core.evaluation.results import summarize, to_html, to_markdown, write_parquet
from tasks.evaluation import SCENE, prepare_views, score_scene, write_comparison
from tasks.progress import StopRequested, check_stop, run_stoppable
from tasks.stages import PERSIST, in_workspace
from tasks.workspace import StageRef, Workspace

MAX_LOCAL_WORKERS = 16        # scenes at once in this process
MAX_WORKERS = 64              # deployment runs in flight at once (each waited on by one thread here)
STOP_CHECK_SECONDS = 1.0      # how long a wait on a scene goes before it looks for a stop request
STATE_CHECK_SECONDS = 60.0    # how often a wait on a deployment run reads its state, in case an event was missed
COMPARISON = "comparison.png"     # per scene, in <out>/scenes/<scene>/: input | ground truth | render


class EvaluateOptions(RunOptions):
    """Options of an evaluation besides the dataset (the deployment's parameters); the config's `evaluation`
    section is the protocol."""

    out: str | None = Field(default=None, description="results folder (default <workspace>/benchmarks)")


def results_dir(options: EvaluateOptions, ws: Workspace) -> Path:
    return Path(options.out).expanduser().resolve() if options.out else Path(ws.root) / "benchmarks"


def _versions() -> dict:
    import prefect
    import torch

    return {"version_lift3d": lift_core.__version__, "version_torch": torch.__version__,
            "version_prefect": prefect.__version__, "version_python": platform.python_version()}


def _worker() -> str | None:
    """Who runs this scene: the Dask worker (its address) or the Prefect worker (its name, a label the worker gives
    the flow runs it starts); None in a process of its own."""
    if "distributed" in sys.modules:
        from distributed import get_worker

        try:
            return get_worker().address
        except ValueError:            # not on a Dask worker
            pass
    context = FlowRunContext.get()
    labels = context.flow_run.labels if context and context.flow_run else {}
    return labels.get("prefect.worker.name")


@flow(name="evaluate-scene", log_prints=True)
def evaluate_scene(dataset: str, folder: str, options: EvaluateOptions = EvaluateOptions()) -> dict:
    """Evaluate one scene folder of `dataset`; return its row (metrics before and after refinement, per view too)."""
    return run_stoppable(_evaluate_scene, dataset, folder, options)


def _evaluate_scene(dataset: str, folder: str, options: EvaluateOptions) -> dict:
    started = time.perf_counter()
    config = options.resolve()
    ws = Workspace.open(options.workspace)
    scene = read_scene(dataset, folder, min_width=config.input.width)
    views = in_workspace(prepare_views, ws)(ws, dataset, str(Path(folder).resolve()), scene.digest(), config)
    focal = [f"generation.fov_x_deg={views.facts['fov_x_deg']:.6f}"] if config.evaluation.known_focal else []
    scene_out = results_dir(options, ws) / "scenes" / scene.name
    lift_options = LiftOptions(config=options.config, set=[*options.set, *focal], workspace=ws.root,
                               out=str(scene_out / "lift"))
    lifted = time.perf_counter()
    report = lift(views.facts["input_png"], lift_options)
    seconds_lift = time.perf_counter() - lifted
    digest, key = report["image"]["digest"], report["keys"]["gaussians"]
    gaussians = StageRef(stage="gaussians", key=key, image=digest, group=Workspace.group(digest, "gaussians", key))
    scored = time.perf_counter()
    scores = in_workspace(score_scene, ws)(ws, views, gaussians, with_overrides(config, focal))
    write_comparison(ws, views, gaussians, scores, config, scene_out / COMPARISON)
    backends = report["backends"]
    row = {"dataset": dataset, "scene": scene.name, "config": config.name, "status": "ok", "error": None,
           "worker": _worker(),
           **{k: v for k, v in scores.items() if k != "views"},
           "scene_views": views.facts["scene_views"], "resolution": [config.input.width, config.input.height],
           "gaussians": report["counts"]["gaussians"], "refine_iterations": config.evaluation.refine_iterations,
           "generation_backend": backends["generation"]["backend"], "matching_backend": backends["matching"]["backend"],
           "depth_backend": backends["depth"]["backend"], "rasterizer": backends["rasterizer"]["backend"],
           "weight_free": any(b.get("stand_in") for b in backends.values()),
           **_versions(), "seconds_lift": round(seconds_lift, 2),
           "seconds_eval": round(time.perf_counter() - scored, 2),
           "seconds": round(time.perf_counter() - started, 2), "views": scores["views"]}
    scene_out.mkdir(parents=True, exist_ok=True)
    (scene_out / "row.json").write_text(json.dumps(row, indent=1))
    return row


@task(name="scene-result", cache_policy=SCENE, **PERSIST)
def scene_result(ws: Workspace, kind: str, folder: str, scene_digest: str, config: LiftConfig,
                 options: EvaluateOptions, scene_deployment: str | None = None) -> dict:
    """One scene's row, by the `evaluate_scene` flow, run here or (`scene_deployment`) as a run of that deployment on
    its work pool; `config` (options resolved) and the digest key the cache, so a scene evaluated either way is cached
    for both.

    Tasks run inside a task join its transaction, and Prefect commits their cache records only when it commits; an
    eager transaction around the flow commits each stage's record as the stage finishes, so a crash mid-scene loses
    only the stage that was running."""
    if scene_deployment:
        return _scene_run(scene_deployment, kind, folder, options)
    with transaction(commit_mode=CommitMode.EAGER):
        return evaluate_scene(kind, folder, options)


def _scene_run(deployment: str, kind: str, folder: str, options: EvaluateOptions) -> dict:
    """Run `evaluate_scene` as a run of `deployment`, wait for it on the server's events, and read the row it wrote
    to <out>/scenes/<scene>/row.json (the results folder is on a path the pool's workers share). A stop request
    cancels the child run."""
    child = run_deployment(deployment, parameters={"dataset": kind, "folder": folder,
                                                   "options": options.model_dump(mode="json")}, timeout=0)
    future = PrefectFlowRunFuture(child.id)
    finished = threading.Event()
    future.add_done_callback(lambda _: finished.set())      # the server's terminal-state event, no polling
    last_read = time.monotonic()
    while not finished.wait(timeout=STOP_CHECK_SECONDS):
        try:
            check_stop()
        except StopRequested:
            with get_client(sync_client=True) as client:
                client.set_flow_run_state(child.id, Cancelling(message="the benchmark was stopped"), force=True)
            raise
        if time.monotonic() - last_read >= STATE_CHECK_SECONDS:      # in case the event was missed
            last_read = time.monotonic()
            if future.state.is_final():
                break
    state = future.state
    if not state.is_completed():
        raise RuntimeError(f"{deployment} run {child.name} ended {state.name}: {state.message}")
    return json.loads((Path(options.out) / "scenes" / Path(folder).name / "row.json").read_text())


def failed_row(dataset: str, scene: str, config: LiftConfig, error: str) -> dict:
    return {"dataset": dataset, "scene": scene, "config": config.name, "status": "failed", "error": error,
            "state": "Failed", "worker": None, **_versions()}


@flow(name="benchmark", log_prints=True)
def benchmark(dataset: str, root: str, scenes: list[str] | None = None,
              options: EvaluateOptions = EvaluateOptions(), workers: int | None = None, dask: str | None = None,
              scene_deployment: str | None = None) -> dict:
    """Evaluate the scenes of a dataset root (all of them when `scenes` is empty) and return
    {"rows": [...], "summary": {...}}; write <out>/results.parquet, summary.md and summary.html.

    Where the scenes run: in this process, `workers` at a time (default 1); on the Dask cluster whose scheduler is at
    address `dask` (prefect-dask), every scene handed to the cluster at once; or, with `scene_deployment` (such as
    "evaluate-scene/evaluate-scene"), as one run of that deployment per scene, every worker of its work pool pulling
    scenes (at most `workers` in flight when given). SIGTERM or SIGINT stops the running scenes at their next step
    (on Dask, scenes not yet started; the deployment's child runs are cancelled) and writes no results; the run ends
    Cancelled."""
    return run_stoppable(_benchmark, dataset, root, scenes, options, workers, dask, scene_deployment)


def _task_runner(workers: int | None, dask: str | None, scene_deployment: str | None, scenes: int):
    if dask and scene_deployment:
        raise ValueError("dask and scene_deployment: give one (scenes run on a Dask cluster or a work pool)")
    if dask and workers is not None:
        raise ValueError(f"workers={workers} with dask: the cluster's worker threads decide how many scenes run at "
                         "once; leave workers out")
    limit = MAX_WORKERS if scene_deployment else MAX_LOCAL_WORKERS
    if workers is not None and not 1 <= workers <= limit:
        raise ValueError(f"workers={workers}: must be between 1 and {limit}")
    if dask:
        from prefect_dask import DaskTaskRunner

        return DaskTaskRunner(address=dask)
    default = min(max(scenes, 1), MAX_WORKERS) if scene_deployment else 1
    return ThreadPoolTaskRunner(max_workers=workers or default)


def _benchmark(dataset: str, root: str, scenes: list[str] | None, options: EvaluateOptions, workers: int | None,
               dask: str | None, scene_deployment: str | None) -> dict:
    started = time.perf_counter()
    config = options.resolve()
    ws = Workspace.open(options.workspace)
    out = results_dir(options, ws)
    options = options.model_copy(update={"workspace": ws.root, "out": str(out)})
    outcome: dict[str, dict | tuple[str, str]] = {}
    for folder in scene_folders(dataset, root, scenes or None):
        try:
            outcome[folder.name] = (str(folder.resolve()),
                                    read_scene(dataset, folder, min_width=config.input.width).digest())
        except DatasetError as exc:
            outcome[folder.name] = failed_row(dataset, folder.name, config, str(exc))
    todo = {name: item for name, item in outcome.items() if isinstance(item, tuple)}
    runner = _task_runner(workers, dask, scene_deployment, len(todo))
    outcome.update(run_scenes.with_options(task_runner=runner)(dataset, todo, options, scene_deployment))
    rows = list(outcome.values())
    summary = {**summarize(rows), "seconds": round(time.perf_counter() - started, 2),
               "parquet": str(out / "results.parquet")}
    summary["parquet_rows"] = write_parquet(rows, out / "results.parquet")
    markdown = to_markdown(rows, summary)
    (out / "summary.md").write_text(markdown)
    pictures = {r["scene"]: path.read_bytes() for r in rows
                if (path := out / "scenes" / r["scene"] / COMPARISON).is_file() and r["status"] == "ok"}
    (out / "summary.html").write_text(to_html(rows, summary, pictures))
    columns = ("dataset", "scene", "config", "status", "state", "worker", "psnr", "ssim", "lpips", "psnr_before",
               "error")
    create_table_artifact(key="benchmark-results", table=[{c: r.get(c) for c in columns} for r in rows],
                          description=f"{dataset}: one row per scene")
    create_markdown_artifact(key="benchmark-summary", markdown=markdown, description=f"{dataset} benchmark")
    return {"rows": rows, "summary": summary}


@flow(name="benchmark-scenes")
def run_scenes(dataset: str, scenes: dict[str, tuple[str, str]], options: EvaluateOptions,
               scene_deployment: str | None = None) -> dict[str, dict]:
    """One `scene-result` task per scene ({name: (folder, content digest)}) on this flow's task runner (threads or
    Dask, chosen by `benchmark`); return {name: row}, a failed scene (or one its Dask worker died under) as a row
    with its error."""
    config, ws = options.resolve(), Workspace.open(options.workspace)
    bound = in_workspace(scene_result, ws)
    futures = {name: bound.submit(ws, dataset, folder, digest, config, options, scene_deployment)
               for name, (folder, digest) in scenes.items()}
    try:
        for future in futures.values():       # waits in slices, so a stop request is seen while scenes run
            while not future.wrapped_future.done():
                check_stop()
                future.wait(timeout=STOP_CHECK_SECONDS)
        check_stop()         # a stopped benchmark writes no results: its unfinished scenes are not failures
    except StopRequested:
        for future in futures.values():
            future.wrapped_future.cancel()    # scenes not started do not start
        raise
    rows = {}
    for name, future in futures.items():
        try:
            state = future.wrapped_future.result()    # the task run's final state (threads and Dask alike)
        except Exception as exc:                      # the runner lost the task: its Dask worker died (KilledWorker)
            rows[name] = failed_row(dataset, name, config, f"{type(exc).__name__}: {exc}")
            continue
        if state.is_completed():
            rows[name] = {**state.result(), "state": state.name}
        else:
            error = state.result(raise_on_failure=False)
            rows[name] = failed_row(dataset, name, config, f"{type(error).__name__}: {error}")
    return rows


def run_benchmark(dataset: str, root: str, scenes: list[str] | None, options: EvaluateOptions,
                  workers: int | None = None, dask: str | None = None,
                  scene_deployment: str | None = None) -> tuple[dict | None, str | None]:
    """Run the `benchmark` flow; return ({"rows", "summary"}, None), or (None, the error) when the flow itself
    failed."""
    state = benchmark(dataset, root, scenes, options, workers, dask, scene_deployment, return_state=True)
    if state.is_completed():
        return state.result(), None
    return None, flow_error(state)
