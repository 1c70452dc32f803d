"""`lift3d lift`, `evaluate`, `compare`, `render`, `export` and `doctor`: the flows, and what a run folder holds."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from flows.cli.common import UsageError, config_of, emit, refuse_unmet, stopped
from lift_core.config import validate_settings


def cmd_lift(args) -> int:
    """Lift one image with the `lift` flow; exit 0 when every stage finished, 1 when a stage failed, 2 on bad input,
    128 + the signal's number when SIGTERM (143) or SIGINT (130) stopped it."""
    from flows.cli.server import temporary_server
    from lift_core.images import read_input_image

    with temporary_server() as server:            # it starts while the input is checked and the flow imported
        config = config_of(args)
        read_input_image(args.image, config.input.min_side, config.input.max_side)   # fail before any stage runs
        refuse_unmet(config)
        from flows.lift import LiftOptions, run_lift

        options = LiftOptions(config=args.config, set=args.set or [], workspace=args.workspace, out=args.out,
                              threads=args.threads)
        server.ready()
        report, error = run_lift(args.image, options, args.workers)
    if report is None and (code := stopped("lift", error, args.json)) is not None:
        return code
    if report is None:
        print(f"lift3d lift: the run failed: {error}", file=sys.stderr)
        print("lift3d lift: finished stages are kept in the workspace; run the same command again to resume",
              file=sys.stderr)
        emit({"status": "failed", "error": error}, args.json)
        return 1
    out = Path(report["out"])
    emit({"status": "ok", "out": str(out), "ply": str(out / "gaussians.ply"), "video": str(out / "video.mp4"),
          "report": str(out / "report.md"), "seconds": report["seconds"], "gaussians": report["counts"]["gaussians"],
          "views": report["counts"]["views"], "stages": {row["stage"]: row["state"] for row in report["stages"]}},
         args.json)
    return 0


def cmd_evaluate(args) -> int:
    """Run the `benchmark` flow; print one JSON line per scene row, then the summary (exit 1 if a scene failed,
    128 + the signal's number when SIGTERM or SIGINT stopped it)."""
    from flows.cli.server import temporary_server
    from lift_core.evaluation.datasets import not_scenes, scene_folders, scene_list
    from lift_core.evaluation.methods import BASELINES

    with temporary_server() as server:            # it starts while the arguments are checked and the flow imported
        config = config_of(args)
        scenes = scene_list(args.scenes, args.dataset)
        scene_folders(args.dataset, args.root, scenes)            # bad kind, root or names: fail before any scene runs
        for name in [] if scenes else not_scenes(args.dataset, args.root):
            print(f"lift3d evaluate: note: {name} in {args.root} holds no {args.dataset} scene; skipped", file=sys.stderr)
        if args.gaussians and not Path(args.gaussians).is_dir():
            raise UsageError(f"--gaussians {args.gaussians}: no such folder; it must hold <scene>.ply (and optionally "
                             "<scene>.json) for each scene")
        if args.method in BASELINES:
            raise UsageError(f"--method {args.method}: the name of a reference method; use --baselines for it, or "
                             "another name")
        if not args.gaussians:
            refuse_unmet(config)                                   # another method's Gaussians need no backend here
        if args.dask and args.scene_deployment:
            raise UsageError("--dask and --scene-deployment: give one (scenes run on a Dask cluster or a work pool)")
        if args.dask:
            try:
                import prefect_dask  # noqa: F401
            except ImportError:
                raise UsageError("--dask needs prefect-dask and distributed: pip install -e \".[dask]\"") from None
        from flows.evaluate import EvaluateOptions, run_benchmark

        options = EvaluateOptions(config=args.config, set=args.set or [], workspace=args.workspace, out=args.out,
                                  gaussians=str(Path(args.gaussians).resolve()) if args.gaussians else None,
                                  method=args.method, threads=args.threads)
        server.ready()
        result, error = run_benchmark(args.dataset, str(Path(args.root).resolve()), scenes, options, args.workers,
                                      args.dask, args.scene_deployment, args.baselines)
    if result is None and (code := stopped("evaluate", error, args.json)) is not None:
        return code
    if result is None:
        print(f"lift3d evaluate: the benchmark failed: {error}", file=sys.stderr)
        emit({"status": "failed", "error": error}, args.json)
        return 1
    summary = result["summary"]
    if args.json:
        for row in result["rows"]:
            print(json.dumps(row, separators=(",", ":"), default=float))
        print(json.dumps(summary, separators=(",", ":")))
    else:
        print((Path(summary["parquet"]).parent / "summary.md").read_text())
    return 1 if summary["failed"] else 0


