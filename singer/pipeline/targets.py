"""Resolving CLI targets: `stage`, `stage@variant`, `stage[@variant].out`, `study@NAME[.out]`,
a hash (or prefix).

A stage target names the run of the config composed from the overrides: the record whose key
the stage has under them, when that run is complete. Overrides that do not compose or
type-check are bad input (exit 2), as for `singer run`, and so is a stage that was not
computed for that config: the message names the command that computes it. Another run is
used only when asked for, with `latest` (the stage's newest complete run, its ref) or `key` (a
key, or a unique prefix, of one of its run records); the target's `note` then names the run
and what differs between the config that made it and the composed one.

A `study@NAME` target names the study's newest aggregate (its ref), if it was made with the
same overrides and, while conf/study/NAME.yaml exists, its current members, params and
aggregate. A hash names one object or run record whatever the config; prefixes of at least 6
hex digits work when unambiguous.
"""

from __future__ import annotations

import os
import re
import shlex
from dataclasses import dataclass

from singer.pipeline.errors import PipelineError
from singer.store import Store

_HEX = re.compile(r"^[0-9a-f]{6,64}$")
_KEY_PREFIX = re.compile(r"^[0-9a-f]{1,64}$")
_MAX_REASONS = 6  # per message: a code change can list dozens of files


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


# ---- choosing a run ----------------------------------------------------------------------
def pick_run(store: Store, name: str, *, key: str | None = None, latest: bool = False) -> dict:
    """The complete run record of `name` that `--latest` (its newest) or `--key KEY` asks for."""
    if latest:
        ref = store.read_ref(name) or {}
        for candidate in dict.fromkeys([ref.get("key"), *ref.get("history", [])]):
            record = store.read_record(candidate) if candidate else None
            if store.record_complete(record):
                return record
        raise PipelineError(f"{name} has no complete run in the store, so --latest has nothing to use: "
                            f"run `{_run_command(name, [])}` first")
    assert key is not None
    if not _KEY_PREFIX.match(key):
        raise PipelineError(f"--key {key!r}: expected a run key or a prefix of one (hex digits)")
    matches = []
    if store.actions.is_dir():
        for file in sorted(os.listdir(store.actions)):
            if file.endswith(".json") and file.startswith(key):
                record = store.read_record(file[:-5])
                if record is not None and record_name(record) == name:
                    matches.append(record)
    if not matches:
        newest = (store.read_ref(name) or {}).get("history", [])[:5]
        known = f" (its newest runs: {', '.join(k[:12] for k in newest)})" if newest else f" ({name} has no run in the store)"
        raise PipelineError(f"--key {key}: no run record of {name} has a key starting with it{known}")
    if len(matches) > 1:
        raise PipelineError(f"--key {key} is ambiguous: {len(matches)} runs of {name} start with it "
                            f"({', '.join(r['key'][:12] for r in matches[:5])}); give more digits")
    record = matches[0]
    if record.get("status") != "ok":
        error = record.get("error") or {}
        raise PipelineError(f"--key {key}: run {record['key'][:12]} of {name} failed "
                            f"({error.get('type', 'error')}: {error.get('message', '')}); it has no outputs")
    if not store.record_complete(record):
        raise PipelineError(f"--key {key}: run {record['key'][:12]} of {name} has outputs missing from the store "
                            f"(quarantined by verify or removed by gc)")
    return record


def _run_command(name: str, overrides: list[str], verb: str = "run") -> str:
    return shlex.join(["singer", verb, name, *overrides])


def _overrides_text(record: dict) -> str:
    # engine.jobs is in no key; the engine adds ++engine.jobs=1 to the stages it runs in child processes.
    shown = [o for o in record.get("overrides") or [] if not o.lstrip("+~").startswith("engine.jobs=")]
    return shlex.join(shown) if shown else "no overrides"


def _clip(reasons: list[str]) -> str:
    if len(reasons) > _MAX_REASONS:
        return "; ".join(reasons[:_MAX_REASONS]) + f"; and {len(reasons) - _MAX_REASONS} more"
    return "; ".join(reasons)


