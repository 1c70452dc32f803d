"""The workspace a lift writes into, the small references tasks hand each other, and the cache policy that keys every
stage by the content of its inputs.

    <workspace>/store.zarr     the Zarr store (lift_core.store): images/<digest>/<stage>/<key>/<arrays>
    <workspace>/results/       Prefect result storage: one JSON record per stage key (the cache survives a fresh
                               Prefect database and can live on shared storage)
    <workspace>/checkpoints/   training checkpoints, by stage key (a killed training resumes from them)
    <workspace>/timings/       how long each stage key took to compute (the reports of cached re-runs show it)

A stage's key is a digest of its stage name, its algorithm version, the keys of the references it reads and the digests
of the settings sections it depends on, so equal inputs give equal keys on any machine, a changed setting changes the
key of that stage and of everything after it, and nothing before it.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from prefect.cache_policies import CachePolicy
from pydantic import BaseModel, ConfigDict

from lift_core.store import Store


def default_workspace() -> Path:
    """$LIFT3D_WORKSPACE, else ~/.cache/lift3d."""
    return Path(os.environ.get("LIFT3D_WORKSPACE", Path.home() / ".cache" / "lift3d")).expanduser()


class Workspace(BaseModel):
    """A workspace folder (see the module docstring); pass it to every task."""

    model_config = ConfigDict(frozen=True)
    root: str

    @classmethod
    def open(cls, root: str | Path | None = None) -> "Workspace":
        path = Path(root).expanduser().resolve() if root else default_workspace().resolve()
        for sub in ("results", "checkpoints"):
            (path / sub).mkdir(parents=True, exist_ok=True)
        return cls(root=str(path))

    @property
    def results(self) -> Path:
        return Path(self.root) / "results"

    @property
    def checkpoints(self) -> Path:
        return Path(self.root) / "checkpoints"

    def store(self) -> Store:
        return Store(Path(self.root) / "store.zarr")

    @staticmethod
    def group(image: str, stage: str, key: str) -> str:
        return f"{Store.image_group(image)}/{stage}/{key}"

    def record_seconds(self, key: str, seconds: float) -> None:
        """Keep how long the stage of `key` took to compute (`timings/<key>.json`, written whole), for the reports
        of the runs the cache serves it to."""
        path = Path(self.root) / "timings" / f"{key}.json"
        path.parent.mkdir(exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"seconds": round(seconds, 3)}))
        tmp.replace(path)

    def recorded_seconds(self, key: str) -> float | None:
        """How long the stage of `key` took when it was computed, or None when no run recorded it."""
        try:
            return float(json.loads((Path(self.root) / "timings" / f"{key}.json").read_text())["seconds"])
        except (OSError, ValueError, KeyError):
            return None

    def forget(self, key: str) -> None:
        """Drop the cached result record of `key` (its data is gone or incomplete, so it must be recomputed)."""
        (self.results / key).unlink(missing_ok=True)


class StageRef(BaseModel):
    """What a stage task returns: where its output lives and a few facts about it (never the arrays)."""

    model_config = ConfigDict(frozen=True)
    stage: str
    key: str                       # the stage key: a content address of this output
    image: str                     # digest of the input image's bytes
    group: str                     # Zarr group of the output ("" for file outputs)
    facts: dict[str, Any] = {}     # counts, backend names, weight_free flags, fit statistics


def digest(*parts: Any) -> str:
    """A 20-hex-digit digest of JSON-able parts (settings are passed as their model_dump)."""
    payload = json.dumps([p.model_dump(mode="json") if isinstance(p, BaseModel) else p for p in parts],
                         sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(payload.encode()).hexdigest()[:20]


def zarr_output_ready(inputs: dict, key: str, stage: str) -> bool:
    ws: Workspace = inputs["ws"]
    image = inputs["image"].image if "image" in inputs else inputs["digest"]
    return ws.store().is_complete(ws.group(image, stage, key))


@dataclass
class StageCache(CachePolicy):
    """Cache policy of a stage task: the key is `<stage>-<digest of version and parts(inputs)>`; before Prefect looks
    the key up, a record whose output is missing or incomplete (deleted data, a crash mid-write) is dropped, so the
    stage runs again instead of returning a reference to nothing."""

    stage: str = ""
    version: str = "1"
    parts: Callable[[dict], list] | None = None
    ready: Callable[[dict, str, str], bool] = zarr_output_ready

    def key(self, inputs: dict) -> str:
        return f"{self.stage}-{digest(self.stage, self.version, *self.parts(inputs))}"

    def compute_key(self, task_ctx, inputs: dict, flow_parameters: dict, **kwargs) -> str:
        key = self.key(inputs)
        if not self.ready(inputs, key, self.stage):
            inputs["ws"].forget(key)
        return key