def cmd_compare(args) -> int:
    """Merge results folders into one side-by-side table by scene and method (lift_core.evaluation.results)."""
    from lift_core.evaluation.results import write_compare

    summary = write_compare(args.results, args.out)
    if args.json:
        emit({k: v for k, v in summary.items() if k != "table"}, True)
    else:
        print((Path(args.out) / "comparison.md").read_text())
    return 0


def cmd_workspace_verify(args) -> int:
    """List the workspace's damaged groups and run folders (exit 1 when there are any and --repair was not
    given)."""
    from tasks.workspace import Workspace, verify

    if not (Path(args.workspace) / "store.zarr").is_dir():
        raise UsageError(f"{args.workspace}: not a workspace (no store.zarr); pass the folder given to --workspace")
    result = verify(Workspace.open(args.workspace), args.repair)
    if args.json:
        emit(result, True)
    else:
        print(f"{result['groups']} groups and {result['runs']} run folders checked, {len(result['damaged'])} damaged"
              + (" and removed: the next run recomputes them" if result["repaired"] else "")
              + (f"; {len(result['swept'])} leftover staging folders removed" if result["swept"] else ""))
        for d in result["damaged"]:
            print(f"  {d['group']}: {d['reason']}")
    return 1 if result["damaged"] and not args.repair else 0


def _damaged_run(run: str | Path, exc: Exception) -> UsageError:
    """The error for a run folder file that does not read: the file's problem and the command that writes it again."""
    try:
        report = json.loads((Path(run) / "report.json").read_text())
        how = f"the `lift3d lift` of {report['image']['source']} with config {report['config']} and --out {run}"
    except (OSError, ValueError, KeyError):
        how = f"the `lift3d lift` that wrote {run}, with --out {run}"
    return UsageError(f"{exc}. Run {how} again: it writes the run folder anew (its stages come from the workspace's "
                      "cache)")


def _run_config(run: str):
    """The settings a run folder was lifted with (its report.json)."""
    from lift_core.config import LiftConfig

    path = Path(run) / "report.json"
    if not path.is_file():
        raise UsageError(f"{run}: not a lift run folder (no report.json); pass the --out folder of `lift3d lift`")
    return validate_settings(LiftConfig, json.loads(path.read_text())["settings"], str(path))


def cmd_render(args) -> int:
    """Render a run folder's Gaussians along its video loop (another frame count or width if asked) into an mp4 or
    a WebM."""
    from lift_core.export import VIDEO_CODECS, render_run
    from tasks.progress import ProgressBar

    config = _run_config(args.run)
    frames = args.frames or config.output.video_frames
    out = Path(args.out) if args.out else Path(args.run) / f"video-{frames}.mp4"
    if out.suffix.lower() not in VIDEO_CODECS:
        raise UsageError(f"--out {out}: a video path ends in {' or '.join(VIDEO_CODECS)}")
    try:
        result = render_run(args.run, config, frames, args.width, args.sweep or config.output.video_sweep,
                            args.fps or config.output.video_fps, out, ProgressBar("render"))
    except (ValueError, KeyError, OSError) as exc:
        raise _damaged_run(args.run, exc) from None
    emit(result, args.json)
    return 0


def cmd_view(args) -> int:
    """Serve a run folder in the browser (lift_core.viewer) until Ctrl-C or SIGTERM; print the address first."""
    import signal
    import threading

    from lift_core.trajectory import plan_trajectory
    from lift_core.viewer import Viewer, read_run_scene

    config = _run_config(args.run)
    try:
        scene = read_run_scene(args.run, plan_trajectory(config.trajectory), config.output.video_frames,
                               config.output.video_sweep)
    except FileNotFoundError as exc:
        raise UsageError(str(exc)) from None
    except (ValueError, KeyError, OSError) as exc:
        raise _damaged_run(args.run, exc) from None
    try:
        viewer = Viewer(scene, args.host, args.port)
    except RuntimeError as exc:
        raise UsageError(str(exc)) from None
    stopped = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stopped.set())
    print(f"lift3d view: {args.run} at {viewer.address} (Ctrl-C stops)", flush=True)
    stopped.wait()
    viewer.stop()
    return 0


def cmd_app(args) -> int:
    """Serve the web page (flows.app) until Ctrl-C or SIGTERM; print the address first."""
    import importlib.util
    import socket

    from tasks.workspace import default_workspace

    if importlib.util.find_spec("gradio") is None:
        raise UsageError("the app needs Gradio: pip install -e \".[app]\"")
    auth = app_auth(args.host, args.auth)
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)      # as uvicorn binds (closed connections: no)
        try:
            probe.bind((args.host, args.port))
        except OSError as exc:
            raise UsageError(f"--host {args.host} --port {args.port}: cannot listen there ({exc.strerror}); choose "
                             "another port") from None
    from flows.app import serve

    serve(args.host, args.port, Path(args.workspace).expanduser() if args.workspace else default_workspace(), auth)
    return 0


