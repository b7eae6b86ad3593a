"""What a run leaves behind: run records, per-stage results and publish copies.

Run record (`artifacts/actions/<key>.json`, built by `run_record`): the key's material plus
`key`, `status` ("ok" or "failed"), `outputs` {name: {"hash", "size", "file"}}, `inputs`
{dep: {"hash", "key"}} (the producing record's key, for lineage), `started`/`ended` (UTC ISO),
`wall_s`, `host`, `cpu`, `platform`, `python`, `packages`, `overrides`, `file_params`,
`packages_used`, `summary`, `log` (object hash of the stage's log), `substeps` (keys used)
and, on failure, `error` {"type", "message", "traceback", "bad_input"}. A failed stage stores
no outputs.

`StageResult` is one stage's outcome in a run (a row of `singer run --json`), `exit_code` the
run's exit status, `publish_copies` the copy of outputs into a project folder.
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import shutil
import socket
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from singer.pipeline import host

_PACKAGES = [
    "numpy", "scipy", "torch", "pyarrow", "hydra-core", "omegaconf", "numba", "ray",
    "safetensors", "opencv-python-headless", "ompl", "casadi", "transformers", "mcap", "tqdm", "pyyaml",
]


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


_environment_cache: dict | None = None


def environment() -> dict:
    """Host, CPU, Python and package versions for run records (computed once per process)."""
    global _environment_cache
    if _environment_cache is None:
        from importlib import metadata

        packages = {}
        for name in ["singer"] + _PACKAGES:
            try:
                packages[name] = metadata.version(name)
            except metadata.PackageNotFoundError:
                continue
        _environment_cache = {
            "host": socket.gethostname(),
            "cpu": host.cpu_description(),
            "platform": platform.platform(),
            "python": sys.version.split()[0],
            "packages": packages,
        }
    return _environment_cache


def run_record(project, stage, *, key: str, material: dict, error_info: dict | None, outputs: dict[str, dict],
               inputs: dict[str, str], input_keys: dict[str, str | None], started: str, wall: float,
               summary: dict, log_hash: str | None, substeps: list[str]) -> dict:
    """The run record of one attempt at `key` (stamped `ended` now)."""
    env = environment()
    record = {
        **material,
        "key": key,
        "status": "failed" if error_info else "ok",
        "outputs": outputs,
        "inputs": {dep: {"hash": inputs[dep], "key": input_keys[dep]} for dep in stage.deps},
        "started": started,
        "ended": _now(),
        "wall_s": round(wall, 4),
        "host": env["host"],
        "cpu": env["cpu"],
        "platform": env["platform"],
        "python": env["python"],
        "packages": env["packages"],
        "overrides": list(project.overrides),
        "file_params": project.file_params(stage),
        "packages_used": material.get("env") or project.third_party_versions(stage),
        "summary": summary,
        "log": log_hash,
        "substeps": substeps,
    }
    if error_info:
        record["error"] = error_info
    return record


def _jsonable(value: Any) -> Any:
    """`json.dumps` default for a stage's summary: numpy scalars and arrays, sets, paths."""
    if hasattr(value, "tolist"):
        return value.tolist()
    if hasattr(value, "item"):
        return value.item()
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON-able")


@dataclass
class StageResult:
    stage: str
    status: str  # ran | cached | failed | skipped
    seconds: float
    key: str | None
    outputs: dict[str, str] = field(default_factory=dict)  # name -> hash
    error: str | None = None
    bad_input: bool = False
    out_of_space: bool = False  # the disk filled up: the run stops after this stage
    source: str = "local"  # a cached result's origin: local | remote (downloaded from store.remote)

    def as_json(self) -> dict:
        row = {"stage": self.stage, "status": self.status, "seconds": round(self.seconds, 3), "key": self.key}
        if self.source != "local":
            row["source"] = self.source
        return row


def exit_code(results: list[StageResult]) -> int:
    """0 all good; 2 when a failure was bad input (it takes precedence); 1 another failure."""
    failed = [r for r in results if r.status == "failed"]
    if any(r.bad_input for r in failed):
        return 2
    return 1 if failed else 0


def publish_copies(dest: Path, files: dict[str, Path]) -> None:
    """Copy each source to dest/name, each replaced atomically (a reader never sees half a file)."""
    dest.mkdir(parents=True, exist_ok=True)
    for file_name, source in files.items():
        partial = dest / f".{file_name}.{os.getpid()}.partial"
        shutil.copyfile(source, partial)
        os.replace(partial, dest / file_name)
