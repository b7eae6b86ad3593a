"""Functions that tests/pipeline/test_ray_cluster.py sends through the executors.

Their results describe the inputs by content (type, name, sha256, a folder's tree), never by
location, so every executor must give the same bytes; `where` reports the location instead.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
from pathlib import Path, PurePath

import numpy as np


@dataclasses.dataclass(frozen=True)
class Inputs:
    weights: str            # a store object
    config: Path            # a file of the project
    folder: str             # a sub-step folder: nested files, an empty folder
    extra: dict             # paths inside a dict, inside a list
    pair: tuple             # two files of equal bytes under different names
    label: str = "a few plain words"
    outside: str = ""       # a path outside the store and the project: passed as it is
    count: int = dataclasses.field(default=0, init=False)


def _sha256(path) -> str:
    with open(path, "rb") as handle:
        return hashlib.sha256(handle.read()).hexdigest()


def _tree(root) -> list:
    entries = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        rel = os.path.relpath(dirpath, root)
        for d in dirnames:
            entries.append([os.path.normpath(os.path.join(rel, d)), "dir"])
        for f in sorted(filenames):
            entries.append([os.path.normpath(os.path.join(rel, f)), _sha256(os.path.join(dirpath, f))])
    return entries


def describe(value):
    """`value` with each absolute path that exists replaced by what its contents are."""
    if isinstance(value, (str, PurePath)) and os.path.isabs(value) and os.path.exists(value):
        kind = type(value).__name__
        name = os.path.basename(os.fspath(value))
        if os.path.isdir(value):
            return {"type": kind, "name": name, "tree": _tree(value)}
        return {"type": kind, "name": name, "sha256": _sha256(value), "size": os.path.getsize(value)}
    if isinstance(value, np.ndarray):
        return {"array": value.dtype.str, "shape": list(value.shape), "sha256": hashlib.sha256(value.tobytes()).hexdigest()}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {"dataclass": type(value).__qualname__,
                **{f.name: describe(getattr(value, f.name)) for f in dataclasses.fields(value)}}
    if isinstance(value, dict):
        return {str(k): describe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [type(value).__name__, [describe(v) for v in value]]
    return value


def evaluate(item) -> dict:
    """What a flight would load, by content; for a real `PolicyJob`, its start state too."""
    out = {"inputs": describe(item)}
    if isinstance(item, Inputs):
        out["outside_value"] = item.outside  # must arrive unchanged
        with open(item.config) as handle:
            out["config"] = json.load(handle)
    if type(item).__name__ == "PolicyJob":
        from singer.learn.jobs import start_state

        x0, mass, thrust = start_state(item)
        out["start"] = [x0.tobytes().hex(), float(mass), float(thrust)]
        out["ply_head"] = Path(item.world.ply).read_bytes()[:16].hex()
    return out


def slow(item: dict) -> dict:
    """`evaluate` after `item['sleep']` seconds; notes each attempt in `item['beacon']` (a
    folder outside the store and the project) when it starts and when it ends."""
    beacon = item.get("beacon")
    note = None
    if beacon:
        import ray

        node = ray.get_runtime_context().get_node_id()
        note = os.path.join(beacon, f"{item['index']}-{node}-{os.getpid()}-{time.monotonic_ns()}")
        with open(note + ".start", "w") as handle:
            json.dump({"pid": os.getpid(), "node": node, "index": item["index"]}, handle)
    time.sleep(item.get("sleep", 0))
    result = {"index": item["index"], **evaluate(item["inputs"])}
    if note:
        os.rename(note + ".start", note + ".done")
    return result


_opened: list | None = None
_hooked = False


def _audit(event, args):
    if event == "open" and _opened is not None and args and isinstance(args[0], (str, bytes, os.PathLike)):
        _opened.append(os.fsdecode(args[0]))


def where(item) -> dict:
    """Where this call ran and which files it opened while reading its inputs."""
    global _opened, _hooked
    import ray

    if not _hooked:
        sys.addaudithook(_audit)
        _hooked = True
    node = ray._private.worker.global_worker.node
    _opened = []
    try:
        time.sleep(item.get("sleep", 0))
        result = evaluate(item["inputs"])
    finally:
        opened, _opened = _opened, None
    paths = []

    def collect(value):
        if isinstance(value, (str, PurePath)) and os.path.isabs(value):
            paths.append([type(value).__name__, os.fspath(value)])
        elif dataclasses.is_dataclass(value) and not isinstance(value, type):
            for f in dataclasses.fields(value):
                collect(getattr(value, f.name))
        elif isinstance(value, dict):
            for v in value.values():
                collect(v)
        elif isinstance(value, (list, tuple)):
            for v in value:
                collect(v)

    collect(item["inputs"])
    return {"node": ray.get_runtime_context().get_node_id(), "temp_dir": node.get_temp_dir_path(),
            "cwd": os.getcwd(), "pid": os.getpid(), "paths": paths, "opened": sorted(set(opened)),
            "digest": hashlib.sha256(json.dumps(result, sort_keys=True).encode()).hexdigest()}
