"""A scratch copy of a project, so a test or a benchmark runs its real pipeline without
touching the checkout (its store, and folders that stages `publish` into)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path


def scratch_project(project: str | os.PathLike, dest: str | os.PathLike, *, copy: tuple[str, ...],
                    link: tuple[str, ...] = ()) -> Path:
    """Copy the project entries `copy` (files or folders) into `dest` and symlink `link`
    (e.g. a large package the stages import) instead of copying it; returns `dest`."""
    project, dest = Path(project).resolve(), Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    for name in copy:
        src = project / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy(src, dest / name)
    for name in link:
        os.symlink(project / name, dest / name)
    return dest
