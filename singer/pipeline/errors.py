"""Errors of the pipeline engine.

`PipelineError` is bad input to the engine (pipeline.yaml, config, overrides, CLI targets):
the CLI exits 2 with its message. `UndeclaredParamError` is raised when a stage reads a config
key it did not declare in `params:`. A stage exception whose class is a `ValueError` with a
class attribute `exit_code = 2` is bad input too (`is_bad_input`), so `singer run` exits 2.
"""

from __future__ import annotations


class PipelineError(Exception):
    """pipeline.yaml, the config, an override or a target is wrong; exit code 2."""

    exit_code = 2


class UndeclaredParamError(KeyError, AttributeError):
    """A stage read a config key outside its declared `params:`."""

    def __init__(self, stage: str, key: str, declared: list[str]):
        self.stage = stage
        self.key = key
        self.declared = list(declared)
        message = (
            f"stage '{stage}' read config key '{key}', which it did not declare: add '{key}' "
            f"(or a parent of it) to the stage's `params:` in pipeline.yaml "
            f"(declared: {', '.join(self.declared) or 'none'})"
        )
        super().__init__(message)
        self.message = message

    def __str__(self) -> str:  # KeyError would otherwise repr() the message
        return self.message


class StageFailed(Exception):
    """Raised inside the engine to carry a stage's failure to the summary."""


def is_bad_input(error: BaseException) -> bool:
    """True for the exceptions that make `singer run` exit 2 instead of 1."""
    if isinstance(error, PipelineError):
        return True
    return isinstance(error, ValueError) and getattr(type(error), "exit_code", None) == 2
