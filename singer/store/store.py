"""The content-addressed store under `<project>/artifacts/` (or `$SINGER_STORE`).

Layout::

    objects/sha256/ab/cdef...     every output and sub-step file, once, by the sha256 of its
                                  bytes; read-only; written by temp file + rename
    actions/<key>.json            one run record per stage key (see `singer.pipeline.records`)
    refs/<stage[@variant]>.json   {"key": newest key, "history": [recent keys, newest first]}
    substeps/<key>.json           one record per finished sub-step (files -> hashes)
    substeps/<key>/               that sub-step's files, materialized read-only (hard links)
    locks/<key>.lock              fcntl locks, one per stage or sub-step key
    staging/<pid>-<id>/           outputs being written; removed when their process is gone
    quarantine/                   objects `verify` found corrupt
    cache/                        the stat cache and the composed-config cache

Nothing in the store is ever modified in place: objects and records appear by rename, so a
crash at any instant leaves either the old state or the new one.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Iterator

from singer.store.canonical import canonical_json
from singer.store.fsutil import READ_ONLY, atomic_write_text, remove_tree
from singer.store.hashing import StatCache, sha256_file
from singer.store.lock import FileLock

REF_HISTORY = 20


def is_hash(text: str) -> bool:
    return len(text) == 64 and all(c in "0123456789abcdef" for c in text)


class Store:
    def __init__(self, root: str | os.PathLike):
        self.root = Path(root).absolute()
        self.objects = self.root / "objects" / "sha256"
        self.actions = self.root / "actions"
        self.refs = self.root / "refs"
        self.substeps = self.root / "substeps"
        self.locks = self.root / "locks"
        self.staging = self.root / "staging"
        self.quarantine = self.root / "quarantine"
        self.cache = self.root / "cache"
        self._stat_cache: StatCache | None = None

    @classmethod
    def for_project(cls, project: str | os.PathLike) -> "Store":
        override = os.environ.get("SINGER_STORE")
        return cls(override if override else Path(project) / "artifacts")

    # ---- objects -------------------------------------------------------------------------
    def object_path(self, digest: str) -> Path:
        return self.objects / digest[:2] / digest[2:]

    def has_object(self, digest: str) -> bool:
        return self.object_path(digest).is_file()

    def put_file(self, source: str | os.PathLike) -> tuple[str, int]:
        """Move `source` (a file inside this store's staging area) into objects/.

        Returns (sha256, size). `source` is consumed either way.
        """
        source = Path(source)
        digest = sha256_file(source)
        size = source.stat().st_size
        target = self.object_path(digest)
        if target.is_file():
            source.unlink()
            return digest, size
        target.parent.mkdir(parents=True, exist_ok=True)
        os.chmod(source, READ_ONLY)
        os.replace(source, target)
        return digest, size

    def put_bytes(self, data: bytes) -> str:
        tmp = self.new_staging_dir("bytes") / "blob"
        tmp.write_bytes(data)
        try:
            return self.put_file(tmp)[0]
        finally:
            remove_tree(tmp.parent)

    def iter_objects(self) -> Iterator[tuple[str, Path]]:
        if not self.objects.is_dir():
            return
        for prefix in sorted(os.listdir(self.objects)):
            folder = self.objects / prefix
            if len(prefix) != 2 or not folder.is_dir():
                continue
            for rest in sorted(os.listdir(folder)):
                digest = prefix + rest
                if is_hash(digest):
                    yield digest, folder / rest

    def materialize(self, digest: str, dest: Path) -> Path:
        """Make `dest` a read-only view of an object (a hard link; a copy across devices)."""
        dest.parent.mkdir(parents=True, exist_ok=True)
        source = self.object_path(digest)
        try:
            os.link(source, dest)
        except OSError:
            shutil.copyfile(source, dest)
            os.chmod(dest, READ_ONLY)
        return dest

    # ---- staging -------------------------------------------------------------------------
    def new_staging_dir(self, label: str) -> Path:
        path = self.staging / f"{os.getpid()}-{label}-{uuid.uuid4().hex[:12]}"
        path.mkdir(parents=True)
        return path

    def clean_stale_staging(self) -> None:
        """Remove staging folders left by processes that no longer exist (a SIGKILL, a crash)."""
        if not self.staging.is_dir():
            return
        for name in os.listdir(self.staging):  # folders and their .in/.log siblings
            pid_text = name.split("-", 1)[0]
            if not pid_text.isdigit():
                continue
            pid = int(pid_text)
            if pid == os.getpid() or _pid_alive(pid):
                continue
            remove_tree(self.staging / name)

    # ---- run records ---------------------------------------------------------------------
    def record_path(self, key: str) -> Path:
        return self.actions / f"{key}.json"

    def read_record(self, key: str) -> dict | None:
        try:
            return json.loads(self.record_path(key).read_text())
        except (OSError, ValueError):
            return None

    def write_record(self, key: str, record: dict) -> None:
        atomic_write_text(self.record_path(key), canonical_json(record))

    def iter_records(self) -> Iterator[dict]:
        if not self.actions.is_dir():
            return
        for name in sorted(os.listdir(self.actions)):
            if name.endswith(".json"):
                record = self.read_record(name[:-5])
                if record is not None:
                    yield record

    def record_complete(self, record: dict | None) -> bool:
        """A finished, successful record whose every output object is present."""
        if not record or record.get("status") != "ok":
            return False
        return all(self.has_object(out["hash"]) for out in record.get("outputs", {}).values())

    # ---- refs ----------------------------------------------------------------------------
    def ref_path(self, name: str) -> Path:
        return self.refs / f"{name}.json"

    def read_ref(self, name: str) -> dict | None:
        try:
            return json.loads(self.ref_path(name).read_text())
        except (OSError, ValueError):
            return None

    def update_ref(self, name: str, key: str, when: str) -> None:
        """Point `name` at `key` (a successful or cached run); keep a short history."""
        current = self.read_ref(name) or {}
        history = [key] + [k for k in current.get("history", []) if k != key]
        if current.get("key") == key and current.get("history", [])[:1] == [key] and "failed" not in current:
            return
        atomic_write_text(
            self.ref_path(name),
            canonical_json({"key": key, "updated": when, "history": history[:REF_HISTORY]}),
        )

    def mark_ref_failed(self, name: str, key: str, when: str) -> None:
        """Remember the newest failed attempt (cleared by the next success)."""
        current = self.read_ref(name) or {"key": None, "history": []}
        atomic_write_text(self.ref_path(name), canonical_json({**current, "failed": key, "updated": when}))

    def iter_refs(self) -> Iterator[tuple[str, dict]]:
        if not self.refs.is_dir():
            return
        for name in sorted(os.listdir(self.refs)):
            if name.endswith(".json"):
                ref = self.read_ref(name[:-5])
                if ref is not None:
                    yield name[:-5], ref

    # ---- locks, caches -------------------------------------------------------------------
    def lock(self, key: str) -> FileLock:
        return FileLock(self.locks / f"{key}.lock")

    @property
    def stat_cache(self) -> StatCache:
        if self._stat_cache is None:
            self._stat_cache = StatCache(self.cache / "stat.json")
        return self._stat_cache

    # ---- sub-steps -----------------------------------------------------------------------
    def substep_record_path(self, key: str) -> Path:
        return self.substeps / f"{key}.json"

    def substep_dir(self, key: str) -> Path:
        return self.substeps / key

    def read_substep(self, key: str) -> dict | None:
        try:
            return json.loads(self.substep_record_path(key).read_text())
        except (OSError, ValueError):
            return None

    def substep_lookup(self, key: str) -> Path | None:
        """The materialized folder of a finished sub-step, or None when it must be computed."""
        record = self.read_substep(key)
        if record is None:
            return None
        files = record.get("files", {})
        if not all(self.has_object(digest) for digest in files.values()):
            return None
        folder = self.substep_dir(key)
        if not _materialized_ok(folder, files, self):
            self._materialize_substep(key, files)
        return folder

    def substep_commit(self, key: str, workdir: Path, meta: dict) -> Path:
        """Hash every file under `workdir` into objects, write the record, materialize."""
        files: dict[str, str] = {}
        for dirpath, dirnames, filenames in os.walk(workdir):
            dirnames.sort()
            for name in sorted(filenames):
                path = Path(dirpath) / name
                if path.is_symlink() or not path.is_file():
                    continue
                rel = path.relative_to(workdir).as_posix()
                files[rel] = self.put_file(path)[0]
        self._materialize_substep(key, files)
        atomic_write_text(self.substep_record_path(key), canonical_json({**meta, "key": key, "files": files}))
        return self.substep_dir(key)

    def _materialize_substep(self, key: str, files: dict[str, str]) -> None:
        final = self.substep_dir(key)
        tmp = self.substeps / f".{key}.{os.getpid()}.{uuid.uuid4().hex[:8]}"
        tmp.mkdir(parents=True)
        for rel, digest in files.items():
            self.materialize(digest, tmp / rel)
        remove_tree(final)
        os.replace(tmp, final)

    def iter_substeps(self) -> Iterator[dict]:
        if not self.substeps.is_dir():
            return
        for name in sorted(os.listdir(self.substeps)):
            if name.endswith(".json"):
                record = self.read_substep(name[:-5])
                if record is not None:
                    yield record


def _materialized_ok(folder: Path, files: dict[str, str], store: Store) -> bool:
    if not folder.is_dir():
        return False
    for rel, digest in files.items():
        try:
            if os.stat(folder / rel).st_ino != os.stat(store.object_path(digest)).st_ino:
                return False
        except OSError:
            return False
    return True


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
