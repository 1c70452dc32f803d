"""The `lift` flow: one image to canonical 3D Gaussians and the run folder's files (docs/workflow.md).

    plan -> clips, level by level (a level's clips in parallel) -> depth -> matching -> alignment -> calibration
    -> training -> video -> export -> report

Every stage is a cached task (tasks/): a re-run reuses what is finished, a changed setting re-runs that stage and what
follows. The stages that run networks on a GPU hold it while they compute, one at a time per device in a process, and
across processes a Prefect global concurrency limit the user names in LIFT3D_GPU_LIMIT (tasks/accelerator.py).
"""

# No `from __future__ import annotations`: a flow shipped to a Dask worker is pickled by value, and Prefect
# validates its parameters from the annotations, which must then be objects, not names.

import time
from pathlib import Path

from prefect import flow
from prefect.artifacts import create_progress_artifact, update_progress_artifact
from prefect.task_runners import ThreadPoolTaskRunner
from pydantic import BaseModel, Field

from lift_core import pipeline
from lift_core.config import LiftConfig, load_config, with_overrides
from lift_core.images import read_input_image
from lift_core.trajectory import Plan, plan_trajectory
from tasks.accelerator import cpu_threads
from tasks.outputs import export, render_video
from tasks.progress import ProgressBar, run_stoppable
from tasks.report import build_report, report_pictures, write_report
from tasks.stages import (
    align,
    calibrate_depth,
    estimate_depth,
    generate_clip,
    in_workspace,
    ingest_image,
    match_views,
    read_gaussians,
    train,
)
from tasks.workspace import StageRef, Workspace, experiment_identity


def flow_error(state) -> str:
    """What ended a flow run that did not complete: its exception, or its state's message (a Cancelled run's says
    why)."""
    if state.is_cancelled():
        return f"{state.name}: {state.message}"
    error = state.result(raise_on_failure=False)
    return f"{type(error).__name__}: {error}" if isinstance(error, BaseException) else f"{state.name}: {state.message}"


class RunOptions(BaseModel):
    """What every flow's options share: the config and its overrides, the workspace, an output folder."""

    config: str = Field(default="cpu-small", description="a preset in configs/ or a YAML file")
    set: list[str] = Field(default_factory=list, description="overrides, key.path=value (YAML values)")
    workspace: str | None = Field(default=None, description="workspace folder (default $LIFT3D_WORKSPACE or "
                                  "~/.cache/lift3d); runs sharing one reuse each other's finished stages")
    threads: int | None = Field(default=None, ge=1, description="CPU threads of one scene's torch and numba work "
                                "(default: the cores this process may use divided by the scenes it runs at once)")

    def resolve(self) -> LiftConfig:
        """The config with the overrides applied."""
        return with_overrides(load_config(self.config), self.set)


class LiftOptions(RunOptions):
    """Options of a lift besides the image (the deployment's parameters)."""

    out: str | None = Field(default=None, description="run folder (default <workspace>/runs/<image stem>-<experiment "
                            "identity>: one per photo, config and code)")


def run_folder(options: LiftOptions, ws: Workspace, image: str, digest: str, config: LiftConfig) -> Path:
    """`options.out`, else `<workspace>/runs/<image stem>-<experiment identity>`: one folder per photo, effective
    config and code (tasks.workspace.experiment_identity), so two presets or overrides never share one."""
    return Path(options.out).expanduser().resolve() if options.out else \
        Path(ws.root) / "runs" / f"{Path(image).stem}-{experiment_identity(ws, config, digest)}"


class StageLog:
    """Runs stage tasks, keeps each one's final state name (Completed, Cached, ...) and wall time, and moves the
    flow's progress artifact."""

    def __init__(self, ws: Workspace, total: int):
        self.ws = ws
        self.started = time.time()
        self.rows: list[dict] = []
        self.total = total
        self.progress = create_progress_artifact(progress=0.0, key="lift-progress", description="stages finished")

    def _advance(self, name: str, state, started: float) -> StageRef:
        """Record a finished stage: its state, this run's seconds and the seconds it took to compute (this run's
        when it computed it, the computing run's when the cache served it); return its reference."""
        ref = state.result()
        seconds = round(time.perf_counter() - started, 3)
        if state.name == "Completed":
            self.ws.record_seconds(ref.key, seconds)
        computed = seconds if state.name == "Completed" else self.ws.recorded_seconds(ref.key)
        row = {"stage": name, "state": state.name, "seconds": seconds, "computed_seconds": computed}
        if state.name == "Completed" and (why := self.ws.repair(ref.key, self.started)):
            row["recomputed"] = why          # its cached output was damaged, or an input was recomputed
        self.rows.append(row)
        update_progress_artifact(self.progress, progress=100.0 * len(self.rows) / self.total)
        return ref

    def run(self, name: str, stage_task, *args) -> StageRef:
        started = time.perf_counter()
        return self._advance(name, in_workspace(stage_task, self.ws)(*args, return_state=True), started)

    def run_parallel(self, name: str, stage_task, calls: list[tuple]) -> list[StageRef]:
        started = time.perf_counter()
        bound = in_workspace(stage_task, self.ws)
        futures = [bound.submit(*args) for args in calls]
        results = []
        for args, future in zip(calls, futures):
            future.wait()
            results.append(self._advance(f"{name} {args[3]}", future.state, started))
        return results


