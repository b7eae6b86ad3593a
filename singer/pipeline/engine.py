"""The engine: load a project, compute stage keys, run what is not cached, record runs.

A stage's key is the sha256 of the canonical JSON of its *material*::

    {"format": FORMAT_VERSION, "stage": base name, "variant": variant or null,
     "run": "module:function", "outs": {name: file}, "code": {relpath: sha256},
     "params": {restricted config}, "seed": int, "inputs": {"stage.out": object sha256}}

Inputs enter by content hash, so when an upstream stage re-runs and produces the same bytes
its dependents keep their keys (early cutoff). The executor settings are not in the key:
results must not depend on where they were computed.

Run record (`artifacts/actions/<key>.json`): the material plus `key`, `status` ("ok" or
"failed"), `outputs` {name: {"hash", "size", "file"}}, `inputs` {dep: {"hash", "key"}} (the
producing record's key, for lineage), `started`/`ended` (UTC ISO), `wall_s`, `host`,
`python`, `packages`, `overrides`, `summary`, `log` (object hash of the stage's log),
`substeps` (keys used) and, on failure, `error` {"type", "message", "traceback",
"bad_input"}. A failed stage stores no outputs.
"""

from __future__ import annotations

import datetime as _dt
import importlib
import json
import logging
import os
import platform
import re
import shutil
import socket
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from singer.pipeline.closure import Closure, ImportCache, Resolver, distribution_versions, loaded_project_modules, trace
from singer.pipeline.config import ConfigView, compose_config, declared_tree, get_path, hydra_value, restrict
from singer.pipeline.errors import PipelineError, is_bad_input
from singer.pipeline import host
from singer.pipeline.schema import load_schema, validate_config
from singer.pipeline.spec import PipelineSpec, Stage, load_spec, split_dep
from singer.store import Store, sha256_json
from singer.store.fsutil import remove_tree

FORMAT_VERSION = 2  # 2: traced code closures and file-valued params enter the key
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


# ---- project loading ---------------------------------------------------------------------
_project_paths: list[str] = []


def _activate_project(root: Path) -> None:
    """Put `root` first on sys.path and forget `stages` modules imported from another project."""
    text = str(root)
    for other in list(_project_paths):
        if other != text and other in sys.path:
            sys.path.remove(other)
        _project_paths.remove(other)
    if text in sys.path:
        sys.path.remove(text)
    sys.path.insert(0, text)
    _project_paths.append(text)
    loaded = sys.modules.get("stages")
    if loaded is not None:
        locations = [str(p) for p in getattr(loaded, "__path__", [])]
        if not any(Path(p).resolve().parent == root for p in locations):
            for name in [n for n in sys.modules if n == "stages" or n.startswith("stages.")]:
                del sys.modules[name]
    importlib.invalidate_caches()


_BARE = re.compile(r"^[A-Za-z_][\w./\-]*$")


def _override_text(key: str, value: Any) -> str:
    if isinstance(value, str) and _BARE.match(value) and value.lower() not in ("true", "false", "null", "none", "nan", "inf"):
        return f"{key}={value}"
    return f"{key}={hydra_value(value)}"


