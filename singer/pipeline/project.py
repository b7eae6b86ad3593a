"""A composed project and its stage keys.

`Project` loads pipeline.yaml and composes the Hydra config (once, and once more per variant
with overrides), checks it against the schema, and builds each stage's key *material*: the
sha256 of its canonical JSON is the key (`key_of`)::

    {"format": FORMAT_VERSION, "stage": base name, "variant": variant or null,
     "run": "module:function", "outs": {name: file}, "code": {relpath: sha256},
     "params": {restricted config}, "files": {dotted key: content hash}, "seed": int,
     "inputs": {"stage.out": object sha256}}   (+ "env" with engine.strict_env)

Inputs enter by content hash, so when an upstream stage re-runs and produces the same bytes
its dependents keep their keys (early cutoff). The executor settings are not in the key:
results must not depend on where they were computed.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

from singer.pipeline.closure import Closure, ImportCache, Resolver, distribution_versions, trace
from singer.pipeline.config import ConfigView, compose_config, declared_tree, get_path, hydra_value, restrict
from singer.pipeline.errors import PipelineError
from singer.pipeline.modules import _activate_project
from singer.pipeline.schema import load_schema, validate_config
from singer.pipeline.spec import PipelineSpec, Stage, load_spec
from singer.store import Store, sha256_json

FORMAT_VERSION = 2  # 2: traced code closures and file-valued params enter the key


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
        self._resolved: dict[tuple[str, str], Any] = {}
        self.config = compose_config(self.conf_dir, self.overrides, cache)
        # Typed config: every composed config is checked before anything runs (exit 2).
        schema = load_schema(self.spec.schema) if self.spec.schema else None
        if schema is not None:
            validate_config(self.config, schema)
        self.config = self._resolve_machine_settings(self.config)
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
                    cfg = self._resolve_machine_settings(cfg)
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
        store_cfg = self.config.get("store") or {}
        if isinstance(store_cfg, dict) and store_cfg.get("remote"):
            from singer.store.remote import RemoteError, parse_url

            try:
                parse_url(store_cfg["remote"])  # a malformed remote is bad input for every command
            except RemoteError as error:
                raise PipelineError(str(error)) from None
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

    def _resolve_machine_settings(self, cfg: dict) -> dict:
        """`cfg` with pipeline.yaml's `resolve:` applied: each listed setting replaced by what it
        means on this machine, before any key is built (the composed config is not changed in
        place: it may be the compose cache's)."""
        for dotted, target in self.spec.resolve.items():
            try:
                value = get_path(cfg, dotted)
            except KeyError:
                continue  # a config group without that setting (perception=clipseg trains no segmenter)
            memo = (dotted, repr(value))
            if memo not in self._resolved:
                module, _, name = target.partition(":")
                try:
                    import importlib

                    fn = getattr(importlib.import_module(module), name)
                    self._resolved[memo] = fn(value)
                except Exception as error:  # a bad setting or a broken resolver is bad input, exit 2
                    raise PipelineError(f"config: {dotted} = {value!r}: {target}: {type(error).__name__}: {error}") from None
            cfg = _set_path(cfg, dotted.split("."), self._resolved[memo])
        return cfg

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
        """{dotted key: {"path", "hash"}} for the stage's `files:` (None where the value is null).
        An entry ending in `?` is optional: a config without that key leaves it out entirely,
        so adding an optional file to a stage does not change the keys of the configs without it."""
        cfg = self.stage_configs[stage.name]
        out: dict[str, dict | None] = {}
        for entry in stage.files:
            dotted = entry[:-1] if entry.endswith("?") else entry
            try:
                value = get_path(cfg, dotted)
            except KeyError:
                if entry.endswith("?"):
                    continue
                raise PipelineError(f"stage '{stage.name}' lists {dotted} in `files:`, but the config has no such key "
                                    f"(end the entry with ? if the file is optional)") from None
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


def _set_path(node: dict, parts: list[str], value: Any) -> dict:
    """A copy of `node` with the value at `parts` replaced (copies along the path only)."""
    out = dict(node)
    out[parts[0]] = value if len(parts) == 1 else _set_path(node[parts[0]], parts[1:], value)
    return out


def key_of(material: dict) -> str:
    return sha256_json(material)
