"""Resolving CLI targets: `stage`, `stage@variant`, `stage[@variant].out`, a hash (or prefix).

A stage target resolves against the *current* config first: the record whose key the stage has
now, when that run is complete. Otherwise it falls back to the stage's newest run (its ref),
and says so in `note`. A hash may name an object or a run record (a stage key); prefixes of at
least 6 hex digits work when unambiguous.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

from singer.pipeline.errors import PipelineError
from singer.store import Store

_HEX = re.compile(r"^[0-9a-f]{6,64}$")


@dataclass
class Target:
    text: str
    store: Store
    stage: str | None = None  # "train@small"
    out: str | None = None  # "weights", or None for the whole stage
    record: dict | None = None
    object_hash: str | None = None  # for a hash target naming an object
    note: str | None = None

    def outputs(self) -> list[tuple[str, dict]]:
        """[(label, {"hash", "size", "file"})] this target covers."""
        if self.object_hash is not None:
            owner = find_owner(self.store, self.object_hash)
            if owner:
                record, name = owner
                return [(f"{record['_name']}.{name}", record["outputs"][name])]
            size = self.store.object_path(self.object_hash).stat().st_size
            return [(self.object_hash, {"hash": self.object_hash, "size": size, "file": None})]
        assert self.record is not None
        outs = self.record.get("outputs", {})
        if self.out is not None:
            return [(f"{self.stage}.{self.out}", outs[self.out])]
        return [(f"{self.stage}.{name}", out) for name, out in outs.items()]


def record_name(record: dict) -> str:
    return f"{record['stage']}@{record['variant']}" if record.get("variant") else str(record.get("stage"))


def find_owner(store: Store, digest: str) -> tuple[dict, str] | None:
    """The newest successful record that has `digest` as an output, and the output's name."""
    best = None
    for record in store.iter_records():
        if record.get("status") != "ok":
            continue
        for name, out in record.get("outputs", {}).items():
            if out.get("hash") == digest and (best is None or record.get("ended", "") > best[0].get("ended", "")):
                best = (record, name)
    if best:
        best[0]["_name"] = record_name(best[0])
    return best


def _expand_prefix(store: Store, prefix: str) -> tuple[str | None, str | None]:
    """(object hash, record key) matching a hex prefix."""
    objects, keys = [], []
    folder = store.objects / prefix[:2]
    if folder.is_dir():
        objects = [prefix[:2] + rest for rest in os.listdir(folder) if (prefix[:2] + rest).startswith(prefix)]
    if store.actions.is_dir():
        keys = [n[:-5] for n in os.listdir(store.actions) if n.endswith(".json") and n.startswith(prefix)]
    if len(objects) > 1 or len(keys) > 1:
        raise PipelineError(f"hash prefix '{prefix}' is ambiguous")
    return (objects[0] if objects else None), (keys[0] if keys else None)


def resolve(project_dir, text: str, overrides: list[str] | None = None) -> Target:
    from singer.pipeline.engine import Project, assess

    store = Store.for_project(project_dir)
    stage_part, _, out = text.partition(".")
    if _HEX.match(text) and not (os.path.isfile(os.path.join(project_dir, "pipeline.yaml")) and _is_stage_name(project_dir, stage_part)):
        digest, key = _expand_prefix(store, text)
        if digest:
            return Target(text, store, object_hash=digest)
        if key:
            record = store.read_record(key)
            return Target(text, store, stage=record_name(record), record=record)
        raise PipelineError(f"no object or run record with hash {text}")

    if stage_part.startswith("study@"):
        # A study's aggregate is not a stage of pipeline.yaml: its newest run is the ref.
        ref = store.read_ref(stage_part)
        record = store.read_record(ref["key"]) if ref and ref.get("key") else None
        if record is None or not store.record_complete(record):
            raise PipelineError(f"'{stage_part}' has no complete run in the store; run `singer study "
                                f"{stage_part.split('@', 1)[1]}` first")
        if out and out not in record.get("outputs", {}):
            raise PipelineError(f"'{stage_part}' has no output '{out}' (outputs: {', '.join(record['outputs'])})")
        return Target(text, store, stage=stage_part, out=out or None, record=record)

    project = None
    load_error = None
    try:
        project = Project(project_dir, overrides or [])
    except PipelineError as error:
        load_error = error
    if project is not None:
        spec = project.spec
        if stage_part in spec.bases and stage_part not in spec.stages:
            raise PipelineError(f"'{stage_part}' has variants; name one: {', '.join(spec.bases[stage_part])}")
        if stage_part not in spec.stages:
            raise PipelineError(f"unknown stage '{stage_part}' (stages: {', '.join(spec.stages)})")
        if out and out not in spec.stages[stage_part].outs:
            raise PipelineError(f"stage '{stage_part}' has no output '{out}' (outputs: {', '.join(spec.stages[stage_part].outs)})")
        current = assess(project, [stage_part])[-1]
        project.close()
        if current.state == "fresh":
            return Target(text, store, stage=stage_part, out=out or None, record=current.record)
    ref = store.read_ref(stage_part)
    record = store.read_record(ref["key"]) if ref and ref.get("key") else None
    if record is None or not store.record_complete(record):
        if load_error is not None:
            raise load_error
        raise PipelineError(f"stage '{stage_part}' has no complete run in the store; run `singer run {stage_part}` first")
    if out and out not in record.get("outputs", {}):
        raise PipelineError(f"stage '{stage_part}' has no output '{out}'")
    note = f"note: '{stage_part}' is not fresh for the current config; showing its newest run (key {record['key'][:12]})"
    return Target(text, store, stage=stage_part, out=out or None, record=record, note=note)


def _is_stage_name(project_dir, name: str) -> bool:
    import yaml

    try:
        with open(os.path.join(project_dir, "pipeline.yaml")) as handle:
            raw = yaml.safe_load(handle)
        return name.split("@")[0] in (raw.get("stages") or {})
    except (OSError, yaml.YAMLError, AttributeError):
        return False