def app_auth(host: str, auth: str | None) -> tuple[str, str] | None:
    """(user, password) of `--auth` (USER:PASSWORD, or @FILE holding it); required when `host` is not a loopback
    address: the page runs lifts and serves their files to whoever reaches it."""
    import ipaddress

    if auth:
        if auth.startswith("@"):
            try:
                auth = Path(auth[1:]).expanduser().read_text().strip()
            except OSError as exc:
                raise UsageError(f"--auth {auth}: cannot read the file ({exc.strerror})") from None
        user, sep, password = auth.partition(":")
        if not (sep and user and password):
            raise UsageError("--auth: expected USER:PASSWORD (or @FILE holding it)")
        return user, password
    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = False
    if not loopback:
        raise UsageError(f"--host {host} serves the page beyond this machine, and anyone reaching it could run lifts "
                         "and read their files: give --auth USER:PASSWORD (or --auth @FILE), or keep the default "
                         "127.0.0.1")
    return None


def cmd_export(args) -> int:
    """Convert a run's (or any) 3DGS PLY to another format."""
    from lift_core.splatting.gaussians import load_ply, save_ply, save_splat

    source = Path(args.source)
    ply = source / "gaussians.ply" if source.is_dir() else source
    if not ply.is_file():
        raise UsageError(f"{args.source}: no gaussians.ply there; pass a lift run folder or a 3DGS PLY file")
    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise UsageError(f"{out}: exists; choose another path or pass --overwrite")
    try:
        g = load_ply(ply)
    except (ValueError, OSError) as exc:
        if source.is_dir():
            raise _damaged_run(source, exc) from None
        raise UsageError(str(exc)) from None
    {"splat": save_splat, "ply": save_ply}[args.format](g, out)
    emit({"out": str(out), "format": args.format, "gaussians": len(g)}, args.json)
    return 0


def cmd_doctor(args) -> int:
    """Say which backends can run here and why not, from the config's settings (no model is loaded)."""
    from lift_core.pipeline import backend_report, configured_backends

    config = config_of(args)
    rows, configured = backend_report(config), configured_backends(config)
    if args.json:
        emit({"config": config.name, "configured": configured, "backends": rows}, True)
    else:
        print(f"config {config.name}: " + ", ".join(f"{stage} {row}" for stage, row in configured.items()))
        for name, row in rows.items():
            licence = f" [licence: {row['licence']}]" if "licence" in row and row["ok"] else ""
            print(f"{'ok ' if row['ok'] else 'no '} {name:24s} {row['why']}{licence}")
    return 0


def _threads(value: str) -> int:
    if not value.isdigit() or int(value) < 1:
        raise argparse.ArgumentTypeError(f"{value!r}: a whole number of threads, 1 or more")
    return int(value)