class Project:
    """A project directory (pipeline.yaml, conf/, stages/) composed under some overrides."""

    def __init__(self, root: str | os.PathLike, overrides: list[str] | tuple = (), store: Store | None = None):
        self.root = Path(root).resolve()
        if not self.root.is_dir():
            raise PipelineError(f"project directory {self.root} does not exist")
        self.overrides = list(overrides)
        _activate_project(self.root)
        self.spec: PipelineSpec = load_spec(self.root)
        self.store = store or Store.for_project(self.root)
        self.conf_dir = self.root / "conf"
        cache = self.store.cache / "compose"
        self.config = compose_config(self.conf_dir, self.overrides, cache)
        # Typed config: every composed config is checked before anything runs (exit 2).
        schema = load_schema(self.spec.schema) if self.spec.schema else None
        if schema is not None:
            validate_config(self.config, schema)
        engine_cfg = self.config.get("engine") or {}
        skip = engine_cfg.get("skip") if isinstance(engine_cfg, dict) else None
        if skip:
            if not isinstance(skip, list) or not all(isinstance(n, str) and n for n in skip):
                raise PipelineError(f"config: engine.skip must be a list of stage names, got {skip!r}")
            # Left-out stages are gone for everything after this: keys, status, runs, studies.
            self.spec = self.spec.without(skip)
        validated: set[tuple[str, ...]] = set()  # foreach override lists already checked
        seed = self.config.get("seed")
        if not isinstance(seed, int) or isinstance(seed, bool):
            raise PipelineError(f"config: `seed` must be a top-level integer, got {seed!r}")
        self.seed = seed
        self.stage_configs: dict[str, dict] = {}
        for stage in self.spec.stages.values():
            if stage.overrides:
                for raw_key in stage.overrides:
                    bare = raw_key.lstrip("+~")
                    related = [p for p in stage.params if p == bare or p.startswith(bare + ".") or bare.startswith(p + ".")]
                    if not related:
                        raise PipelineError(
                            f"pipeline.yaml: stage '{stage.name}': foreach override '{raw_key}' is outside the stage's "
                            f"params ({', '.join(stage.params) or 'none'}), so the stage could not read it"
                        )
                extra = [_override_text(k, v) for k, v in stage.overrides.items()]
                try:
                    cfg = compose_config(self.conf_dir, self.overrides + extra, cache)
                    # Variants with equal overrides (bc@plain, dagger@plain) compose equal configs.
                    if schema is not None and tuple(extra) not in validated:
                        validate_config(cfg, schema)
                        validated.add(tuple(extra))
                except PipelineError as error:
                    raise PipelineError(f"pipeline.yaml: stage '{stage.name}': foreach overrides: {error}") from None
            else:
                cfg = self.config
            for path in stage.params:
                try:
                    get_path(cfg, path)
                except KeyError:
                    raise PipelineError(
                        f"pipeline.yaml: stage '{stage.name}': params path '{path}' is missing from the composed config"
                    ) from None
            if cfg.get("seed") != self.seed:
                raise PipelineError(f"pipeline.yaml: stage '{stage.name}': foreach overrides may not change `seed`")
            self.stage_configs[stage.name] = cfg
        self.executor_config = dict(self.config.get("executor") or {})
        self.strict_env = bool(engine_cfg.get("strict_env", False)) if isinstance(engine_cfg, dict) else False
        jobs = engine_cfg.get("jobs", 1) if isinstance(engine_cfg, dict) else 1
        if not isinstance(jobs, int) or isinstance(jobs, bool) or jobs < 1:
            raise PipelineError(f"config: engine.jobs must be an integer >= 1, got {jobs!r}")
        self.jobs = jobs
        self._code_memo: dict[str, dict[str, str]] = {}
        self._closure_memo: dict[tuple, Closure] = {}
        self._file_memo: dict[str, str] = {}
        self.resolver = Resolver(self.root)
        self.import_cache = ImportCache(self.store.cache / "imports.json")

    # ---- keys ----------------------------------------------------------------------------
    def closure(self, stage: Stage) -> Closure:
        """The stage's traced code closure: its run module's imports, and those of `code:` .py files."""
        memo_key = (stage.run, tuple(stage.code))
        found = self._closure_memo.get(memo_key)
        if found is None:
            module = stage.run.split(":", 1)[0]
            if self.resolver.file_of(module) is None:
                raise PipelineError(f"pipeline.yaml: stage '{stage.name}': run module '{module}' is not a Python file "
                                    f"of the project ({self.root})")
            extra_py = [self.root / rel for rel in self._extra_code(stage) if rel.endswith(".py")]
            found = trace(self.resolver, self.import_cache, [module], extra_py)
            self._closure_memo[memo_key] = found
        return found

    def check_run_targets(self, names: list[str]) -> None:
        """Fail (exit 2) when a stage's run module defines no such function, judged from the
        module's top-level names (parsed, cached by stat, never imported). Only commands that
        would run stages call it, before the first one runs: status, show and export still
        work for a renamed function."""
        for name in names:
            stage = self.spec.stages[name]
            self.closure(stage)  # the module is a project file (or that error first)
            module, function = stage.run.split(":", 1)
            file, is_package = self.resolver.file_of(module)
            bound = self.import_cache.bindings(file, module, is_package)
            if function not in bound and "*" not in bound:
                raise PipelineError(f"pipeline.yaml: stage '{stage.name}': run target '{stage.run}': module has no "
                                    f"function '{function}' ({self.resolver.relpath(file)} defines no such name)")

    def _extra_code(self, stage: Stage) -> dict[str, str]:
        """{relpath: sha256} of the files and folders the stage lists in `code:`."""
        out: dict[str, str] = {}
        for rel in stage.code:
            if rel not in self._code_memo:
                self._code_memo[rel] = self._hash_code_path(rel)
            out.update(self._code_memo[rel])
        return out

    def code_hashes(self, stage: Stage) -> dict[str, str]:
        """{relpath: sha256} of the traced closure plus the stage's extra `code:` files."""
        out = self._extra_code(stage)
        for rel in self.closure(stage).files:
            if rel not in out:
                # Hashed (stat-cached) when each key is built: a file edited during a run makes
                # the later stages' keys follow what they import.
                out[rel] = self.store.stat_cache.hash(self.root / rel)
        return dict(sorted(out.items()))

    def file_params(self, stage: Stage) -> dict[str, dict | None]:
        """{dotted key: {"path", "hash"}} for the stage's `files:` (None where the value is null)."""
        cfg = self.stage_configs[stage.name]
        out: dict[str, dict | None] = {}
        for dotted in stage.files:
            value = get_path(cfg, dotted)
            if value is None:
                out[dotted] = None
                continue
            if not isinstance(value, str) or not value:
                raise PipelineError(f"config: {dotted} = {value!r}: expected a file or folder path (stage '{stage.name}' "
                                    f"lists it in `files:`)")
            path = os.path.abspath(value)  # as the stage opens it: no ~ expansion
            if path not in self._file_memo:
                self._file_memo[path] = self._hash_file_param(dotted, path)
            out[dotted] = {"path": path, "hash": self._file_memo[path]}
        return out

    def _hash_file_param(self, dotted: str, path: str) -> str:
        cache = self.store.stat_cache
        if os.path.isfile(path):
            return cache.hash(path)
        if os.path.isdir(path):
            tree: dict[str, str] = {}
            seen: set[str] = set()
            try:
                for dirpath, dirnames, filenames in os.walk(path, followlinks=True):
                    real = os.path.realpath(dirpath)
                    if real in seen:  # a link cycle
                        dirnames[:] = []
                        continue
                    seen.add(real)
                    # VCS and cache folders change without the content a stage reads changing.
                    dirnames[:] = sorted(d for d in dirnames if not d.startswith(".") and d != "__pycache__")
                    for name in sorted(filenames):
                        full = os.path.join(dirpath, name)
                        tree[Path(os.path.relpath(full, path)).as_posix()] = cache.hash(full)
            except OSError as error:
                raise PipelineError(f"config: {dotted} = {path!r}: cannot read {error.filename}: {error.strerror}") from None
            return sha256_json({"tree": tree})
        raise PipelineError(f"config: {dotted} = {path!r}: no such file or folder")

    def third_party_versions(self, stage: Stage) -> dict[str, str]:
        """{distribution: version} of the third-party packages the stage's closure imports."""
        return distribution_versions(self.closure(stage).third_party)

    def _hash_code_path(self, rel: str) -> dict[str, str]:
        path = self.root / rel
        cache = self.store.stat_cache
        if path.is_file():
            return {Path(rel).as_posix(): cache.hash(path)}
        if not path.is_dir():
            raise PipelineError(f"pipeline.yaml: code path '{rel}' does not exist")
        found: dict[str, str] = {}
        for dirpath, dirnames, filenames in os.walk(path):
            dirnames[:] = sorted(d for d in dirnames if not d.startswith(".") and d != "__pycache__")
            for name in sorted(filenames):
                if name.startswith(".") or name.endswith((".pyc", ".pyo")):
                    continue
                full = os.path.join(dirpath, name)
                found[Path(os.path.relpath(full, self.root)).as_posix()] = cache.hash(full)
        return found

    def params(self, stage: Stage) -> dict:
        return restrict(self.stage_configs[stage.name], stage.params)

    def material(self, stage: Stage, inputs: dict[str, str]) -> dict:
        material = {
            "format": FORMAT_VERSION,
            "stage": stage.base,
            "variant": stage.variant,
            "run": stage.run,
            "outs": dict(stage.outs),
            "code": self.code_hashes(stage),
            "params": self.params(stage),
            "files": {k: (v["hash"] if v else None) for k, v in self.file_params(stage).items()},
            "seed": self.seed,
            "inputs": {dep: inputs[dep] for dep in stage.deps},
        }
        if self.strict_env:
            material["env"] = self.third_party_versions(stage)
        return material

    def cfg_view(self, stage: Stage) -> ConfigView:
        paths = list(stage.params) + ["seed"]
        data = restrict(self.stage_configs[stage.name], paths)
        return ConfigView(data, declared_tree(paths), stage.name, list(stage.params))

    def close(self) -> None:
        self.store.stat_cache.save()
        self.import_cache.save()


