"""Errors of the deployment runtime: `ValueError`s with `exit_code = 2`, as the library's others."""

from __future__ import annotations


class PilotError(ValueError):
    """An exported pilot folder, or an input to it, is unusable (a missing file, a manifest of
    another format, an image of the wrong size)."""

    exit_code = 2


class PilotIntegrityError(PilotError):
    """A file of the pilot folder does not have the sha256 its manifest names: it was
    changed, truncated or swapped after the export."""


class UnknownQueryError(PilotError):
    """A query with no shipped embedding: the text encoder is not part of the export."""