def add_parsers(sub) -> None:
    p = sub.add_parser("lift", help="lift one image to 3D Gaussians (the lift flow)")
    p.add_argument("image", help="the photo (8-bit RGB PNG or JPEG)")
    p.add_argument("--config", default="cpu-small", help="config preset or YAML file (default: cpu-small)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a setting, e.g. "
                   "training.vanilla_iterations=200 (repeatable)")
    p.add_argument("--out", help="run folder (default: <workspace>/runs/<image stem>-<identity>, one per photo, "
                   "effective config and code)")
    p.add_argument("--workspace", help="workspace folder (default: $LIFT3D_WORKSPACE or ~/.cache/lift3d)")
    p.add_argument("--workers", type=int, help="parallel tasks (default 4)")
    p.add_argument("--threads", type=_threads, help="CPU threads of torch and numba (default: the cores this process "
                   "may use)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_lift)

    p = sub.add_parser("evaluate", help="the single-view benchmark on a dataset (the benchmark flow)")
    p.add_argument("--dataset", required=True, help="dataset kind: llff, dl3dv, tnt, colmap, synthetic")
    p.add_argument("--root", required=True, help="the dataset folder (its sub-folders are scenes), or one scene")
    p.add_argument("--scenes", help="a,b,c; a scene-list YAML; or a list in configs/scenes/ (llff, dl3dv, tnt)")
    p.add_argument("--config", default="cpu-small", help="config preset or YAML file (default: cpu-small)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a setting, e.g. "
                   "evaluation.refine_iterations=200 (repeatable)")
    p.add_argument("--workers", type=int, help="scenes evaluated at once (default 1; with --scene-deployment, "
                   "child runs in flight, default all)")
    p.add_argument("--threads", type=_threads, help="CPU threads of torch and numba per scene (default: the cores "
                   "this process may use divided by --workers; on Dask workers, by the worker's threads; in "
                   "deployment runs, each run's machine's cores)")
    p.add_argument("--dask", metavar="ADDRESS", help="run the scenes on the Dask cluster whose scheduler is at "
                   "ADDRESS, e.g. tcp://10.0.0.5:8786 (needs the dask extra)")
    p.add_argument("--scene-deployment", metavar="NAME", help="run each scene as a run of this deployment on its "
                   "work pool, e.g. evaluate-scene/evaluate-scene (needs a Prefect server)")
    p.add_argument("--workspace", help="workspace folder (default: $LIFT3D_WORKSPACE or ~/.cache/lift3d)")
    p.add_argument("--out", required=True, help="results folder: results.parquet, summary.md, summary.html, "
                   "scenes/<scene>/<method>-<experiment>/, inputs/<experiment>/, gaussians/<experiment>/ (the lifts' "
                   "Gaussians in the --gaussians layout)")
    p.add_argument("--gaussians", metavar="DIR", help="score another method's Gaussians instead of lifting: "
                   "DIR/<scene>.ply (a 3DGS PLY) and DIR/<scene>.json (its input camera; docs/evaluation.md)")
    p.add_argument("--method", help="the method's name in the results (default: lift3d, or the --gaussians folder's "
                   "name)")
    p.add_argument("--baselines", action="store_true", help="also score the reference methods input-copy and plane "
                   "on every scene (the summary shows each method's gain over plane)")
    p.add_argument("--json", action="store_true", help="one JSON line per scene row, then the summary")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("compare", help="one side-by-side table of several results folders, by scene and method")
    p.add_argument("results", nargs="+", help="results folders written by `lift3d evaluate --out`")
    p.add_argument("--out", required=True, help="folder for comparison.md, comparison.html, comparison.parquet")
    p.add_argument("--json", action="store_true", help="the summary as one JSON line")
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("workspace", help="look after a workspace").add_subparsers(dest="workspace_command",
                                                                               required=True)
    v = p.add_parser("verify", help="read every finished stage's arrays back and list the damaged ones")
    v.add_argument("workspace", help="a workspace folder (what --workspace names)")
    v.add_argument("--repair", action="store_true", help="remove the damaged groups and their cache records: the "
                   "next run recomputes them (and what depends on them)")
    v.add_argument("--json", action="store_true")
    v.set_defaults(func=cmd_workspace_verify)

    p = sub.add_parser("render", help="render a lift run's Gaussians along its video loop into an mp4")
    p.add_argument("run", help="a lift run folder")
    p.add_argument("--frames", type=int, help="frames in the loop (default: the run's output.video_frames)")
    p.add_argument("--width", type=int, help="video width (height follows the aspect)")
    p.add_argument("--sweep", type=float, help="how far towards the clips' ends the loop reaches (0-1]")
    p.add_argument("--fps", type=int)
    p.add_argument("--out", help="video path, .mp4 or .webm (VP9, which browsers play; default: "
                   "<run>/video-<frames>.mp4)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("view", help="look at a lift run in the browser: splats, cameras, point cloud, path (viser)")
    p.add_argument("run", help="a lift run folder")
    p.add_argument("--port", type=int, default=8080, help="port to serve on (default 8080)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; 0.0.0.0 for "
                   "other machines)")
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("app", help="a web page: drop a photo, watch the lift, turn the Gaussians (Gradio; the app "
                       "extra)")
    p.add_argument("--port", type=int, default=7860, help="port to serve on (default 7860)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1; 0.0.0.0 for "
                   "other machines)")
    p.add_argument("--workspace", help="workspace folder of the lifts (default: $LIFT3D_WORKSPACE or ~/.cache/lift3d)")
    p.add_argument("--auth", help="USER:PASSWORD the page asks for, or @FILE holding it (needed with a --host "
                   "other than a loopback address)")
    p.set_defaults(func=cmd_app)

    p = sub.add_parser("export", help="write a run's (or any 3DGS PLY's) Gaussians as .splat or PLY")
    p.add_argument("source", help="a lift run folder or a 3DGS PLY file")
    p.add_argument("--format", choices=["splat", "ply"], default="splat")
    p.add_argument("--out", required=True, help="output file")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("doctor", help="which backends, checkpoints, CUDA and gsplat are usable here, and why not")
    p.add_argument("--config", help="config YAML or preset whose checkpoints are checked")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a setting (repeatable)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_doctor)
