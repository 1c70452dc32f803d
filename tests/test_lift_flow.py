"""The `lift` flow on the bundled photo with the `tiny` config: outputs, caching by content (task states asserted),
recomputation of lost data, failures that keep earlier stages, SIGTERM during training, two images at once."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import torch
import zarr
from plyfile import PlyData

from flows.lift import LiftOptions, lift
from lift_core import pipeline
from tasks.workspace import Workspace
from tests.processes import wait_for

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parent.parent


def run_lift(image, ws, out, *overrides, config="tiny"):
    state = lift(str(image), LiftOptions(config=config, set=list(overrides), workspace=str(ws),
                                         out=str(out) if out else None), return_state=True)
    return state


def lifts_at_once(lifts: dict[str, tuple]) -> dict:
    """{name: the final state of run_lift(*arguments)} for `lifts` {name: arguments}, each lift in a thread of its
    own, all at once."""
    import threading

    states = {}
    threads = [threading.Thread(target=lambda n, a: states.__setitem__(n, run_lift(*a)), args=item)
               for item in lifts.items()]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return states


def stage_states(report: dict) -> dict[str, str]:
    return {row["stage"]: row["state"] for row in report["stages"]}


@pytest.fixture(scope="module")
def first(tiny_lift):
    return tiny_lift


def test_first_run_executes_every_stage_and_writes_the_outputs(first):
    report, out = first["report"], first["out"]
    states = stage_states(report)
    assert len(states) == 4 + 8 and set(states.values()) == {"Completed"}
    ply = PlyData.read(str(out / "gaussians.ply"))
    assert len(ply["vertex"].properties) == 62 and ply["vertex"].count == report["counts"]["gaussians"] > 0
    assert (out / "gaussians.splat").stat().st_size == 32 * report["counts"]["gaussians"]
    video = cv2.VideoCapture(str(out / "video.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == report["settings"]["output"]["video_frames"] == 8
    transforms = json.loads((out / "transforms.json").read_text())
    assert len(transforms["frames"]) == report["counts"]["views"] == 13
    assert (out / "sparse/0/images.txt").is_file() and len(list((out / "frames").glob("*.png"))) == 13
    model = pycolmap.Reconstruction(str(out / "sparse/0"))           # COLMAP reads the registration's points
    assert model.num_points3D() == PlyData.read(str(out / "points.ply"))["vertex"].count > 0
    assert model.compute_mean_track_length() > 1.5 and transforms["ply_file_path"] == "points.ply"
    assert len(list((out / "depth").glob("*.png"))) == 2
    # the tiny plan's 4 clips are one level: a row of input, depths and curves, a row of clips, a row of 8 renders
    sheet = cv2.imread(str(out / "contact-sheet.png"))
    assert sheet.shape[0] == 6 + 3 * (120 + 18 + 6)
    page = (out / "report.html").read_text()
    assert page.count('src="data:image/png;base64,') == 1 + 2 + 4 + 8      # input, two depths, 4 clips, 8 renders
    md = (out / "report.md").read_text()
    if not torch.cuda.is_available():
        assert (report["training"]["device"], report["training"]["rasterizer"]) == ("cpu", "native")
        assert "Trained on cpu with the native rasterizer." in md
    for backend in ("warp", "prior", "flow"):
        assert f"| {backend} | **yes: not the paper's model** |" in md
    assert json.loads((out / "report.json").read_text())["keys"] == report["keys"]


def test_render_and_export_commands_work_on_a_run_folder(first, tmp_path, capsys):
    from flows.cli import main

    out, gaussians = first["out"], first["report"]["counts"]["gaussians"]
    assert main(["render", str(out), "--frames", "5", "--width", "64", "--out", str(tmp_path / "v.mp4"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["size"] == [64, 48]
    video = cv2.VideoCapture(str(tmp_path / "v.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 5 and int(video.get(cv2.CAP_PROP_FRAME_WIDTH)) == 64
    assert main(["render", str(out), "--frames", "3", "--width", "64", "--out", str(tmp_path / "v.webm")]) == 0
    webm = cv2.VideoCapture(str(tmp_path / "v.webm"))               # VP9, which browsers play
    assert int(webm.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little") == b"VP90"
    assert main(["render", str(out), "--out", str(tmp_path / "v.avi")]) == 2
    assert "--out " + str(tmp_path / "v.avi") + ": a video path ends in .mp4 or .webm" in capsys.readouterr().err
    assert main(["export", str(out), "--format", "splat", "--out", str(tmp_path / "g.splat"), "--json"]) == 0
    assert (tmp_path / "g.splat").stat().st_size == 32 * gaussians
    assert main(["export", str(out / "gaussians.ply"), "--format", "ply", "--out", str(tmp_path / "g.splat")]) == 2
    assert "exists" in capsys.readouterr().err


def test_render_and_export_of_a_damaged_run_folder_name_the_file_and_the_command_that_rewrites_it(first, tmp_path,
                                                                                                  capsys):
    from flows.cli import main

    run = tmp_path / "run"
    shutil.copytree(first["out"], run)
    ply = run / "gaussians.ply"
    ply.write_bytes(ply.read_bytes()[:-100])
    for command in (["render", str(run), "--frames", "2", "--out", str(tmp_path / "v.mp4")],
                    ["export", str(run), "--out", str(tmp_path / "g.splat")]):
        assert main(command) == 2
        err = capsys.readouterr().err
        assert "gaussians.ply: truncated" in err and "`lift3d lift` of coffee.png with config tiny" in err, err


def test_a_changed_byte_in_a_run_folder_is_found_and_the_next_lift_writes_the_folder_anew(first, photo, tmp_path,
                                                                                          capsys):
    """The manifest's SHA-256 of every file: one byte changed in a frame (same name, same size) is named by `lift3d
    workspace verify` and makes the export stale, so the next lift writes the folder again; an --out that holds
    files but is no run folder is refused and keeps them."""
    from flows.cli import main

    ws = tmp_path / "ws"
    shutil.copytree(first["ws"], ws)
    shutil.rmtree(ws / "runs", ignore_errors=True)
    run = Path(run_lift(photo, ws, None).result()["out"])
    frame = run / "frames" / "0003.png"
    raw = bytearray(frame.read_bytes())
    raw[-20] ^= 0xFF
    frame.write_bytes(bytes(raw))
    assert main(["workspace", "verify", str(ws), "--json"]) == 1
    found = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [(d["stage"], d["reason"]) for d in found["damaged"]] == \
        [("run folder", "frames/0003.png: its contents differ from what was written")]
    states = stage_states(run_lift(photo, ws, None).result())
    assert states["export"] == "Completed" and states["training"] == "Cached"
    assert main(["workspace", "verify", str(ws), "--json"]) == 0
    capsys.readouterr()
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    state = run_lift(photo, ws, mine)
    assert state.is_failed() and "holds files but is no run folder" in state.message
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]


def test_rerun_reports_every_stage_cached_and_rewrites_no_stored_array(first, photo):
    # How much faster a cached re-run is, is a timing: measured and written in README, not asserted here.
    def stored():
        return {p: p.stat().st_mtime_ns for p in first["ws"].rglob("*") if p.is_file() and ".zarr" in str(p)}

    before = stored()
    state = run_lift(photo, first["ws"], first["out"])
    assert set(stage_states(state.result()).values()) == {"Cached"}
    assert before and stored() == before
    # the report keeps the computing run's stage times beside the word Cached
    computed = {row["stage"]: row["seconds"] for row in first["report"]["stages"]}
    rows = state.result()["stages"]
    assert all(row["computed_seconds"] == computed[row["stage"]] for row in rows)
    training = next(row for row in rows if row["stage"] == "training")
    md = (first["out"] / "report.md").read_text()
    assert f"| training | Cached | {computed['training']:.2f} | {training['seconds']:.2f} |" in md


def test_changing_a_training_setting_reruns_training_and_what_follows_only(first, photo):
    """Into the workspace's default run folders (no --out): the changed experiment and the unchanged one each get a
    folder of their own (`runs/<stem>-<experiment identity>`), each complete by its own manifest."""
    report = run_lift(photo, first["ws"], None, "training.distortion_iterations=10").result()
    states = stage_states(report)
    before = [s for s in states if s.startswith("clip")] + ["input", "depth", "matching", "alignment", "calibration"]
    assert all(states[s] == "Cached" for s in before), states
    assert [states[s] for s in ("training", "video", "export")] == ["Completed"] * 3
    assert report["counts"]["iterations"] == 30
    plain = run_lift(photo, first["ws"], None).result()
    assert sorted(p.name for p in (first["ws"] / "runs").iterdir()) == sorted(Path(r["out"]).name
                                                                            for r in (report, plain))
    for run in (report, plain):
        manifest = json.loads((Path(run["out"]) / "manifest.json").read_text())
        assert manifest["key"] == run["keys"]["export"]
        assert all((Path(run["out"]) / f).is_file() for f in manifest["files"])


def test_lost_or_incomplete_data_is_recomputed_and_what_follows_only_where_its_contents_changed(first, photo,
                                                                                                  tmp_path):
    """The registration left unfinished and exported files deleted: both are computed again. The registration comes
    back byte for byte (a CPU run), so what was computed from it stays cached (staleness is by content, not by
    time); the registration recomputed to other bytes (as a GPU need not give the same bytes twice) re-runs
    calibration and what follows, and nothing before it."""
    from tasks.stages import REGISTRATION_ARRAYS

    ws = Workspace.open(first["ws"])
    store = ws.store()
    registration = f"images/{first['report']['image']['digest']}/registration/{first['report']['keys']['registration']}"
    c2w_before = store.read_array(f"{registration}/c2w")[0]
    del zarr.open_group(store.root)[registration].attrs["complete"]      # a group left unfinished (older layouts)
    assert not store.is_complete(registration)
    shutil.rmtree(first["out"] / "frames")                              # and exported files deleted by hand
    report = run_lift(photo, first["ws"], first["out"]).result()
    states = stage_states(report)
    reasons = {row["stage"]: row.get("recomputed") for row in report["stages"]}
    assert states["alignment"] == "Completed" and states["export"] == "Completed"
    assert reasons["alignment"] == "its output is missing or incomplete"
    assert np.array_equal(store.read_array(f"{registration}/c2w")[0], c2w_before)
    assert [states[s] for s in ("matching", "calibration", "training", "video")] == ["Cached"] * 4
    assert len(list((first["out"] / "frames").glob("*.png"))) == 13

    shutil.copytree(first["ws"], tmp_path / "ws")              # in a copy: the module's later tests read `first`
    store = Workspace.open(tmp_path / "ws").store()
    arrays = {name: store.read_array(f"{registration}/{name}")[0] for name in REGISTRATION_ARRAYS}
    attrs = {k: v for k, v in store.group_attrs(registration).items() if k not in ("complete", "arrays",
                                                                                  "completed_at")}
    shutil.rmtree(Path(store.root) / registration)                      # the same key, recomputed to other bytes
    for name, values in arrays.items():
        store.write_array(registration, name, values + 1e-9 if name == "c2w" else values)
    store.mark_complete(registration, **attrs)
    report = run_lift(photo, tmp_path / "ws", tmp_path / "run").result()
    states = stage_states(report)
    reasons = {row["stage"]: row.get("recomputed") for row in report["stages"]}
    assert [states[s] for s in ("matching", "alignment")] == ["Cached"] * 2
    assert [states[s] for s in ("calibration", "training", "video", "export")] == ["Completed"] * 4
    assert reasons["calibration"] == f"its input {report['keys']['registration']} was recomputed with other contents"


def test_a_damaged_chunk_is_named_and_its_stage_and_dependants_recomputed(first, photo, tmp_path, capsys):
    """Ten bytes over one frames chunk of one clip and the pointmaps' chunk cut short, in a copy of a workspace: the
    re-run (with a training setting changed) recomputes that clip and the pointmaps; the other clips, and the depth
    of the clip that comes back byte for byte, stay cached; `lift3d workspace verify` names the damage, and --repair removes it."""
    from flows.cli import main

    ws = tmp_path / "ws"
    shutil.copytree(first["ws"], ws)
    digest, keys = first["report"]["image"]["digest"], first["report"]["keys"]
    store_root = ws / "store.zarr" / "images" / digest
    clip = sorted((store_root / "clip").iterdir())[0]
    chunk = sorted(p for p in (clip / "frames" / "c").rglob("*") if p.is_file())[1]
    raw = bytearray(chunk.read_bytes())
    raw[10:20] = np.random.default_rng(0).integers(0, 256, 10, dtype=np.uint8).tobytes()
    chunk.write_bytes(bytes(raw))
    pointmaps = next(p for p in sorted((store_root / "pointmaps" / keys["matches"]).rglob("*"))
                     if p.is_file() and "/c/" in p.as_posix())
    pointmaps.write_bytes(pointmaps.read_bytes()[:-5])

    assert main(["workspace", "verify", str(ws), "--json"]) == 1
    found = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert sorted(d["key"] for d in found["damaged"]) == sorted([clip.name, keys["matches"]])
    assert all(d["image"] == digest for d in found["damaged"]) and found["repaired"] is False

    report = run_lift(photo, ws, tmp_path / "run", "training.vanilla_iterations=7").result()
    rows = {row["stage"]: row for row in report["stages"]}
    clips = {name: row["state"] for name, row in rows.items() if name.startswith("clip ")}
    assert sorted(clips.values()) == ["Cached", "Cached", "Cached", "Completed"], clips
    recomputed = next(row for name, row in rows.items() if name.startswith("clip ") and row["state"] == "Completed")
    assert "damaged" in recomputed["recomputed"] and "frames" in recomputed["recomputed"]
    assert "damaged" in rows["matching"]["recomputed"] and rows["input"]["state"] == "Cached"
    assert rows["depth"]["state"] == "Cached"          # the clip came back byte for byte: its depth stands
    assert "recomputed: its output" in (tmp_path / "run" / "report.md").read_text()
    assert main(["workspace", "verify", str(ws), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["damaged"] == []


def test_an_io_error_under_the_store_fails_the_run_with_its_cause_and_deletes_nothing(first, photo, tmp_path,
                                                                                        monkeypatch):
    """Reads of one clip's group raising OSError(EIO), as a failing disk or NFS server does: the re-run fails naming
    the error, and the clip's group and its cached record are still there; once the reads work, the same run is
    served from the cache (all but the export into the new run folder)."""
    import errno

    import zarr.storage._local as local

    ws = tmp_path / "ws"
    shutil.copytree(first["ws"], ws)
    clip = sorted((ws / "store.zarr" / "images" / first["report"]["image"]["digest"] / "clip").iterdir())[0]
    get = local._get

    def failing(path, *args):
        if clip.name in Path(path).as_posix():
            raise OSError(errno.EIO, "Input/output error", str(path))
        return get(path, *args)

    repairs = sorted((ws / "repairs").glob("*")) if (ws / "repairs").is_dir() else []
    monkeypatch.setattr(local, "_get", failing)
    state = run_lift(photo, ws, tmp_path / "run")
    assert state.is_failed() and "Input/output error" in state.message
    assert (clip / "zarr.json").is_file() and (ws / "results" / clip.name).is_file()
    assert sorted((ws / "repairs").glob("*")) == repairs if repairs else not (ws / "repairs").exists()
    monkeypatch.setattr(local, "_get", get)
    states = stage_states(run_lift(photo, ws, tmp_path / "run").result())
    assert {stage: state for stage, state in states.items() if state != "Cached"} == {"export": "Completed"}


def test_damaged_depth_and_gaussians_recompute_from_calibration_on(first, photo, tmp_path):
    """The calibrated depth's chunk overwritten and the Gaussians' chunk cut short; the same lift again: calibration
    and training (damaged) recompute, everything before stays cached, and so does the video (the Gaussians come back
    byte for byte)."""
    ws = tmp_path / "ws"
    shutil.copytree(first["ws"], ws)
    root = ws / "store.zarr" / "images" / first["report"]["image"]["digest"]
    keys = first["report"]["keys"]

    def chunk(stage, key):
        return next(p for p in sorted((root / stage / key).rglob("*")) if p.is_file() and "/c/" in p.as_posix())

    depth = chunk("depth", keys["calibrated"])
    raw = bytearray(depth.read_bytes())
    raw[5:15] = bytes(10)
    depth.write_bytes(bytes(raw))
    gaussians = chunk("gaussians", keys["gaussians"])
    gaussians.write_bytes(gaussians.read_bytes()[:-9])
    report = run_lift(photo, ws, tmp_path / "run").result()
    rows = {row["stage"]: row for row in report["stages"]}
    assert all(rows[s]["state"] == "Cached" for s in rows if s.startswith("clip ") or s in ("input", "depth",
                                                                                           "matching", "alignment"))
    assert "damaged" in rows["calibration"]["recomputed"] and "damaged" in rows["training"]["recomputed"]
    assert [rows[s]["state"] for s in ("calibration", "training", "export")] == ["Completed"] * 3
    assert rows["video"]["state"] == "Cached"        # training came back byte for byte: its video stands
    assert {k: v for k, v in report["keys"].items() if k != "export"} == \
        {k: v for k, v in keys.items() if k != "export"}            # the same stages, computed again


def test_one_image_lifted_twice_at_once_into_one_workspace_gives_a_lone_runs_arrays(first, photo, tmp_path):
    """Two lifts of the same image and config at once write the same stage keys and the same default run folder:
    each group publishes whole, the second keeps the first's group, both runs end with the Gaussians of the lone run
    (the `first` fixture), and the one run folder holds one export's files, each with its manifest's SHA-256."""
    from lift_core.export import run_folder_damage
    from lift_core.splatting.gaussians import load_ply

    states = lifts_at_once({name: (photo, tmp_path / "ws", None) for name in ("a", "b")})
    assert all(state.is_completed() for state in states.values()), {n: s.message for n, s in states.items()}
    (run,) = list((tmp_path / "ws" / "runs").iterdir())
    for name in ("a", "b"):
        assert Path(states[name].result()["out"]) == run
        assert {k: v for k, v in states[name].result()["keys"].items() if k != "export"} == \
            {k: v for k, v in first["report"]["keys"].items() if k != "export"}       # export keys name the folder
    assert run_folder_damage(run) is None
    assert torch.allclose(load_ply(run / "gaussians.ply").means, load_ply(first["out"] / "gaussians.ply").means,
                          atol=1e-5)
    assert not list((tmp_path / "ws" / "store.zarr").rglob(".*.writing-*"))       # every staging folder published
    assert not [p.name for p in (tmp_path / "ws" / "runs").iterdir() if p.name.startswith(".")]


def test_a_failed_stage_keeps_the_earlier_stages_for_the_next_run(first, photo, monkeypatch):
    out = first["root"] / "run-c"

    def broken(*args, **kwargs):
        raise RuntimeError("simulated training crash")

    monkeypatch.setattr(pipeline, "train_gaussians", broken)
    state = run_lift(photo, first["ws"], out, "training.seed=7")
    assert state.is_failed() and not (out / "report.json").exists()
    monkeypatch.undo()
    states = stage_states(run_lift(photo, first["ws"], out, "training.seed=7").result())
    assert states["calibration"] == "Cached" and states["training"] == "Completed"


def test_sigterm_during_training_stops_the_run_within_seconds_and_the_rerun_resumes(tmp_path, photo, child_env,
                                                                                    capsys):
    """SIGTERM (how a Prefect worker, Docker or Kubernetes stops a run) sent mid-training, stderr to a file: progress
    lines for every stage that ran, the exit within 15 s with 143, nothing marked complete that was not, and a re-run
    that serves every earlier stage from the cache, resumes training from the checkpoint the stop wrote and shows the
    progress of the stages it runs (training, video). A command's own temporary Prefect server, gone after a SIGTERM,
    is tests/test_benchmark.py's (`lift3d evaluate`; tests/test_processes.py: every way of ending). SIGINT (Ctrl-C)
    takes the same handler: its own part (the stop request, the message, exit code 130) is tests/test_progress.py's."""
    ws, out = tmp_path / "ws", tmp_path / "run"
    signum = signal.SIGTERM
    training = ["training.vanilla_iterations=40", "training.distortion_iterations=0", "training.checkpoint_every=1000"]
    errors = tmp_path / "stderr.txt"
    with open(errors, "w") as stderr:
        proc = subprocess.Popen([sys.executable, "-m", "flows.cli", "lift", str(photo), "--config", "tiny",
                                 "--workspace", str(ws), "--out", str(out), "--json",
                                 *[a for o in training for a in ("--set", o)]],
                                cwd=REPO, env=child_env, stdout=subprocess.PIPE, stderr=stderr, text=True,
                                start_new_session=True)
        wait_for(lambda: "training: " in errors.read_text(), 240, proc, "a training progress line")
        sent = time.monotonic()
        os.kill(proc.pid, signum)
        stdout, _ = proc.communicate(timeout=60)
        seconds = time.monotonic() - sent
    lines = errors.read_text().splitlines()
    assert seconds < 15, f"exited {seconds:.1f} s after the signal"
    assert proc.returncode == 128 + signum, lines[-20:]
    assert json.loads(stdout.strip().splitlines()[-1])["status"] == "stopped"
    for stage in ("clips", "depth", "matching", "alignment", "training"):
        assert any(line.startswith(f"{stage}: ") and "/s" in line for line in lines), (stage, lines)
    assert any(f"{signal.Signals(signum).name} received" in line for line in lines)
    assert not (out / "report.json").exists() and list((ws / "checkpoints").glob("*.pt"))

    capsys.readouterr()
    state = run_lift(photo, ws, out, *training)
    assert state.is_completed(), state.message
    rerun_lines = capsys.readouterr().err.splitlines()
    for stage in ("training", "video"):
        assert any(line.startswith(f"{stage}: ") and ", done" in line for line in rerun_lines), (stage, rerun_lines)
    report = state.result()
    states = stage_states(report)
    assert all(states[s] == "Cached" for s in states if s not in ("training", "video", "export")), states
    assert states["training"] == "Completed" and report["training"]["resumed_from"] >= 1
    assert report["counts"]["iterations"] == 40


def test_two_images_lifted_at_once_into_one_workspace_both_complete(tmp_path, photo):
    """Two lifts of two images at once in two threads of this process (two processes writing one workspace at once
    are tests/test_dask.py's two workers, and the work-pool scene runs of tests/test_deployment.py)."""
    second = tmp_path / "mirrored.png"
    cv2.imwrite(str(second), cv2.flip(cv2.imread(str(photo)), 1))
    ws = tmp_path / "ws"
    quick = ("training.vanilla_iterations=10", "training.distortion_iterations=0")
    states = lifts_at_once({name: (image, ws, tmp_path / name, *quick) for image, name in ((photo, "a"),
                                                                                            (second, "b"))})
    assert all(state.is_completed() for state in states.values()), {n: s.message for n, s in states.items()}
    reports = [json.loads((tmp_path / name / "report.json").read_text()) for name in ("a", "b")]
    assert reports[0]["image"]["digest"] != reports[1]["image"]["digest"]
    for name, report in zip(("a", "b"), reports):
        assert set(stage_states(report).values()) == {"Completed"}
        assert PlyData.read(str(tmp_path / name / "gaussians.ply"))["vertex"].count == report["counts"]["gaussians"]
    # Each group holds its own image: the mirrored photo's input view is the first one's, mirrored (up to the
    # one-pixel shift of an odd centre crop).
    store = Workspace.open(ws).store()
    inputs = [store.read_array(f"images/{r['image']['digest']}/input/{r['keys']['input']}/image")[0].astype(int)
              for r in reports]
    assert np.abs(inputs[0][:, ::-1] - inputs[1]).mean() < 0.2 * np.abs(inputs[0] - inputs[1]).mean()


def test_a_lift_on_a_users_camera_path_registered_by_vggt(first, photo, tmp_path, monkeypatch):
    """The tiny preset's camera path with one clip removed (trajectory.file), a video along a path of the user's
    (output.video_path), registered by matching.backend=vggt through the tiny upstream network (tests/upstream.py):
    everything downstream runs unchanged, the matching stage stores chunks and alignment places them."""
    from lift_core.config import TrajectorySettings
    from lift_core.matching import vggt as V
    from lift_core.trajectory import camera_path, plan_trajectory
    from tests.upstream import tiny_vggt

    document = camera_path(plan_trajectory(TrajectorySettings.model_validate("tiny")))
    document["clips"] = [c for c in document["clips"] if c["id"] != "down"]             # 3 clips, 10 views
    (tmp_path / "clips.json").write_text(json.dumps(document))
    (tmp_path / "video.json").write_text(json.dumps({**document, "clips": document["clips"][:2]}))   # 7 poses
    torch.save(tiny_vggt().state_dict(), tmp_path / "model.pt")
    monkeypatch.setattr(V, "build_model", lambda: tiny_vggt(seed=1))
    monkeypatch.setattr(V, "TARGET_WIDTH", 224)          # any multiple of 14 runs; 224 keeps the CPU test short
    report = run_lift(photo, first["ws"], tmp_path / "run", f"trajectory.file={tmp_path / 'clips.json'}",
                      f"output.video_path={tmp_path / 'video.json'}", "matching.backend=vggt",
                      "matching.vggt_chunk=8", "matching.vggt_overlap=3", "matching.min_conf=0",
                      "alignment.min_conf=0", f"matching.checkpoint={tmp_path / 'model.pt'}").result()
    assert (report["plan"]["clips"], report["plan"]["views"]) == (3, 10)
    assert report["counts"]["video_frames"] == 7 and report["counts"]["views"] == 10
    assert report["backends"]["matching"]["backend"] == "vggt"
    assert report["backends"]["matching"]["weight_free"] is False
    store = Workspace.open(first["ws"]).store()
    group = f"images/{report['image']['digest']}/pointmaps/{report['keys']['matches']}"
    assert np.array_equal(store.read_array(f"{group}/chunk")[0], [0] * 8 + [1] * 5)
    assert np.array_equal(store.read_array(f"{group}/frames")[0], list(range(8)) + list(range(5, 10)))
    assert [c["shared"] for c in report["registration"]["chunks"]] == [0, 3]
    assert len(json.loads((tmp_path / "run" / "transforms.json").read_text())["frames"]) == 10
