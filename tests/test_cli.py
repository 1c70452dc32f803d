"""The `lift3d plan` (summaries and camera-path files) and `lift3d synth` commands: JSON on the last stdout line, files a COLMAP reader accepts."""

import json
import sys

import numpy as np
import pytest

from flows.cli import main
from lift_core.evaluation.colmap import read_colmap_text


def last_json(capsys):
    out = capsys.readouterr().out.strip().splitlines()
    return json.loads(out[-1])


def test_plan_official_json(capsys):
    assert main(["plan", "--preset", "official", "--json"]) == 0
    s = last_json(capsys)
    assert (s["clips"], s["views"], s["levels"], s["chain_pairs"]) == (16, 241, 2, 240)
    assert s["directions"] == ["left", "right", "up", "down"]


def test_plan_from_config_file(capsys):
    assert main(["plan", "--config", "cpu-small", "--json"]) == 0
    assert last_json(capsys)["views"] == 16 * 5 + 1


def test_plan_poses_round_trip_through_a_file_and_a_hand_edit(capsys, tmp_path):
    assert main(["plan", "--preset", "official", "--json", "--poses"]) == 0
    document = last_json(capsys)
    (tmp_path / "p.json").write_text(json.dumps(document))
    assert main(["plan", "--file", str(tmp_path / "p.json"), "--json"]) == 0
    s = last_json(capsys)
    assert (s["clips"], s["views"], s["chain_pairs"]) == (16, 241, 240) and s["source"] == str(tmp_path / "p.json")
    document["clips"] = [c for c in document["clips"] if c["id"] != "down/right"]
    (tmp_path / "edited.json").write_text(json.dumps(document))
    assert main(["plan", "--file", str(tmp_path / "edited.json"), "--json"]) == 0
    assert last_json(capsys)["clips"] == 15
    document["clips"][0]["poses"][2][1][1] = 2.0
    (tmp_path / "bad.json").write_text(json.dumps(document))
    assert main(["plan", "--file", str(tmp_path / "bad.json"), "--json"]) == 2
    assert "clip 'left', frame 2: not a rigid" in capsys.readouterr().err


def test_plan_bad_preset_is_an_error_with_choices(capsys):
    assert main(["plan", "--preset", "nope", "--json"]) == 2
    assert "allowed: official, small, tiny, viewcrafter" in capsys.readouterr().err


def test_bench_splat_names_the_bad_coherence_and_its_choices(capsys):
    assert main(["bench", "splat", "--synthetic", "0", "--coherence", "content", "--json"]) == 2
    err = capsys.readouterr().err
    assert "--coherence" in err and "'per-frame', 'stamp' or 'scene'" in err


def test_bench_splat_checks_the_device_and_the_iteration_split_before_training(capsys):
    import torch

    if not torch.cuda.is_available():
        assert main(["bench", "splat", "--synthetic", "0", "--device", "cuda", "--json"]) == 2
        assert "--device cuda: training.device is 'cuda' but torch sees no CUDA GPU" in capsys.readouterr().err
    assert main(["bench", "splat", "--synthetic", "0", "--plan", "tiny", "--size", "16", "--iterations", "10",
                 "--vanilla-iterations", "11", "--json"]) == 2
    assert "vanilla iterations 11 must be in 1..10" in capsys.readouterr().err


def test_synth_writes_images_depth_and_cameras(tmp_path, capsys):
    out = tmp_path / "scene"
    assert main(["synth", "--scene", "2", "--out", str(out), "--size", "64", "--json"]) == 0
    assert last_json(capsys)["views"] == 13
    model = read_colmap_text(out / "sparse" / "0")
    assert len(model.images) == 13 and np.allclose(model.images[0].c2w, np.eye(4))
    depth = np.load(out / "depth" / "0000.npy")
    assert depth.shape == (64, 64) and depth.min() > 0
    assert len(list((out / "images").glob("*.png"))) == 13
    wide = tmp_path / "wide"                        # WxH: the paper's 16:9 frames
    assert main(["synth", "--scene", "2", "--out", str(wide), "--size", "48x32"]) == 0
    assert np.load(wide / "depth" / "0000.npy").shape == (32, 48)
    assert {c.width for c in read_colmap_text(wide / "sparse" / "0").cameras.values()} == {48}
    # A second run into the same folder must not overwrite what is there.
    assert main(["synth", "--scene", "3", "--out", str(out), "--size", "64"]) == 2
    assert "already holds images" in capsys.readouterr().err


