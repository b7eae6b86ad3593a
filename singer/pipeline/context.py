"""The stage context: the one argument a stage function `fn(ctx)` receives.

    ctx.cfg        read-only view of the composed config restricted to the stage's declared
                   `params:` (dotted paths) plus `seed`. `ctx.cfg.bc.epochs`,
                   `ctx.cfg["bc"]["epochs"]`, `ctx.cfg.bc.get("lr", 1e-3)`, `ctx.cfg.to_dict()`.
                   Nested mappings are views, lists come back as tuples. Reading an undeclared
                   key raises `UndeclaredParamError` (a KeyError and an AttributeError) naming
                   the key; declare it in the stage's `params:`. This is why the cache cannot
                   go stale on a config value: everything a stage can read is in its key.
                   Keys named like methods (`items`, `keys`, `get`, `values`) need `cfg["..."]`.
    ctx.seed       int, the run's `seed`.
    ctx.stage      stage name ("bc"); ctx.variant: the variant ("plain") or None.
    ctx.name       "bc@plain" (stage@variant, or the stage alone).
    ctx.key        hex key of this stage run.
    ctx.workers    the executor's worker count (1 = inline).
    ctx.project_dir  Path of the project directory (for files a stage publishes outside the
                   store, e.g. a copy of the latest report; never read inputs from it: those
                   would not be in the key).
    ctx.input("stage.out") -> Path
                   a read-only file holding that input (under its declared file name). Accepts
                   the dep as written in pipeline.yaml (`${variant}` included) or resolved
                   (`bc@plain.weights`). Only declared deps: anything else is a PipelineError.
    ctx.output("name") -> Path
                   where to write a declared output (a staging path inside the store). After
                   the stage returns every declared output must exist; each is hashed and moved
                   into objects/. A missing output fails the stage; nothing is stored then.
    ctx.map(fn, items, desc=None) -> list
                   fn(item) for each item, results in item order, through the configured
                   executor (inline when workers == 1, a spawn process pool, or Ray). `fn` must
                   be a module-level function; items and results must pickle.
    ctx.substep(name, identity, compute) -> Path
                   the sub-step cache (below).
    ctx.progress(iterable, total=None, desc=None)
                   a tqdm bar on a terminal; occasional log lines otherwise.
    ctx.log        a logging.Logger named "singer.stage.<name>" (stderr, and kept with the run
                   record).
    ctx.summary    a dict the stage fills with JSON-able metrics; stored in the run record and
                   shown by `singer show STAGE` and `singer lineage`.

The return value of the stage function is ignored.

Sub-step cache
--------------
`ctx.substep(name, identity, compute)` stores a piece of a stage's work (a DAgger round, a
batch of expert branches) so that a rerun after an interruption, a crash or a SIGKILL reuses
the finished pieces:

* key = sha256(canonical JSON of {"stage_key": ctx.key, "name": name, "identity": identity});
  `identity` is any JSON-able value (dict, list, str) that, together with the stage key, fully
  determines the piece's result: e.g. `{"round": 3}` or `{"branches": [0, 40]}`. Because the
  stage key covers code, params, seed and inputs, a change to any of them starts afresh.
  When a piece depends on an earlier piece's result, pass that result's hash (or the earlier
  identity) in `identity`.
* if a finished sub-step with that key exists, its read-only folder is returned and `compute`
  is not called;
* otherwise `compute(tmpdir)` is called with an empty folder in the store's staging area; it
  writes any files (subfolders allowed). Afterwards the files are hashed into objects/, a
  record is written to `artifacts/substeps/<key>.json`, and a read-only materialized folder
  `artifacts/substeps/<key>/` is returned. The record is written last, so a crash inside (or
  after) `compute` leaves nothing that a rerun would mistake for a finished piece.
* a per-key lock makes two concurrent runs wait for each other instead of computing a piece
  twice.

Typical use::

    def run(ctx):
        policy = None
        for r in range(ctx.cfg.dagger.rounds):
            folder = ctx.substep("round", {"round": r}, lambda out: do_round(r, out))
            policy = folder / "policy.safetensors"
        shutil.copyfile(policy, ctx.output("weights"))
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any, Callable, Iterable

from singer.pipeline.config import ConfigView
from singer.pipeline.errors import PipelineError
from singer.pipeline.executor import Executor
from singer.pipeline.progress import progress as _progress
from singer.store import Store, canonical_json, sha256_json
from singer.store.fsutil import remove_tree


class StageContext:
    def __init__(
        self,
        *,
        stage,  # singer.pipeline.spec.Stage
        key: str,
        cfg: ConfigView,
        seed: int,
        store: Store,
        inputs: dict[str, str],  # resolved dep -> object hash
        input_files: dict[str, str],  # resolved dep -> file name
        workdir: Path,
        executor_factory: Callable[[], Executor],
        workers: int,
        log: logging.Logger,
        project_dir: Path,
    ):
        self.cfg = cfg
        self.seed = seed
        self.stage = stage.base
        self.variant = stage.variant
        self.name = stage.name
        self.key = key
        self.workers = workers
        self.project_dir = Path(project_dir)
        self.log = log
        self.summary: dict[str, Any] = {}
        self._spec = stage
        self._store = store
        self._inputs = inputs
        self._input_files = input_files
        # Outputs are written straight into `workdir`; inputs are linked into a sibling folder
        # only when asked for (each folder costs an rmdir later, which is slow on some disks).
        self._out_dir = workdir
        self._in_dir = workdir.parent / f"{workdir.name}.in"
        names = [input_files[d] for d in stage.deps]
        self._input_rel = {
            dep: (input_files[dep] if names.count(input_files[dep]) == 1 else f"{dep}/{input_files[dep]}")
            for dep in stage.deps
        }
        self._executor_factory = executor_factory
        self._executor: Executor | None = None
        self.substeps_used: list[str] = []
        self.loaded_modules: set[str] = set()  # modules ctx.map workers loaded (closure check)

    # ---- files ---------------------------------------------------------------------------
    def _resolve(self, dep: str) -> str:
        resolved = self._spec.dep_templates.get(dep, dep)
        if self.variant and "${variant}" in resolved:
            resolved = resolved.replace("${variant}", self.variant)
        return resolved

    def has_input(self, dep: str) -> bool:
        """Whether this run has input `dep`: false for an optional dep (`optional_deps`) whose stage was
        left out (`engine.skip`); asking about a dep the stage never declared is an error."""
        resolved = self._resolve(dep)
        if resolved in self._inputs:
            return True
        if resolved in self._spec.declared:
            return False
        raise PipelineError(
            f"stage '{self.name}' asked whether it has input '{dep}', which is not in its `deps:` in "
            f"pipeline.yaml (declared: {', '.join(self._spec.deps) or 'none'})"
        )

    def input(self, dep: str) -> Path:
        resolved = self._resolve(dep)
        if resolved not in self._inputs:
            raise PipelineError(
                f"stage '{self.name}' asked for input '{dep}', which is not in its `deps:` in "
                f"pipeline.yaml (declared: {', '.join(self._spec.deps) or 'none'})"
            )
        path = self._in_dir / self._input_rel[resolved]
        if not path.exists():
            self._store.materialize(self._inputs[resolved], path)
        return path

    def has_output(self, name: str) -> bool:
        """Whether this stage (variant) declares output `name`: a variant may add outputs of its own."""
        return name in self._spec.outs

    def output(self, name: str) -> Path:
        if name not in self._spec.outs:
            raise PipelineError(
                f"stage '{self.name}' asked for output '{name}', which is not in its `outs:` in "
                f"pipeline.yaml (declared: {', '.join(self._spec.outs) or 'none'})"
            )
        return self._out_dir / self._spec.outs[name]

    def output_path(self, name: str) -> Path:
        """Where output `name` is written (for the engine's commit step)."""
        return self._out_dir / self._spec.outs[name]

    # ---- work ----------------------------------------------------------------------------
    def map(self, fn: Callable, items: Iterable, desc: str | None = None) -> list:
        items = list(items)
        if self._executor is None:
            self._executor = self._executor_factory()
        try:
            return self._executor.map(fn, items, desc=desc or getattr(fn, "__name__", "map"), log=self.log)
        finally:
            self.loaded_modules |= self._executor.loaded_modules

    def progress(self, iterable: Iterable, total: int | None = None, desc: str | None = None):
        return _progress(iterable, total=total, desc=desc, log=self.log)

    def substep(self, name: str, identity: Any, compute: Callable[[Path], None]) -> Path:
        if not isinstance(name, str) or not name:
            raise PipelineError(f"stage '{self.name}': ctx.substep name must be a non-empty string")
        try:
            identity_json = canonical_json(identity)
        except (TypeError, ValueError) as error:
            raise PipelineError(f"stage '{self.name}': ctx.substep identity must be JSON-able ({error})") from None
        key = sha256_json({"stage_key": self.key, "name": name, "identity": identity})
        self.substeps_used.append(key)
        found = self._store.substep_lookup(key)
        if found is not None:
            self.log.info("sub-step %s %s: cached", name, identity_json[:80])
            return found
        with self._store.lock(key):
            found = self._store.substep_lookup(key)
            if found is not None:
                return found
            tmp = self._store.new_staging_dir(f"substep-{key[:12]}")
            try:
                compute(tmp)
                meta = {"name": name, "identity": identity, "stage": self.name, "stage_key": self.key}
                result = self._store.substep_commit(key, tmp, meta)
            finally:
                remove_tree(tmp)
            self.log.info("sub-step %s %s: done", name, identity_json[:80])
            return result

    def close(self) -> None:
        if self._executor is not None:
            self._executor.close()
            self._executor = None

    def remove_inputs(self) -> None:
        remove_tree(self._in_dir)
