"""Errors of the perception library."""

from __future__ import annotations


class PerceptionConfigError(ValueError):
    """Perception is configured wrongly (backend name, weights path, input shapes).

    A `ValueError` with `exit_code = 2`, so `singer run` reports it as bad input.
    """

    exit_code = 2