def differences(project, rows, name: str, record: dict) -> list[str]:
    """Why `record` is not the run of `name` under `project`'s config, as `singer status`
    words it; `rows` is `assess(project, [name])`."""
    from singer.pipeline.engine import diff_reasons
    from singer.pipeline.spec import split_dep

    by_stage = {row.stage: row for row in rows}
    stage = project.spec.stages[name]
    inputs: dict[str, str | None] = {}
    unknown: dict[str, str] = {}
    for dep in stage.deps:
        producer, out = split_dep(dep)
        upstream = by_stage[producer]
        if upstream.state == "fresh":
            inputs[dep] = upstream.record["outputs"][out]["hash"]
        else:
            inputs[dep], unknown[dep] = None, producer
    material = project.material(stage, inputs)
    reasons = []
    if material.get("format") != record.get("format"):
        reasons.append(f"key format changed: {record.get('format')} -> {material.get('format')}")
    reasons += diff_reasons(material, record, unknown)
    reasons += [f"upstream {producer} is not computed for this config either" for producer in dict.fromkeys(unknown.values())]
    return reasons


def describe_run(record: dict, reasons: list[str]) -> str:
    """'key 3986.., made 2026-..., with: a=1; differs from this config: ...'"""
    text = f"key {record['key'][:12]}, made {record.get('ended') or '?'} with: {_overrides_text(record)}"
    return text + (f"; differs from this config: {_clip(reasons)}" if reasons else "")


def not_computed(project, rows, name: str) -> str:
    """The message for a stage with no complete run under `project`'s config: what to run, and
    the runs that `--latest` and `--key` would pick instead."""
    row = next(r for r in rows if r.stage == name)
    if row.key:
        why = f"key {row.key[:12]}"
        failed = [r for r in row.reasons if r.startswith(("last run failed", "output(s)"))]
        if failed:
            why += f"; {failed[0]}"
    else:
        producers = {dep.rpartition(".")[0] for dep in project.spec.stages[name].deps}
        waiting = [r.stage for r in rows if r.stage in producers and r.state != "fresh"]
        why = f"nor was upstream {', '.join(waiting)}, so its key is not known yet"
    text = f"{name} was not computed for this config ({why}): run `{_run_command(name, project.overrides)}` first"
    try:
        newest = pick_run(project.store, name, latest=True)
    except PipelineError:
        return text + f" (the store has no complete run of {name} under any config)"
    summary = describe_run(newest, differences(project, rows, name, newest))
    return text + f", or pass --latest to use its newest run ({summary}) or --key KEY for another of its runs"


# ---- resolving ---------------------------------------------------------------------------
def resolve(project_dir, text: str, overrides: list[str] | None = None, *, key: str | None = None,
            latest: bool = False) -> Target:
    from singer.pipeline.engine import Project, assess

    overrides = list(overrides or [])
    if key is not None and latest:
        raise PipelineError("--key and --latest each choose a run; pass one of them")
    store = Store.for_project(project_dir)
    stage_part, _, out = text.partition(".")
    if _HEX.match(text) and not (os.path.isfile(os.path.join(project_dir, "pipeline.yaml")) and _is_stage_name(project_dir, stage_part)):
        # A hash names one object or run already: a config or a choice of run would not apply.
        if key is not None or latest:
            raise PipelineError(f"'{text}' is a hash, which names one object or run already; "
                                f"--key and --latest choose a run of a stage")
        if overrides:
            raise PipelineError(f"'{text}' is a hash, which names one object or run whatever the config: "
                                f"drop the overrides ({shlex.join(overrides)}) or name a stage")
        digest, record_key = _expand_prefix(store, text)
        if digest:
            return Target(text, store, object_hash=digest)
        if record_key:
            record = store.read_record(record_key)
            return Target(text, store, stage=record_name(record), record=record)
        raise PipelineError(f"no object or run record with hash {text}")

    if stage_part.startswith("study@"):
        return _resolve_study(project_dir, store, text, stage_part, out, overrides, key, latest)

    # Composes and checks the overrides as `singer run` does: bad ones exit 2 before any read.
    project = Project(project_dir, overrides)
    try:
        spec = project.spec
        if stage_part in spec.bases and stage_part not in spec.stages:
            raise PipelineError(f"'{stage_part}' has variants; name one: {', '.join(spec.bases[stage_part])}")
        if stage_part in spec.skipped:
            raise PipelineError(f"stage '{stage_part}' is left out of this config (engine.skip: {spec.skipped[stage_part]})")
        if stage_part not in spec.stages:
            raise PipelineError(f"unknown stage '{stage_part}' (stages: {', '.join(spec.stages)})")
        if out and out not in spec.stages[stage_part].outs:
            raise PipelineError(f"stage '{stage_part}' has no output '{out}' (outputs: {', '.join(spec.stages[stage_part].outs)})")
        rows = assess(project, [stage_part])
        current = rows[-1]
        if key is None and not latest:
            if current.state != "fresh":
                raise PipelineError(not_computed(project, rows, stage_part))
            return Target(text, project.store, stage=stage_part, out=out or None, record=current.record)
        record = pick_run(project.store, stage_part, key=key, latest=latest)
        if out and out not in record.get("outputs", {}):
            raise PipelineError(f"run {record['key'][:12]} of {stage_part} has no output '{out}' "
                                f"(outputs: {', '.join(record.get('outputs', {}))})")
        note = None
        if not (current.state == "fresh" and record["key"] == current.key):
            how = "--latest" if latest else f"--key {key}"
            note = (f"note: {stage_part}: {how} picks a run other than this config's: "
                    f"{describe_run(record, differences(project, rows, stage_part, record))}")
        return Target(text, project.store, stage=stage_part, out=out or None, record=record, note=note)
    finally:
        project.close()