def key_of(material: dict) -> str:
    return sha256_json(material)


# ---- assessment (status, dry-run) --------------------------------------------------------
@dataclass
class Assessment:
    stage: str
    state: str  # fresh | stale | never-run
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
    for name in selected:
        stage = spec.stages[name]
        inputs: dict[str, str] = {}
        unknown: dict[str, str] = {}
        for dep in stage.deps:
            producer, out = split_dep(dep)
            upstream = results[producer]
            if upstream.state == "fresh" and producer not in force:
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


# ---- running -----------------------------------------------------------------------------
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

    def as_json(self) -> dict:
        return {"stage": self.stage, "status": self.status, "seconds": round(self.seconds, 3), "key": self.key}


class _StageLogFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        stage = record.name.removeprefix("singer.stage.")
        return f"[{stage}] {record.getMessage()}" + (f"\n{self.formatException(record.exc_info)}" if record.exc_info else "")


_stderr_handler: logging.Handler | None = None


def _stage_logger(name: str, log_file: Path) -> tuple[logging.Logger, logging.Handler]:
    global _stderr_handler
    parent = logging.getLogger("singer.stage")
    if _stderr_handler is None:
        _stderr_handler = logging.StreamHandler(sys.stderr)
        _stderr_handler.setFormatter(_StageLogFormatter())
        parent.addHandler(_stderr_handler)
        parent.setLevel(logging.INFO)
        parent.propagate = False
    logger = logging.getLogger(f"singer.stage.{name}")
    file_handler = logging.FileHandler(log_file, encoding="utf-8")
    file_handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    logger.addHandler(file_handler)
    return logger, file_handler