def test_doctor_reports_backends_and_missing_checkpoints(tmp_path, capsys):
    config = tmp_path / "c.yaml"
    config.write_text(f"depth: {{backend: onnx, checkpoint: {tmp_path / 'absent.onnx'}}}\n")
    assert main(["doctor", "--config", str(config), "--json"]) == 0
    rows = last_json(capsys)["backends"]
    assert rows["matching:flow"]["ok"] and rows["rasterizer:torch"]["ok"]
    assert rows["checkpoint:depth"] == {"ok": False, "why": f"depth.checkpoint = {tmp_path / 'absent.onnx'}: does not "
                                                            "exist; point it at a Depth Anything V2 .onnx file"}
    import torch

    if not torch.cuda.is_available():
        assert rows["rasterizer:gsplat"]["ok"] is False and "needs CUDA" in rows["rasterizer:gsplat"]["why"]
        assert rows["training:device"] == {"ok": True, "why": "training.device auto: cpu (native)"}
        assert rows["rasterizer:native"]["ok"] is True
        config.write_text("training: {device: cuda}\n")
        assert main(["doctor", "--config", str(config), "--json"]) == 0
        row = last_json(capsys)["backends"]["training:device"]
        assert row["ok"] is False and "set training.device to cpu or auto" in row["why"]


def test_doctor_names_the_configured_backends_and_the_licences_of_the_optional_ones(tmp_path, capsys):
    assert main(["doctor", "--config", "paper-viewcrafter", "--json"]) == 0
    report = last_json(capsys)
    assert report["config"] == "paper-viewcrafter"
    assert report["configured"] == {"generation": "generation:viewcrafter", "depth": "depth:transformers",
                                    "matching": "matching:mast3r"}
    rows = report["backends"]
    assert "CC BY-NC-SA 4.0" in rows["matching:mast3r"]["licence"] and "CC BY-NC-SA 4.0" in rows["matching:dust3r"][
        "licence"]
    assert rows["generation:viewcrafter"]["licence"].startswith("ViewCrafter: Apache-2.0")
    assert "CC BY-NC 4.0" in rows["depth:transformers"]["licence"]      # the paper preset's vitl weights
    assert "VGGT-1B weights non-commercial" in rows["matching:vggt"]["licence"]
    assert "licence" not in rows["matching:flow"]
    missing = tmp_path / "absent"
    assert main(["doctor", "--config", "paper-viewcrafter", "--json", "--set",
                 f"generation.viewcrafter.code_dir={missing}"]) == 0
    assert last_json(capsys)["backends"]["viewcrafter:code"] == {
        "ok": False, "why": f"generation.viewcrafter.code_dir = {missing}: does not exist; point it at a clone of "
                            "github.com/Drexubery/ViewCrafter"}
    dust3r = ["--set", f"generation.viewcrafter.dust3r_checkpoint={missing}"]      # ViewCrafter's cloud: DUSt3R
    assert main(["doctor", "--config", "paper-viewcrafter", "--json", *dust3r]) == 0
    assert "does not exist" in last_json(capsys)["backends"]["checkpoint:viewcrafter_dust3r"]["why"]
    assert main(["doctor", "--config", "paper-viewcrafter", "--json", *dust3r, "--set",
                 "generation.viewcrafter.points=depth"]) == 0
    assert "checkpoint:viewcrafter_dust3r" not in last_json(capsys)["backends"]


