"""The pipeline engine: pipeline.yaml + Hydra config -> cached, recorded stage runs.

Public API:
    Project(root, overrides=(), store=None)   a composed project (spec, config, store)
    Runner(project).run(targets=None, force=None) -> [StageResult]
    run_pipeline(project_dir, targets, overrides, force) -> [StageResult]
    assess(project, names=None) -> [Assessment]   fresh / stale / never-run and why
    StageContext                               the `ctx` a stage receives (see .context)
    PipelineError, UndeclaredParamError        errors (see .errors)

Knows nothing about drones; imports no heavy library at import time.
"""

from singer.pipeline.errors import PipelineError, UndeclaredParamError, is_bad_input

__all__ = ["PipelineError", "UndeclaredParamError", "is_bad_input"]
