"""Small filesystem helpers: atomic writes, read-only files."""

from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path

READ_ONLY = stat.S_IRUSR | stat.S_IRGRP | stat.S_IROTH


def atomic_write_text(path: Path, text: str) -> None:
    """Write `text` to `path` through a temp file in the same directory and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def make_writable_tree(root: Path) -> None:
    """Give the owner write permission on everything under `root` so it can be deleted."""
    for dirpath, dirnames, filenames in os.walk(root):
        os.chmod(dirpath, 0o755)
        for name in filenames:
            path = os.path.join(dirpath, name)
            # A link's own mode cannot be set on Linux, and its target is not ours to change.
            if os.path.islink(path):
                continue
            try:
                os.chmod(path, 0o644)
            except OSError:
                pass


def remove_tree(root: Path) -> None:
    import shutil

    if not os.path.lexists(root):
        return
    if os.path.isdir(root) and not os.path.islink(root):
        shutil.rmtree(root, ignore_errors=True)
        if os.path.exists(root):
            make_writable_tree(root)
            shutil.rmtree(root, ignore_errors=True)
    else:
        os.unlink(root)