def test_scene_lists_resolve_names_files_and_presets(tmp_path):
    from lift_core.evaluation.datasets import DatasetError, scene_list

    assert scene_list(None, "llff") is None
    assert scene_list("fern, room", "llff") == ["fern", "room"]
    assert scene_list("llff", "llff") == ["fern", "flower", "fortress", "horns", "leaves", "orchids", "room", "trex"]
    assert scene_list("dl3dv", "dl3dv") is None                    # an empty list: every scene in the root
    custom = tmp_path / "mine.yaml"
    custom.write_text("dataset: colmap\nscenes: [a, b]\n")
    assert scene_list(str(custom), "colmap") == ["a", "b"]
    with pytest.raises(DatasetError, match="lists colmap scenes, not tnt"):
        scene_list(str(custom), "tnt")
    with pytest.raises(DatasetError, match="no such scene-list file"):
        scene_list(str(tmp_path / "none.yaml"), "colmap")


def test_bench_splat_refines_poses_only_on_the_synthetic_benchmark(capsys, tmp_path):
    assert main(["bench", "splat", "--colmap", str(tmp_path), "--refine-poses", "50", "--json"]) == 2
    assert "--refine-poses needs --synthetic SEED" in capsys.readouterr().err
    assert main(["bench", "splat", "--synthetic", "0", "--refine-poses", "-1", "--json"]) == 2
    assert "--refine-poses" in capsys.readouterr().err


def test_evaluate_refuses_bad_arguments_before_starting(tmp_path, capsys, monkeypatch):
    from lift_core.config import RenderSettings, SceneSettings, TrajectorySettings
    from lift_core.evaluation.datasets import write_scene_folder

    root = tmp_path / "data"
    write_scene_folder(root / "scene0", SceneSettings(seed=0), TrajectorySettings.model_validate("tiny"),
                       RenderSettings(width=16, height=16, supersample=1))
    cases = [(["--dataset", "nerf", "--root", str(root)], "unknown dataset kind 'nerf'"),
             (["--dataset", "synthetic", "--root", str(tmp_path / "none")], "no such folder"),
             (["--dataset", "synthetic", "--root", str(root), "--scenes", "../etc"], "plain folder name"),
             (["--dataset", "llff", "--root", str(root), "--scenes", "dl3dv"], "lists dl3dv scenes, not llff"),
             (["--dataset", "synthetic", "--root", str(root), "--dask", "tcp://127.0.0.1:1", "--scene-deployment",
               "evaluate-scene/evaluate-scene"], "give one"),
             (["--dataset", "synthetic", "--root", str(root), "--dask", "tcp://127.0.0.1:1"],
              "--dask needs prefect-dask")]
    monkeypatch.setitem(sys.modules, "prefect_dask", None)      # as where the dask extra is not installed
    for args, message in cases:
        assert main(["evaluate", *args, "--out", str(tmp_path / "o")]) == 2, args
        assert message in capsys.readouterr().err, args
    assert not (tmp_path / "o").exists()


def test_the_app_beyond_this_machine_needs_auth(tmp_path, monkeypatch, capsys):
    """`lift3d app --host 0.0.0.0` runs lifts for, and serves files to, whoever reaches the page: refused without
    --auth; with it (USER:PASSWORD or @FILE) the page is served asking for them; a loopback host needs none."""
    import socket

    import flows.app

    served = []
    monkeypatch.setattr(flows.app, "serve", lambda host, port, workspace, auth, queue: served.append((host, auth,
                                                                                                     queue)))
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = str(probe.getsockname()[1])
    assert main(["app", "--host", "0.0.0.0", "--port", port, "--workspace", str(tmp_path)]) == 2
    assert "--host 0.0.0.0 serves the page beyond this machine" in capsys.readouterr().err and served == []
    assert main(["app", "--host", "0.0.0.0", "--port", port, "--auth", "nopassword"]) == 2
    assert "expected USER:PASSWORD" in capsys.readouterr().err
    (tmp_path / "auth").write_text("ana:s3cret\n")
    assert main(["app", "--host", "0.0.0.0", "--port", port, "--auth", f"@{tmp_path / 'auth'}"]) == 0
    assert main(["app", "--host", "127.0.0.1", "--port", port, "--queue", "3"]) == 0
    assert served == [("0.0.0.0", ("ana", "s3cret"), 8), ("127.0.0.1", None, 3)]      # the queue's bound: 8 unless set
    with pytest.raises(SystemExit):
        main(["app", "--port", port, "--queue", "0"])
    assert "argument --queue: '0': a whole number of requests, 1 or more" in capsys.readouterr().err