def _study_differences(project_dir, name: str, record: dict, overrides: list[str]) -> list[str]:
    """What differs between the settings that made a study aggregate and the current ones:
    the overrides, and the study file's members, params and aggregate while it exists. (Its
    members' stages are `singer study`'s to check: it re-runs what changed.)"""
    from singer.pipeline.study import STUDY_DIR, load_study

    reasons = []
    made_with = list(record.get("overrides") or [])
    if made_with != overrides:
        reasons.append(f"overrides {shlex.join(made_with) or '(none)'} -> {shlex.join(overrides) or '(none)'}")
    if os.path.isfile(os.path.join(project_dir, STUDY_DIR, f"{name}.yaml")):  # not for NAME-partial
        spec = load_study(project_dir, name)
        if spec.members != record.get("members"):
            reasons.append("members changed in the study file")
        if spec.params != record.get("params"):
            reasons.append("params changed in the study file")
        if spec.aggregate != record.get("run"):
            reasons.append(f"aggregate changed: {record.get('run')} -> {spec.aggregate}")
    return reasons


def _resolve_study(project_dir, store: Store, text: str, stage_part: str, out: str, overrides: list[str],
                   key: str | None, latest: bool) -> Target:
    # A study's aggregate is not a stage of pipeline.yaml: its newest run is the ref.
    from singer.pipeline.engine import Project

    name = stage_part.split("@", 1)[1]
    if overrides:
        Project(project_dir, overrides).close()  # composed and checked, as `singer study` would (exit 2)
    note = None
    if key is not None or latest:
        record = pick_run(store, stage_part, key=key, latest=latest)
        reasons = _study_differences(project_dir, name, record, overrides)
        if reasons:
            how = "--latest" if latest else f"--key {key}"
            note = f"note: {stage_part}: {how} picks an aggregate of other settings: {describe_run(record, reasons)}"
    else:
        ref = store.read_ref(stage_part)
        record = store.read_record(ref["key"]) if ref and ref.get("key") else None
        if record is None or not store.record_complete(record):
            raise PipelineError(f"'{stage_part}' has no complete run in the store; run "
                                f"`{_run_command(name, overrides, 'study')}` first")
        reasons = _study_differences(project_dir, name, record, overrides)
        if reasons:
            raise PipelineError(f"{stage_part} was not computed for these settings (its newest aggregate: "
                                f"{describe_run(record, reasons)}): run `{_run_command(name, overrides, 'study')}` "
                                f"first, or pass --latest to use it or --key KEY for another of its runs")
    if out and out not in record.get("outputs", {}):
        raise PipelineError(f"'{stage_part}' has no output '{out}' (outputs: {', '.join(record['outputs'])})")
    return Target(text, store, stage=stage_part, out=out or None, record=record, note=note)


def _is_stage_name(project_dir, name: str) -> bool:
    # The spec's own parser: pipeline.yaml's `${variant}` and `$group` entries are not plain YAML lists.
    from pathlib import Path

    from singer.pipeline.spec import load_spec

    try:
        spec = load_spec(Path(project_dir), check_imports=False)
    except PipelineError:
        return False
    base = name.split("@")[0]
    return base in spec.stages or base in spec.bases