_ENGINE_DIRS = tuple(str(Path(p).resolve().parent) + os.sep for p in (__file__, sys.modules["singer.store"].__file__))


def _is_engine_module(module) -> bool:
    path = getattr(module, "__file__", None)
    return bool(path) and os.path.realpath(path).startswith(_ENGINE_DIRS)


def _forget_project_modules(resolver: Resolver) -> None:
    """Drop the project's modules (not the engine's) from `sys.modules`, so a stage imports the
    code as it is on disk now (a sweep member after an edit sees the edit) and its imports can
    be checked against its closure."""
    kept = [name for name, module in sys.modules.items() if resolver.is_local(name) and _is_engine_module(module)]
    keep = set(kept) | {prefix for name in kept for prefix in _package_prefixes(name)}
    for name in [n for n in sys.modules if resolver.is_local(n) and n not in keep and n != "__main__"]:
        del sys.modules[name]
        parent, _, child = name.rpartition(".")
        if parent in keep and parent in sys.modules:
            # `from singer import sim` reads the kept package's attribute first: drop it too,
            # or the stage would get the forgotten module back.
            sys.modules[parent].__dict__.pop(child, None)
    importlib.invalidate_caches()


def _package_prefixes(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


def _check_closure(stage: Stage, resolver: Resolver, loaded, closure_files) -> None:
    """Every project module the stage (or a worker) loaded must lie in its traced closure; a
    module reached some other way (`importlib.import_module` on a computed name) would leave
    the key incomplete, so the stage fails instead."""
    local = loaded_project_modules(resolver, loaded)
    elsewhere = {}
    for name, rel in local.items():
        path = getattr(sys.modules.get(name), "__file__", None)
        if path and os.path.realpath(path) != os.path.realpath(resolver.root / rel):
            elsewhere[name] = path
    if elsewhere:
        listed = ", ".join(f"{name} from {path}" for name, path in sorted(elsewhere.items()))
        raise PipelineError(
            f"stage '{stage.name}' ran project module(s) from outside the project: {listed}. The key hashes the "
            f"project's own files ({resolver.root}), so another copy on sys.path (an installed package of the same "
            f"name) would make it wrong: install the project itself (pip install -e .) or link the package in"
        )
    outside = {name: rel for name, rel in local.items() if rel not in closure_files}
    if outside:
        listed = ", ".join(f"{name} ({rel})" for name, rel in sorted(outside.items()))
        raise PipelineError(
            f"stage '{stage.name}' loaded project module(s) outside its traced code closure: {listed}. They were "
            f"imported by some means the import tracer cannot see (e.g. importlib.import_module on a computed name), so "
            f"the cache key would miss them: import them with a plain import statement, or list the files in the "
            f"stage's `code:` in pipeline.yaml"
        )


def _import_target(stage: Stage) -> Callable:
    module_name, func_name = stage.run.split(":", 1)
    try:
        module = importlib.import_module(module_name)
    except Exception as error:
        raise PipelineError(f"pipeline.yaml: stage '{stage.name}': run target '{stage.run}' does not import: {type(error).__name__}: {error}") from error
    fn = getattr(module, func_name, None)
    if not callable(fn):
        raise PipelineError(f"pipeline.yaml: stage '{stage.name}': run target '{stage.run}': module has no function '{func_name}'")
    return fn


def _jsonable(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    if hasattr(value, "item"):
        return value.item()
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON-able")


class Runner:
    """Runs stages of one Project, printing one line per stage."""

    def __init__(self, project: Project, echo: Callable[[str], None] | None = None, err: Callable[[str], None] | None = None,
                 publish: bool = True):
        self.project = project
        self.store = project.store
        self.echo = echo or (lambda line: print(line, flush=True))
        self.err = err or (lambda line: print(line, file=sys.stderr, flush=True))
        self.publish = publish  # copy outputs to `publish` folders (off for a scratch recomputation)

    def run(self, targets: list[str] | None = None, force: list[str] | None = None) -> list[StageResult]:
        spec = self.project.spec
        names = spec.resolve_targets(targets) if targets else list(spec.stages)
        forced = set(spec.resolve_targets(force)) if force else set()
        names = list(dict.fromkeys(names + sorted(forced)))
        order = spec.ancestors(names)
        if spec.skipped:
            self.echo("left out (engine.skip): " + ", ".join(
                n if why == "engine.skip" else f"{n} ({why})" for n, why in spec.skipped.items()))
        self.project.check_run_targets(order)  # a missing function fails before any stage runs
        self.store.root.mkdir(parents=True, exist_ok=True)
        self.store.clean_stale_staging()
        results: dict[str, StageResult] = {}
        if self.project.jobs > 1:
            try:
                return self._run_concurrently(order, forced, results)
            finally:
                self._close()
        try:
            for name in order:
                if any(r.out_of_space for r in results.values()):
                    results[name] = StageResult(name, "skipped", 0.0, None)
                    continue
                results[name] = self._one(spec.stages[name], results, name in forced)
                self._report(spec.stages[name], results[name])
        finally:
            self._close()
        return [results[n] for n in order]

    def _close(self) -> None:
        try:
            self.project.close()
        except OSError as error:  # the stat/import caches are only speed-ups (a full disk)
            self.err(f"singer: could not save the hash caches: {error}")
        from singer.pipeline.executor import shutdown_ray

        shutdown_ray()

    def _report(self, stage: Stage, result: StageResult) -> None:
        if self.publish and stage.publish and result.status in ("ran", "cached"):
            self._publish(stage, result)
        self.echo(f"{result.stage}  {result.status}  {result.seconds:.2f}s")
        if result.out_of_space:
            self.err(f"singer: stage '{result.stage}': {result.error}")
        elif result.error:
            self.err("\n".join("  " + l for l in result.error.rstrip().splitlines()))

    def _run_concurrently(self, order: list[str], forced: set[str], results: dict[str, StageResult]) -> list[StageResult]:
        """`engine.jobs` > 1: a stage whose inputs are ready and whose key is not cached runs
        in a child `singer run STAGE` process, up to `jobs` at a time, so independent stages
        (the two BC variants, the two DAgger variants) overlap. Each child computes the same
        key, takes the same lock and writes the same record as an in-process run, so results
        and the cache are the same as with jobs = 1; only the wall time changes.

        With the local executor at its default worker count, the children share the cores
        instead of each starting a pool as wide as the machine: the engine keeps each child's
        share in a file (`core_shares`, rewritten whenever a child starts or ends) and the
        child's `ctx.map` follows it (`SharedCoresExecutor`). Two stages at once on 2 cores
        then run one core each, and a stage left alone gets both."""
        import subprocess
        import tempfile

        from singer.pipeline.executor import CORE_SHARE_ENV, core_shares, write_core_share

        spec = self.project.spec
        pending = list(order)
        running: dict[str, tuple] = {}  # name -> (process, key, t0), in start order
        cores = self._shared_cores()
        share_dir = Path(tempfile.mkdtemp(prefix="singer-cores-")) if cores else None

        def rebalance(starting: str | None = None) -> None:
            if share_dir is not None:
                names = list(running) + ([starting] if starting else [])
                for stage_name, share in core_shares(cores, names).items():
                    write_core_share(share_dir / stage_name, share)

        try:
            while pending or running:
                progressed = False
                for name in list(pending):
                    stage = spec.stages[name]
                    if any(p not in results for p in stage.dep_stages):
                        continue
                    if any(results[p].status in ("failed", "skipped") for p in stage.dep_stages) or any(
                            r.out_of_space for r in results.values()):
                        results[name] = StageResult(name, "skipped", 0.0, None)
                        pending.remove(name)
                        self._report(stage, results[name])
                        progressed = True
                        continue
                    t0 = time.perf_counter()
                    inputs = {dep: results[split_dep(dep)[0]].outputs[split_dep(dep)[1]] for dep in stage.deps}
                    key = key_of(self.project.material(stage, inputs))
                    cached = None if name in forced else self._if_cached(stage, key, t0)
                    if cached is not None:
                        results[name] = cached
                        pending.remove(name)
                        self._report(stage, results[name])
                        progressed = True
                        continue
                    if len(running) >= self.project.jobs:
                        continue
                    # The child runs its stage in-process (engine.jobs=1; not in any key).
                    overrides = [o for o in self.project.overrides if not o.lstrip("+~").startswith("engine.jobs=")]
                    command = [sys.executable, "-m", "singer", "--project", str(self.project.root), "run", name,
                               *overrides, "++engine.jobs=1", "--json"] + (["--force", name] if name in forced else [])
                    from singer.pipeline.executor import _set_pdeathsig

                    env = None
                    if share_dir is not None:
                        rebalance(starting=name)  # its share is written before it can read it
                        env = {**os.environ, CORE_SHARE_ENV: str(share_dir / name)}
                    # The child dies with this run (SIGKILL on Linux), as pool workers do.
                    running[name] = (subprocess.Popen(command, stdout=subprocess.PIPE, text=True, env=env,
                                                      preexec_fn=_set_pdeathsig if sys.platform == "linux" else None),
                                     key, t0)
                    pending.remove(name)
                    progressed = True
                for name, (proc, key, t0) in list(running.items()):
                    if proc.poll() is None:
                        continue
                    out = proc.stdout.read()
                    proc.stdout.close()
                    del running[name]
                    rebalance()
                    results[name] = self._child_result(spec.stages[name], key, t0, proc.returncode, out)
                    self._report(spec.stages[name], results[name])
                    progressed = True
                if not progressed:
                    time.sleep(0.05)
        except BaseException:
            for proc, _, _ in running.values():
                proc.terminate()
            for proc, _, _ in running.values():
                proc.wait()
            raise
        finally:
            if share_dir is not None:
                shutil.rmtree(share_dir, ignore_errors=True)
        return [results[n] for n in order]

    def _shared_cores(self) -> int | None:
        """The cores concurrent children share, or None where the user fixed the worker count
        or the executor is not local (a Ray cluster schedules its own CPUs)."""
        cfg = self.project.executor_config
        if cfg.get("kind", "local") != "local" or cfg.get("workers") is not None:
            return None
        return host.available_cores()

    def _child_result(self, stage: Stage, key: str, t0: float, returncode: int, stdout: str) -> StageResult:
        wall = time.perf_counter() - t0
        try:
            rows = {r["stage"]: r for r in json.loads(stdout or "[]")}
        except ValueError:
            rows = {}
        row = rows.get(stage.name)
        record = self.store.read_record(key)
        if row is not None and row.get("key") != key:
            return StageResult(stage.name, "failed", wall, key, error=f"the child run computed key {row.get('key')}, "
                               f"this run {key}: the project changed while it ran")
        if row is not None and row["status"] in ("ran", "cached") and self.store.record_complete(record):
            outputs = {n: o["hash"] for n, o in record["outputs"].items()}
            return StageResult(stage.name, row["status"], wall, key, outputs)
        error = (record or {}).get("error") or {}
        text = f"{error.get('type')}: {error.get('message')}" if error.get("bad_input") else error.get("traceback")
        return StageResult(stage.name, "failed", wall, key,
                           error=text or f"`singer run {stage.name}` exited {returncode}",
                           bad_input=bool(error.get("bad_input")) or returncode == 2)

    def _one(self, stage: Stage, results: dict[str, StageResult], forced: bool) -> StageResult:
        t0 = time.perf_counter()
        blocked = [p for p in stage.dep_stages if results[p].status in ("failed", "skipped")]
        if blocked:
            return StageResult(stage.name, "skipped", 0.0, None)
        inputs = {dep: results[split_dep(dep)[0]].outputs[split_dep(dep)[1]] for dep in stage.deps}
        input_keys = {dep: results[split_dep(dep)[0]].key for dep in stage.deps}
        material = self.project.material(stage, inputs)
        key = key_of(material)
        cached = None if forced else self._if_cached(stage, key, t0)
        if cached is not None:
            return cached
        lock = self.store.lock(key)
        if not lock.acquire(blocking=False):
            self.err(f"[{stage.name}] waiting for another run computing key {key[:12]}")
            lock.acquire()
        try:
            cached = None if forced else self._if_cached(stage, key, t0)
            if cached is not None:
                return cached
            return self._execute(stage, key, material, inputs, input_keys, t0)
        finally:
            lock.release()

    def _publish(self, stage: Stage, result: StageResult) -> None:
        """Copy the stage's outputs to its `publish` folder, so that folder always shows this
        run's outputs, also when they came from the cache. Each file is replaced atomically."""
        publish_copies(self.project.root / stage.publish,
                       {file_name: self.store.object_path(result.outputs[name]) for name, file_name in stage.outs.items()})

    def _if_cached(self, stage: Stage, key: str, t0: float) -> StageResult | None:
        """The cached result when `key` has a complete run (its ref is moved to it), else None."""
        record = self.store.read_record(key)
        if not self.store.record_complete(record):
            return None
        self.store.update_ref(stage.name, key, _now())
        return self._cached(stage, key, record, t0)

    def _cached(self, stage: Stage, key: str, record: dict, t0: float) -> StageResult:
        outputs = {n: o["hash"] for n, o in record["outputs"].items()}
        return StageResult(stage.name, "cached", time.perf_counter() - t0, key, outputs)

    def _execute(self, stage, key, material, inputs, input_keys, t0) -> StageResult:
        project, store = self.project, self.store
        workdir = store.new_staging_dir(f"stage-{key[:12]}")
        log_file = workdir.parent / f"{workdir.name}.log"
        logger, file_handler = _stage_logger(stage.name, log_file)
        started = _now()
        error_text = None
        bad_input = False
        error_info = None
        stage_error: BaseException | None = None
        outputs: dict[str, dict] = {}
        ctx = None
        from singer.pipeline.context import StageContext
        from singer.pipeline.executor import make_executor

        def executor_factory():
            return make_executor(project.executor_config, project.root)

        try:
            _forget_project_modules(project.resolver)
            modules_before = set(sys.modules)
            fn = _import_target(stage)
            input_files = {}
            for dep in stage.deps:
                producer, out = split_dep(dep)
                input_files[dep] = project.spec.stages[producer].outs[out]
            workers_cfg = project.executor_config.get("workers")
            workers = workers_cfg if isinstance(workers_cfg, int) and workers_cfg > 0 else host.available_cores()
            ctx = StageContext(
                stage=stage, key=key, cfg=project.cfg_view(stage), seed=project.seed, store=store,
                inputs=inputs, input_files=input_files, workdir=workdir,
                executor_factory=executor_factory, workers=workers, log=logger,
                project_dir=project.root,
            )
            fn(ctx)
            ctx.close()
            _check_closure(stage, project.resolver, (set(sys.modules) - modules_before) | ctx.loaded_modules,
                           material["code"])
            for name, file_name in stage.outs.items():
                path = ctx.output_path(name)
                if not path.is_file():
                    raise PipelineError(f"stage '{stage.name}' did not write its output '{name}' ({file_name})")
            summary = json.loads(json.dumps(ctx.summary, default=_jsonable, allow_nan=False))
            for name, file_name in stage.outs.items():
                digest, size = store.put_file(ctx.output_path(name))
                outputs[name] = {"hash": digest, "size": size, "file": file_name}
        except BaseException as error:  # noqa: BLE001 - a stage may raise anything; record it
            if ctx is not None:
                try:
                    ctx.close()
                except Exception:
                    pass
            if isinstance(error, KeyboardInterrupt):
                self._finish_log(logger, file_handler)
                for leftover in (workdir, log_file, workdir.parent / f"{workdir.name}.in"):
                    remove_tree(leftover)
                raise
            stage_error = error
            bad_input = is_bad_input(error)
            tb = "".join(traceback.format_exception(error))
            error_info = {"type": type(error).__name__, "message": str(error), "traceback": tb, "bad_input": bad_input}
            error_text = f"{type(error).__name__}: {error}" if bad_input else tb
            summary = dict(ctx.summary) if ctx is not None else {}
            try:
                summary = json.loads(json.dumps(summary, default=_jsonable))
            except (TypeError, ValueError):
                summary = {}
            outputs = {}
        wall = time.perf_counter() - t0
        self._finish_log(logger, file_handler)
        out_of_space = error_info is not None and _out_of_space(stage_error)
        if out_of_space:
            remove_tree(workdir)  # free what the stage wrote before trying to record the failure
        try:
            log_hash = store.put_file(log_file)[0] if log_file.exists() else None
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
                "substeps": list(dict.fromkeys(ctx.substeps_used)) if ctx is not None else [],
            }
            if error_info:
                record["error"] = error_info
            store.write_record(key, record)
            if error_info:
                store.mark_ref_failed(stage.name, key, record["ended"])
            else:
                store.update_ref(stage.name, key, record["ended"])
        except OSError as error:
            if not _out_of_space(error):
                raise
            stage_error, out_of_space, outputs = error, True, {}
        finally:
            # Staging never outlives the attempt: a failed or full-disk run leaves nothing behind.
            for leftover in (workdir, log_file, workdir.parent / f"{workdir.name}.in"):
                remove_tree(leftover)
        if out_of_space:
            where = getattr(stage_error, "filename", None) or store.staging
            line = (f"no space left on device writing {where} ({_free_space(store.root)} free in {store.root}); "
                    f"free some space and rerun: finished stages stay cached")
            return StageResult(stage.name, "failed", wall, key, error=line, out_of_space=True)
        if error_info:
            return StageResult(stage.name, "failed", wall, key, error=error_text, bad_input=bad_input)
        return StageResult(stage.name, "ran", wall, key, {n: o["hash"] for n, o in outputs.items()})

    @staticmethod
    def _finish_log(logger: logging.Logger, handler: logging.Handler) -> None:
        logger.removeHandler(handler)
        handler.close()


def publish_copies(dest: Path, files: dict[str, Path]) -> None:
    """Copy each source to dest/name, each replaced atomically (a reader never sees half a file)."""
    dest.mkdir(parents=True, exist_ok=True)
    for file_name, source in files.items():
        partial = dest / f".{file_name}.{os.getpid()}.partial"
        shutil.copyfile(source, partial)
        os.replace(partial, dest / file_name)


def _out_of_space(error: BaseException | None) -> bool:
    import errno

    # Writers wrap it: pyarrow and numpy raise an OSError without errno, torch and
    # safetensors other types with the C message, a stage may raise `X from OSError`.
    seen = 0
    while error is not None and seen < 8:
        if isinstance(error, OSError) and error.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        if "No space left on device" in str(error) or "StorageFull" in str(error):
            return True
        error = error.__cause__ or error.__context__
        seen += 1
    return False


def _free_space(path: Path) -> str:
    try:
        free = shutil.disk_usage(path).free
    except OSError:
        return "unknown"
    return f"{free / 2**20:.1f} MiB"


def exit_code(results: list[StageResult]) -> int:
    """0 all good; 2 when a failure was bad input (it takes precedence); 1 another failure."""
    failed = [r for r in results if r.status == "failed"]
    if any(r.bad_input for r in failed):
        return 2
    return 1 if failed else 0


def run_pipeline(project_dir: str | os.PathLike, targets: list[str] | None = None, overrides: list[str] | None = None,
                 force: list[str] | None = None, echo=None, err=None) -> list[StageResult]:
    """In-process API: compose, run, return per-stage results (used by tests and `singer run`)."""
    project = Project(project_dir, overrides or [])
    return Runner(project, echo=echo or (lambda line: None), err=err or (lambda line: None)).run(targets, force)
