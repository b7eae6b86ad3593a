"""File hashing and the stat cache.

`sha256_file` streams a file through OpenSSL's sha256 with a large reused buffer (SHA-NI makes
this >1 GB/s on modern CPUs). `StatCache` remembers `(inode, mtime_ns, ctime_ns, size) ->
sha256` per absolute path so an unchanged source file is hashed once: this is what makes a
no-op `singer run` fast. An entry is only trusted when the file's mtime is older than
`RACY_WINDOW_NS`: a file written within the same timestamp tick as the hash could change again
without its mtime moving (git's "racy clean" problem).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

from singer.store.fsutil import atomic_write_text

_CHUNK = 4 * 1024 * 1024
RACY_WINDOW_NS = 2_000_000_000


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    buffer = bytearray(_CHUNK)
    view = memoryview(buffer)
    with open(path, "rb", buffering=0) as handle:
        while True:
            count = handle.readinto(buffer)
            if not count:
                break
            digest.update(view[:count])
    return digest.hexdigest()


class FileFactCache:
    """Persistent map from a file's stat signature (and a key of the caller's) to one fact
    computed from its bytes: its sha256 (`StatCache`), the names it imports (the engine's
    import cache).

    Loaded once, consulted per file, written back (atomically) only when something changed.
    Concurrent writers are harmless: every entry is a fact about a file, the last writer wins.
    An entry is `[inode, mtime_ns, ctime_ns, size, *key, fact]` under the file's absolute path.
    """

    version: int | None = None  # set: the file is {"v": version, "files": entries}, dropped when it differs

    def __init__(self, path: Path | None):
        self.path = path
        self._entries: dict[str, list] = {}
        self._dirty = False
        if path is not None:
            try:
                data = json.loads(path.read_text())
                entries = data if self.version is None else (data["files"] if data.get("v") == self.version else {})
                self._entries = entries if isinstance(entries, dict) else {}
            except (OSError, ValueError, KeyError, AttributeError, TypeError):
                self._entries = {}

    def fact(self, path: str | os.PathLike, compute, *key):
        """compute(absolute path), from the cache when the file's stat signature and `key` match."""
        absolute = os.path.abspath(path)
        st = os.stat(absolute)
        signature = [st.st_ino, st.st_mtime_ns, st.st_ctime_ns, st.st_size, *key]
        entry = self._entries.get(absolute)
        if entry is not None and entry[:-1] == signature:
            return entry[-1]
        value = compute(absolute)
        if time.time_ns() - st.st_mtime_ns > RACY_WINDOW_NS:
            self._entries[absolute] = signature + [value]
            self._dirty = True
        return value

    def save(self) -> None:
        if self._dirty and self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            data = self._entries if self.version is None else {"v": self.version, "files": self._entries}
            atomic_write_text(self.path, json.dumps(data, separators=(",", ":")))
            self._dirty = False


class StatCache(FileFactCache):
    """Persistent map from a file's stat signature to its sha256 (see `FileFactCache`)."""

    def hash(self, path: str | os.PathLike) -> str:
        """sha256 of the file at `path`, from the cache when its stat signature is unchanged."""
        return self.fact(path, sha256_file)
