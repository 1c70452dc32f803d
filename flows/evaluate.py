"""The evaluation flows (docs/evaluation.md):

- `evaluate_scene`: one dataset scene -> choose and store the views -> lift the input view (the `lift` flow) ->
  align, refine the ground-truth poses, score -> one row (also written to <out>/scenes/<scene>.json);
- `benchmark`: a dataset root and a scene list -> `evaluate_scene` per scene, `workers` at a time, each scene cached
  as a whole (an interrupted benchmark runs only the scenes it had not finished), a failed scene recorded as a row with
  its error while the others go on -> results.parquet, summary.md, summary.html (each scene's row with its input,
  ground-truth view and render side by side, from <out>/scenes/<scene>/comparison.png) and Prefect table and
  markdown artifacts.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path

from prefect import flow, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.task_runners import ThreadPoolTaskRunner
from prefect.transactions import CommitMode, transaction
from pydantic import Field

import lift_core
from flows.lift import LiftOptions, RunOptions, flow_error, lift
from lift_core.config import LiftConfig, with_overrides
from lift_core.evaluation.datasets import DatasetError, read_scene, scene_folders
from lift_core.evaluation.results import summarize, to_html, to_markdown, write_parquet
from tasks.evaluation import SCENE, prepare_views, score_scene, write_comparison
from tasks.progress import check_stop, run_stoppable
from tasks.stages import PERSIST, in_workspace
from tasks.workspace import StageRef, Workspace

MAX_WORKERS = 16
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
                 options: EvaluateOptions) -> dict:
    """One scene's row, by the `evaluate_scene` flow; `config` (options resolved) and the digest key the cache.

    Tasks run inside a task join its transaction, and Prefect commits their cache records only when it commits; an
    eager transaction around the flow commits each stage's record as the stage finishes, so a crash mid-scene loses
    only the stage that was running."""
    with transaction(commit_mode=CommitMode.EAGER):
        return evaluate_scene(kind, folder, options)


def failed_row(dataset: str, scene: str, config: LiftConfig, error: str) -> dict:
    return {"dataset": dataset, "scene": scene, "config": config.name, "status": "failed", "error": error,
            "state": "Failed", **_versions()}


@flow(name="benchmark", task_runner=ThreadPoolTaskRunner(max_workers=MAX_WORKERS), log_prints=True)
def benchmark(dataset: str, root: str, scenes: list[str] | None = None,
              options: EvaluateOptions = EvaluateOptions(), workers: int = 1) -> dict:
    """Evaluate the scenes of a dataset root (all of them when `scenes` is empty), `workers` at a time; return
    {"rows": [...], "summary": {...}} and write <out>/results.parquet and <out>/summary.md. SIGTERM or SIGINT stops
    the running scenes at their next step and writes no results; the run ends Cancelled."""
    return run_stoppable(_benchmark, dataset, root, scenes, options, workers)


def _benchmark(dataset: str, root: str, scenes: list[str] | None, options: EvaluateOptions, workers: int) -> dict:
    if not 1 <= workers <= MAX_WORKERS:
        raise ValueError(f"workers={workers}: must be between 1 and {MAX_WORKERS}")
    started = time.perf_counter()
    config = options.resolve()
    ws = Workspace.open(options.workspace)
    out = results_dir(options, ws)
    options = options.model_copy(update={"workspace": ws.root, "out": str(out)})
    bound = in_workspace(scene_result, ws)
    outcome: dict[str, object] = {}
    running = []
    for folder in scene_folders(dataset, root, scenes or None):
        try:
            scene_digest = read_scene(dataset, folder, min_width=config.input.width).digest()
        except DatasetError as exc:
            outcome[folder.name] = failed_row(dataset, folder.name, config, str(exc))
            continue
        while sum(not f.state.is_final() for f in running) >= workers:
            check_stop()
            time.sleep(0.2)
        future = bound.submit(ws, dataset, str(folder.resolve()), scene_digest, config, options)
        outcome[folder.name] = future
        running.append(future)
    rows = []
    for item in outcome.values():
        if not isinstance(item, dict):
            item.wait()
    check_stop()                # a stopped benchmark writes no results: its unfinished scenes are not failures
    for name, item in outcome.items():
        if isinstance(item, dict):
            rows.append(item)
            continue
        state = item.state
        if state.is_completed():
            rows.append({**state.result(), "state": state.name})
        else:
            error = state.result(raise_on_failure=False)
            rows.append(failed_row(dataset, name, config, f"{type(error).__name__}: {error}"))
    summary = {**summarize(rows), "seconds": round(time.perf_counter() - started, 2),
               "parquet": str(out / "results.parquet")}
    summary["parquet_rows"] = write_parquet(rows, out / "results.parquet")
    markdown = to_markdown(rows, summary)
    (out / "summary.md").write_text(markdown)
    pictures = {r["scene"]: path.read_bytes() for r in rows
                if (path := out / "scenes" / r["scene"] / COMPARISON).is_file() and r["status"] == "ok"}
    (out / "summary.html").write_text(to_html(rows, summary, pictures))
    columns = ("dataset", "scene", "config", "status", "state", "psnr", "ssim", "lpips", "psnr_before", "error")
    create_table_artifact(key="benchmark-results", table=[{c: r.get(c) for c in columns} for r in rows],
                          description=f"{dataset}: one row per scene")
    create_markdown_artifact(key="benchmark-summary", markdown=markdown, description=f"{dataset} benchmark")
    return {"rows": rows, "summary": summary}


def run_benchmark(dataset: str, root: str, scenes: list[str] | None, options: EvaluateOptions, workers: int = 1,
                  dask: str | None = None) -> tuple[dict | None, str | None]:
    """Run the `benchmark` flow in this process, its scenes `workers` at a time or on the Dask cluster at address
    `dask` (prefect-dask); return ({"rows", "summary"}, None), or (None, the error) when the flow itself failed."""
    flow_ = benchmark
    if dask:
        from prefect_dask import DaskTaskRunner

        flow_ = benchmark.with_options(task_runner=DaskTaskRunner(address=dask))
    state = flow_(dataset, root, scenes, options, workers, return_state=True)
    if state.is_completed():
        return state.result(), None
    return None, flow_error(state)
