"""Scheduling a run: which stages, in what order, cached or executed, and what is printed.

`Runner.run` resolves the targets, checks every run target before the first stage, then walks
the stages in topological order: a stage whose key has a complete record is cached (its ref
moves to it), else it runs under the key's lock (`execute.execute_stage`), or, with
`engine.jobs` > 1, in a child process (`jobs.run_concurrently`). A failed stage skips its
dependents; a full disk skips the rest. `run_pipeline` is the in-process API.
"""

from __future__ import annotations

import os
import sys
import time
from typing import Callable

from singer.pipeline.execute import execute_stage
from singer.pipeline.jobs import child_result, run_concurrently, shared_cores
from singer.pipeline.project import Project, key_of
from singer.pipeline.records import StageResult, _now, publish_copies
from singer.pipeline.spec import Stage, split_dep


class Runner:
    """Runs stages of one Project, printing one line per stage."""

    def __init__(self, project: Project, echo: Callable[[str], None] | None = None, err: Callable[[str], None] | None = None,
                 publish: bool = True, remote: bool = True):
        self.project = project
        self.store = project.store
        self.echo = echo or (lambda line: print(line, flush=True))
        self.err = err or (lambda line: print(line, file=sys.stderr, flush=True))
        self.publish = publish  # copy outputs to `publish` folders (off for a scratch recomputation)
        from singer.pipeline.remote_cache import RemoteCache

        # `remote`: off for a scratch recomputation (reproduce), which must compute, not download
        self.remote = RemoteCache.for_project(project, err=self.err) if remote else None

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
        if self.remote is not None:
            self.remote.start()  # a remote that store.push needs must answer before any stage runs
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
        status = result.status + (f" ({result.source})" if result.source != "local" else "")
        self.echo(f"{result.stage}  {status}  {result.seconds:.2f}s")
        if result.out_of_space:
            self.err(f"singer: stage '{result.stage}': {result.error}")
        elif result.error:
            self.err("\n".join("  " + l for l in result.error.rstrip().splitlines()))

    def _run_concurrently(self, order: list[str], forced: set[str], results: dict[str, StageResult]) -> list[StageResult]:
        """`engine.jobs` > 1: ready stages in child processes, sharing the cores (see `jobs`)."""
        return run_concurrently(self, order, forced, results)

    def _shared_cores(self) -> int | None:
        return shared_cores(self.project)

    def _child_result(self, stage: Stage, key: str, t0: float, returncode: int, stdout: str) -> StageResult:
        return child_result(self.store, stage, key, t0, returncode, stdout)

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
            cached = None if forced else self._if_cached(stage, key, t0, fetch=True)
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

    def _if_cached(self, stage: Stage, key: str, t0: float, fetch: bool = False) -> StageResult | None:
        """The cached result when `key` has a complete run (its ref is moved to it), else None.
        With `fetch` (the caller holds the key's lock) a complete remote record is downloaded."""
        record = self.store.read_record(key)
        source = "local"
        if not self.store.record_complete(record):
            record = self.remote.fetch(self.store, key) if fetch and self.remote is not None else None
            if record is None:
                return None
            source = "remote"
        self.store.update_ref(stage.name, key, _now())
        result = self._cached(stage, key, record, t0)
        result.source = source
        return result

    def _cached(self, stage: Stage, key: str, record: dict, t0: float) -> StageResult:
        outputs = {n: o["hash"] for n, o in record["outputs"].items()}
        return StageResult(stage.name, "cached", time.perf_counter() - t0, key, outputs)

    def _execute(self, stage, key, material, inputs, input_keys, t0) -> StageResult:
        result = execute_stage(self, stage, key, material, inputs, input_keys, t0)
        if result.status == "ran" and self.remote is not None:
            self.remote.push(self.store, stage.name, key)  # store.push = on_success: blobs, then the record
        return result


def run_pipeline(project_dir: str | os.PathLike, targets: list[str] | None = None, overrides: list[str] | None = None,
                 force: list[str] | None = None, echo=None, err=None) -> list[StageResult]:
    """In-process API: compose, run, return per-stage results (used by tests and `singer run`)."""
    project = Project(project_dir, overrides or [])
    return Runner(project, echo=echo or (lambda line: None), err=err or (lambda line: None)).run(targets, force)
