"""One stage run in this process: from a key that is not cached to its stored outputs and record.

`execute_stage` stages a work folder and a log, forgets the project's modules and imports the
stage's `run` function, calls it with a `StageContext`, checks the modules it loaded against
its closure, stores its outputs and writes the run record (also for a failure). Staging never
outlives the attempt; a full disk becomes one line naming the stage and the path.
"""

from __future__ import annotations

import json
import logging
import shutil
import sys
import time
import traceback
from pathlib import Path

from singer.pipeline import host
from singer.pipeline.errors import PipelineError, is_bad_input
from singer.pipeline.modules import _check_closure, _forget_project_modules, _import_target
from singer.pipeline.records import StageResult, _jsonable, _now, run_record
from singer.pipeline.spec import split_dep
from singer.store.fsutil import remove_tree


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


def _finish_log(logger: logging.Logger, handler: logging.Handler) -> None:
    logger.removeHandler(handler)
    handler.close()


def execute_stage(runner, stage, key, material, inputs, input_keys, t0) -> StageResult:
    """Run `stage` (its lock held by the caller) and record the attempt under `key`."""
    project, store = runner.project, runner.store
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
            _finish_log(logger, file_handler)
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
    _finish_log(logger, file_handler)
    out_of_space = error_info is not None and _out_of_space(stage_error)
    if out_of_space:
        remove_tree(workdir)  # free what the stage wrote before trying to record the failure
    try:
        log_hash = store.put_file(log_file)[0] if log_file.exists() else None
        record = run_record(project, stage, key=key, material=material, error_info=error_info, outputs=outputs,
                            inputs=inputs, input_keys=input_keys, started=started, wall=wall, summary=summary,
                            log_hash=log_hash,
                            substeps=list(dict.fromkeys(ctx.substeps_used)) if ctx is not None else [])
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