def generate_clips(log: StageLog, ws: Workspace, image: StageRef, plan: Plan, config: LiftConfig) -> list[StageRef]:
    """Generate every clip, level by level; a clip's anchor is its parent clip (level 1: the input image)."""
    done: dict[str, StageRef] = {}
    progress = ProgressBar("clips", unit="clip")
    for level in plan.levels_of_clips():
        calls = [(ws, image, done[c.parent] if c.parent else image, c.id, plan, config,
                  pipeline.stage_devices(config, "clip")) for c in level]
        for clip, ref in zip(level, log.run_parallel("clip", generate_clip, calls)):
            done[clip.id] = ref
        progress(len(done), len(plan.clips))
    return [done[c.id] for c in plan.clips]


@flow(name="lift", task_runner=ThreadPoolTaskRunner(max_workers=4), log_prints=True)
def lift(image: str, options: LiftOptions = LiftOptions()) -> dict:
    """Lift one image; return the run report (also written to <run folder>/report.json and report.md). SIGTERM or
    SIGINT stops it at the running stages' next step, and the run ends Cancelled."""
    return run_stoppable(_lift, image, options)


def _lift(image: str, options: LiftOptions) -> dict:
    with cpu_threads(options.threads) as threads:
        return _lift_on_threads(image, options, threads)


def _lift_on_threads(image: str, options: LiftOptions, threads: int) -> dict:
    started = time.perf_counter()
    config = options.resolve()
    _, digest = read_input_image(image, config.input.min_side, config.input.max_side)
    ws = Workspace.open(options.workspace)
    out = run_folder(options, ws, image, digest, config)
    plan = plan_trajectory(config.trajectory)
    log = StageLog(ws, total=len(plan.clips) + 8)

    inp = log.run("input", ingest_image, ws, str(Path(image).resolve()), digest, config)
    clips = generate_clips(log, ws, inp, plan, config)
    mono = log.run("depth", estimate_depth, ws, inp, clips, plan, config, pipeline.stage_devices(config, "depth"))
    matches = log.run("matching", match_views, ws, inp, clips, plan, config,
                      pipeline.stage_devices(config, "matching"))
    registration = log.run("alignment", align, ws, inp, matches, clips, plan, config)
    calibrated = log.run("calibration", calibrate_depth, ws, inp, mono, registration, config)
    gaussians = log.run("training", train, ws, inp, clips, registration, calibrated, plan, config,
                        pipeline.stage_devices(config, "training"))
    video = log.run("video", render_video, ws, inp, gaussians, registration, plan, config)
    files = log.run("export", export, ws, inp, clips, registration, calibrated, gaussians, video, plan, config,
                    str(out))

    training_log = read_gaussians(ws, gaussians)[1]["log"]
    refs = {"input": inp, "clips": clips, "mono": mono, "matches": matches, "registration": registration,
            "calibrated": calibrated, "gaussians": gaussians, "video": video, "export": files}
    report = build_report({"source": Path(image).name, "digest": digest, **inp.facts}, config, plan.summary(),
                          log.rows, refs, training_log, ws.root, time.perf_counter() - started)
    report["out"], report["threads"] = str(out), threads
    write_report(report, out, report_pictures(ws, refs, plan, training_log))
    return report


def run_lift(image: str, options: LiftOptions, workers: int | None = None) -> tuple[dict | None, str | None]:
    """Run the `lift` flow in this process (`workers` parallel tasks, default 4); return (its report, None), or
    (None, the error) when a stage failed or a signal stopped it: the finished stages stay in the workspace for the
    next run."""
    flow_ = lift.with_options(task_runner=ThreadPoolTaskRunner(max_workers=workers)) if workers else lift
    state = flow_(image, options, return_state=True)
    if state.is_completed():
        return state.result(), None
    return None, flow_error(state)
