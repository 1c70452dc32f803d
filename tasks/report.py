"""The run report of a lift: report.json and report.md in the run folder, and the same as Prefect artifacts (a table
of stages and the markdown report). Every backend is named, and weight-free stand-ins are marked as such."""

from __future__ import annotations

import json
from pathlib import Path

from prefect.artifacts import create_markdown_artifact, create_table_artifact

from lift_core.config import LiftConfig

PAPER_BACKENDS = {"generation": "motionctrl", "matching": "mast3r", "depth": "Depth Anything V2 (onnx/transformers)"}


def build_report(image: dict, config: LiftConfig, plan: dict, stages: list[dict], refs: dict, training_log: dict,
                 workspace: str, seconds: float) -> dict:
    """Return the report as a JSON-ready dict (`refs`: stage name -> StageRef of this run, "clips" -> a list)."""
    clip = next(iter(refs["clips"]), None)
    backends = {
        "generation": {"backend": clip.facts["backend"] if clip else config.generation.backend,
                       "weight_free": bool(clip.facts["weight_free"]) if clip else None},
        "depth": {"backend": refs["mono"].facts["backend"], "weight_free": bool(refs["mono"].facts["weight_free"])},
        "matching": {"backend": refs["matches"].facts["backend"],
                     "weight_free": bool(refs["matches"].facts["weight_free"])},
        "calibration": {"backend": config.depth.calibration, "weight_free": True},
        "rasterizer": {"backend": training_log.get("rasterizer", "torch"), "weight_free": True},
    }
    for name, paper in PAPER_BACKENDS.items():
        row = backends[name]
        row["stand_in"] = bool(row["weight_free"]) and row["backend"] != "frames"
        row["paper"] = paper
    train = refs["gaussians"].facts
    return {
        "image": image,
        "config": config.name,
        "settings": config.model_dump(mode="json"),
        "backends": backends,
        "stages": stages,
        "seconds": round(seconds, 2),
        "plan": plan,
        "counts": {"views": plan["views"], "clips": len(refs["clips"]), "pairs": refs["matches"].facts["pairs"],
                   "points": refs["registration"].facts["points"], "gaussians": train["gaussians"],
                   "iterations": train["iterations"], "train_views": train["train_views"],
                   "held_out_views": train["held_out_views"], "video_frames": refs["video"].facts["frames"]},
        "registration": refs["registration"].facts,
        "calibration": refs["calibrated"].facts,
        "training": training_log,
        "keys": {name: ref.key for name, ref in refs.items() if name != "clips"},
        "workspace": workspace,
    }


def to_markdown(report: dict) -> str:
    """Return the report as markdown: backends (stand-ins marked), stages with states and times, counts, curves."""
    lines = [f"# Lift of {report['image']['source']}", "",
             f"Config `{report['config']}`, {report['seconds']:.1f} s in all. Image digest `{report['image']['digest'][:16]}`.",
             "", "## Backends", "", "| stage | backend | weight-free stand-in | the paper's |", "|---|---|---|---|"]
    for name, row in report["backends"].items():
        stand_in = "**yes: not the paper's model**" if row.get("stand_in") else "no"
        lines.append(f"| {name} | {row['backend']} | {stand_in} | {row.get('paper', '')} |")
    lines += ["", "## Stages", "", "| stage | state | seconds |", "|---|---|---|"]
    lines += [f"| {s['stage']} | {s['state']} | {s['seconds']:.2f} |" for s in report["stages"]]
    cal = report["calibration"]
    lines += ["", "## Depth calibration", "", f"{cal['views'] - cal['coarse_fallbacks']} of {cal['views']} views "
              f"calibrated in {cal['space']} space (median scale {cal['median_scale']}); {cal['coarse_fallbacks']} "
              "fell back to their coarse depth (their monocular map ran opposite to it)."]
    lines += ["", "## Counts", ""] + [f"- {k}: {v}" for k, v in report["counts"].items() if v is not None]
    log = report["training"]
    if "device" in log:
        lines += ["", f"Trained on {log['device']} with the {log['rasterizer']} rasterizer."]
    if log.get("loss"):
        lines += ["", "## Training curve", "", "| step | loss | l1 |", "|---|---|---|"]
        lines += [f"| {e['step']} | {e['loss']:.4f} | {e.get('l1', float('nan')):.4f} |" for e in log["loss"]]
    if any("psnr" in e for e in log.get("eval", [])):
        lines += ["", "Held-out generated views:", "", "| step | seconds | PSNR | SSIM |", "|---|---|---|---|"]
        lines += [f"| {e['step']} | {e['seconds']} | {e['psnr']:.2f} | {e['ssim']:.3f} |"
                  for e in log["eval"] if "psnr" in e]
    return "\n".join(lines) + "\n"


def write_report(report: dict, out: Path) -> None:
    """Write report.json and report.md into the run folder and publish them as Prefect artifacts."""
    (out / "report.json").write_text(json.dumps(report, indent=1, default=float))
    markdown = to_markdown(report)
    (out / "report.md").write_text(markdown)
    create_table_artifact(key="lift-stages", table=report["stages"], description="stages of the lift: state, seconds")
    create_markdown_artifact(key="lift-report", markdown=markdown, description=f"lift of {report['image']['source']}")
