"""The engine: load a project, compute stage keys, run what is not cached, record runs.

This module is the import point; the code lives in one module per job:

    project.py     Project (spec + composed config), key material, key_of, FORMAT_VERSION
    assessment.py  assess, Assessment, diff_reasons, environment_drift (status, dry runs)
    runner.py      Runner (order, cache hits, locks, what is printed), run_pipeline
    jobs.py        engine.jobs > 1: stages in child processes sharing the cores
    execute.py     one stage run in this process, up to its stored outputs and record
    modules.py     sys.path and sys.modules: the project purge and the closure check
    records.py     run records, environment(), StageResult, exit_code, publish_copies

Every name other modules and tests import from here is re-exported below. A test that
patches a function must patch it in the module that looks it up (a class, such as `Runner`,
is the same object here and there).
"""

from __future__ import annotations

from singer.pipeline.assessment import (
    Assessment, _flatten, _installed_version, _mapping_changes, _short, assess, diff_reasons, environment_drift,
)
from singer.pipeline.execute import _free_space, _out_of_space, _stage_logger, _StageLogFormatter, execute_stage
from singer.pipeline.jobs import child_result, run_concurrently, shared_cores
from singer.pipeline.modules import (
    _ENGINE_DIRS, _activate_project, _check_closure, _forget_project_modules, _import_target, _is_engine_module,
    _package_prefixes,
)
from singer.pipeline.project import _BARE, FORMAT_VERSION, Project, _override_text, key_of
from singer.pipeline.records import (
    _PACKAGES, StageResult, _jsonable, _now, environment, exit_code, publish_copies, run_record,
)
from singer.pipeline.runner import Runner, run_pipeline

__all__ = [
    "FORMAT_VERSION", "Project", "key_of",
    "Assessment", "assess", "diff_reasons", "environment_drift",
    "Runner", "run_pipeline", "StageResult", "exit_code",
    "execute_stage", "run_concurrently", "shared_cores", "child_result",
    "environment", "run_record", "publish_copies",
    # private, imported by the CLI, studies, lineage and tests
    "_now", "_flatten", "_override_text", "_ENGINE_DIRS", "_is_engine_module",
    "_BARE", "_PACKAGES", "_activate_project", "_check_closure", "_forget_project_modules", "_import_target",
    "_package_prefixes", "_installed_version", "_mapping_changes", "_short", "_jsonable", "_out_of_space",
    "_free_space", "_stage_logger", "_StageLogFormatter",
]
