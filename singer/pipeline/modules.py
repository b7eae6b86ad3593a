"""What the engine does to `sys.path` and `sys.modules` around a stage run.

A project's directory goes first on `sys.path` (`_activate_project`). Before a stage runs its
project modules are forgotten, except the engine's own (`_ENGINE_DIRS`: this folder and
`singer/store`, so every engine file is kept wherever it was split), so the stage imports the
code as it is on disk now. After the stage, `_check_closure` checks that every project module
it loaded lies in its traced closure (else the key would miss it). `_import_target` imports
the stage's `run` function.
"""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path
from typing import Callable

import singer.store
from singer.pipeline.closure import Resolver, loaded_project_modules
from singer.pipeline.errors import PipelineError
from singer.pipeline.spec import Stage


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


# Folders, not file names: every module of the engine lives in one of the two.
_ENGINE_DIRS = tuple(str(Path(p).resolve().parent) + os.sep for p in (__file__, singer.store.__file__))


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
    # The engine's own modules (this folder, singer/store) are not stage code: an executor may
    # load one while the stage runs (the Ray executor's input shipping), and no key hashes them.
    local = {name: rel for name, rel in loaded_project_modules(resolver, loaded).items()
             if not _is_engine_module(sys.modules.get(name))}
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
