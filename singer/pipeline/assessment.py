"""Assessment: is each stage fresh, stale or never run, and why (`singer status`, dry runs).

`assess` builds each stage's key from its upstream records and compares it with the store;
`diff_reasons` says how a key's material differs from the stage's last run record, and
`environment_drift` which imported packages have another version now than when its outputs
were built.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

from singer.pipeline.project import Project, key_of
from singer.pipeline.spec import split_dep


@dataclass
class Assessment:
    stage: str
    state: str  # fresh | remote (a complete record on store.remote: downloaded, not computed) | stale | never-run
    reasons: list[str]
    key: str | None
    record: dict | None  # the complete record for `key`, when fresh
    warnings: list[str] = field(default_factory=list)  # e.g. a package version that drifted


def _mapping_changes(kind: str, new: dict, old: dict, *, show_values: bool) -> list[str]:
    """Reasons for each key added, removed or changed between two flat mappings."""
    reasons = []
    for path in sorted(set(new) | set(old)):
        if path not in old:
            reasons.append(f"{kind} {path} added" + (f": {_short(new[path])}" if show_values else ""))
        elif path not in new:
            reasons.append(f"{kind} {path} removed" + (f" (was {_short(old[path])})" if show_values else ""))
        elif new[path] != old[path]:
            reasons.append(f"{kind} {path} changed" + (f": {_short(old[path])} -> {_short(new[path])}" if show_values else ""))
    return reasons


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    """Dotted path -> leaf value; an empty mapping at the top (a stage without params) has no paths."""
    if isinstance(value, dict) and value:
        out: dict[str, Any] = {}
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: value} if prefix else {}


def _short(value: Any) -> str:
    text = json.dumps(value, sort_keys=True)
    return text if len(text) <= 60 else text[:57] + "..."


def diff_reasons(material: dict, previous: dict, unknown_inputs: dict[str, str]) -> list[str]:
    """Human reasons why `material` differs from the `previous` run record."""
    reasons: list[str] = []
    if material["run"] != previous.get("run"):
        reasons.append(f"run target changed: {previous.get('run')} -> {material['run']}")
    if material["outs"] != previous.get("outs"):
        reasons.append(f"outputs changed: {_short(previous.get('outs'))} -> {_short(material['outs'])}")
    if material["seed"] != previous.get("seed"):
        reasons.append(f"seed changed: {previous.get('seed')} -> {material['seed']}")
    reasons += _mapping_changes("param", _flatten(material["params"]), _flatten(previous.get("params") or {}),
                                show_values=True)
    reasons += _mapping_changes("code", material["code"], previous.get("code") or {}, show_values=False)
    old_files = previous.get("files") or {}
    for dotted in sorted(set(material["files"]) | set(old_files)):
        if material["files"].get(dotted) != old_files.get(dotted):
            if dotted in material["files"] and dotted in old_files and material["files"][dotted] and old_files[dotted]:
                reasons.append(f"{dotted}: content changed")
            else:
                reasons.append(f"file param {dotted} added" if dotted not in old_files else f"file param {dotted} changed")
    if "env" in material or "env" in previous:
        reasons += _mapping_changes("package", material.get("env") or {}, previous.get("env") or {}, show_values=True)
    old_inputs = {dep: v.get("hash") for dep, v in (previous.get("inputs") or {}).items()}
    for dep, hash_ in material["inputs"].items():
        if dep in unknown_inputs:
            continue  # reported as "upstream will run first"
        if dep not in old_inputs:
            reasons.append(f"input {dep} added")
        elif hash_ != old_inputs[dep]:
            reasons.append(f"input {dep} changed ({old_inputs[dep][:12]} -> {hash_[:12]})")
    for dep in sorted(set(old_inputs) - set(material["inputs"]) - set(unknown_inputs)):
        reasons.append(f"input {dep} removed")
    return reasons


def assess(project: Project, names: list[str] | None = None, force: set[str] = frozenset()) -> list[Assessment]:
    """Per stage (topological order): fresh / stale / never-run, and why."""
    spec = project.spec
    selected = spec.ancestors(names) if names else list(spec.stages)
    store = project.store
    results: dict[str, Assessment] = {}
    remote_cache: list = []  # made on the first stage that is not fresh locally (no-op status: no network)

    def remote():
        if not remote_cache:
            from singer.pipeline.remote_cache import RemoteCache

            remote_cache.append(RemoteCache.for_project(project))
        return remote_cache[0]

    for name in selected:
        stage = spec.stages[name]
        inputs: dict[str, str] = {}
        unknown: dict[str, str] = {}
        for dep in stage.deps:
            producer, out = split_dep(dep)
            upstream = results[producer]
            if upstream.state in ("fresh", "remote") and producer not in force:
                inputs[dep] = upstream.record["outputs"][out]["hash"]
            else:
                unknown[dep] = producer
        material = project.material(stage, {**inputs, **{d: None for d in unknown}})
        key = None if unknown else key_of(material)
        record = store.read_record(key) if key else None
        ref = store.read_ref(name) or {}
        previous = None
        if ref.get("failed"):
            previous = store.read_record(ref["failed"])
            if previous and previous.get("key") != key:
                previous = None
        if previous is None and ref.get("key"):
            previous = store.read_record(ref["key"])
        reasons: list[str] = []
        if name in force:
            reasons.append("forced (--force)")
        if key and name not in force and store.record_complete(record):
            results[name] = Assessment(name, "fresh", [], key, record, environment_drift(record))
            continue
        if key and name not in force and remote() is not None:
            served = remote().servable(key)
            if served is not None:
                results[name] = Assessment(name, "remote", [f"on {remote().remote.url}: downloaded, not computed"],
                                           key, served)
                continue
        waiting: dict[str, list[str]] = {}
        for dep, producer in unknown.items():
            waiting.setdefault(producer, []).append(split_dep(dep)[1])
        for producer, outs in waiting.items():
            reasons.append(f"upstream {producer} will run first ({', '.join(outs)})")
        if record is not None and record.get("status") == "failed":
            error = record.get("error") or {}
            reasons.append(f"last run failed: {error.get('type', 'error')}: {error.get('message', '')}".rstrip())
        elif record is not None:
            missing = [n for n, o in record.get("outputs", {}).items() if not store.has_object(o["hash"])]
            if missing:
                reasons.append(f"output(s) {', '.join(missing)} missing from the store (quarantined by verify or removed by gc)")
        if previous is not None and record is None:
            reasons.extend(diff_reasons(material, previous, unknown))
        if previous is None and not ref:
            state = "never-run"
        else:
            state = "stale"
            if not reasons:
                reasons.append("no run record for this configuration")
        results[name] = Assessment(name, state, reasons, key, None, environment_drift(previous) if previous else [])
    return [results[n] for n in selected]


_installed_versions: dict[str, str | None] = {}


def _installed_version(dist: str) -> str | None:
    if dist not in _installed_versions:
        from importlib import metadata

        try:
            _installed_versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            _installed_versions[dist] = None
    return _installed_versions[dist]


def environment_drift(record: dict) -> list[str]:
    """One line per third-party package the stage imported whose installed version is no
    longer the one its outputs were built with (not in the key unless engine.strict_env)."""
    lines = []
    for dist, built in sorted((record.get("packages_used") or {}).items()):
        now = _installed_version(dist)
        if now != built:
            lines.append(f"built with {dist} {built}, now {now or 'not installed'}")
    return lines
