"""`ctx.map` inputs by content, for workers that cannot read the driver's disk (Ray on a cluster).

A `ctx.map` item names its input files by path: a store object, a stage's materialized input,
a sub-step folder, a file of the project. A worker on another machine has none of those paths.
So, before the items are sent, `Shipper.pack` walks each item (dataclasses, frozen ones too,
dicts, lists, tuples, sets; the values that are `str` or `pathlib` paths) and replaces every
value that names an existing file or folder under one of the driver's roots (the store, the
project) by a small placeholder: the content's sha256, the file's name, and a handle to its
bytes that the caller's `put` returned (`ray.put`). Each distinct content is put once per
`Shipper`, that is once per `map` call. A folder becomes a tree placeholder: its folders and its
files (each shipped like a file), recursively.

On the worker, `Materializer.unpack` writes each placeholder's bytes into a local directory,
keyed by content hash (a file at `ROOT/f/<sha256>/<name>`, a folder at `ROOT/d/<tree sha256>/<name>/`),
by temporary file and rename so that workers sharing the directory never see half a file, files
read-only; and substitutes the local path back, in the value's own type (`str` or the `Path`
class). A worker process remembers what it has written, so the same input is fetched once per
worker.

What is left as it was: values that name nothing (plain words, numbers), paths outside the
roots (a shared file system, a model cache: they must exist on the workers), relative `str`
values without a path separator (they cannot be told from words), and paths under a root that
do not exist (`Shipper.missing` lists them: a worker cannot write into the driver's store
either). A value that names a root itself, or a folder holding one, is an error: it would ship
the whole store. Only the named file or folder travels: a function that opens a file *beside*
one it was given must be given that file too.

Knows nothing of Ray or drones: `put` and `get` are the caller's.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path, PurePath
from typing import Any, Callable, Iterable

from singer.pipeline.errors import PipelineError

READ_ONLY = 0o444


class ShippingError(PipelineError):
    """An item names something that cannot be shipped (a whole store or project)."""


class ShippedFile:
    """Placeholder of one file: its content hash, its name, a handle to its bytes."""

    __slots__ = ("digest", "name", "size", "ref", "wrap")

    def __init__(self, digest: str, name: str, size: int, ref: Any, wrap: type):
        self.digest, self.name, self.size, self.ref, self.wrap = digest, name, size, ref, wrap

    def __reduce__(self):
        return (ShippedFile, (self.digest, self.name, self.size, self.ref, self.wrap))

    def __repr__(self) -> str:
        return f"ShippedFile({self.name!r}, sha256={self.digest[:12]}, {self.size} bytes)"


class ShippedTree:
    """Placeholder of one folder: its files `((relpath, digest, size, ref), ...)` and every
    folder in it `(relpath, ...)` (so empty ones come too), relative paths with `/`."""

    __slots__ = ("digest", "name", "files", "dirs", "wrap")

    def __init__(self, digest: str, name: str, files: tuple, dirs: tuple, wrap: type):
        self.digest, self.name, self.files, self.dirs, self.wrap = digest, name, files, dirs, wrap

    def __reduce__(self):
        return (ShippedTree, (self.digest, self.name, self.files, self.dirs, self.wrap))

    def __repr__(self) -> str:
        return f"ShippedTree({self.name!r}, sha256={self.digest[:12]}, {len(self.files)} files)"


PLACEHOLDERS = (ShippedFile, ShippedTree)


# ---- walking an item ---------------------------------------------------------------------
def transform(value: Any, leaf: Callable[[Any], Any], memo: dict | None = None) -> Any:
    """`value` with `leaf` applied to every value inside it; containers are rebuilt, in their
    own type, only where something changed (unchanged parts are the same objects).

    Walks dataclass instances (through `dataclasses.replace`, so frozen ones too; fields
    with `init=False` are set on the copy), dicts (values), lists, tuples (named ones too),
    sets and frozensets. `leaf` sees every other value, and the placeholders, first.
    """
    memo = {} if memo is None else memo
    key = id(value)
    if key in memo:
        return memo[key][1]
    result = leaf(value)
    if result is not value or isinstance(value, PLACEHOLDERS) or isinstance(value, (str, bytes, PurePath)):
        return result
    memo[key] = (value, value)  # a cycle comes back as the original object
    result = _rebuild(value, leaf, memo)
    memo[key] = (value, result)
    return result


def _rebuild(value: Any, leaf, memo) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        changed = {}
        for f in dataclasses.fields(value):
            old = getattr(value, f.name)
            new = transform(old, leaf, memo)
            if new is not old:
                changed[f.name] = (f, new)
        if not changed:
            return value
        init = {name: new for name, (f, new) in changed.items() if f.init}
        try:
            copy = dataclasses.replace(value, **init)
        except (TypeError, ValueError):  # InitVars without defaults, a strict __post_init__
            import copy as copying

            copy = copying.copy(value)
            for name, new in init.items():
                object.__setattr__(copy, name, new)
        for name, (f, new) in changed.items():
            if not f.init:
                object.__setattr__(copy, name, new)
        return copy
    if isinstance(value, dict):
        changed = {k: n for k, v in value.items() if (n := transform(v, leaf, memo)) is not v}
        if not changed:
            return value
        if type(value) is dict:
            return {k: changed.get(k, v) for k, v in value.items()}
        import copy as copying

        copy = copying.copy(value)
        copy.update(changed)
        return copy
    if isinstance(value, (list, tuple, set, frozenset)):
        old = list(value)
        new = [transform(v, leaf, memo) for v in old]
        if all(n is o for n, o in zip(new, old)):
            return value
        if isinstance(value, tuple) and hasattr(value, "_fields"):  # a namedtuple
            return type(value)._make(new)
        if type(value) in (list, tuple, set, frozenset):
            return type(value)(new)
        import copy as copying

        copy = copying.copy(value)
        if isinstance(value, list):
            copy[:] = new
            return copy
        if isinstance(value, set):
            copy.clear()
            copy.update(new)
            return copy
        return type(value)(new)
    return value


# ---- the driver's side -------------------------------------------------------------------
def _under(path: str, root: str) -> bool:
    return path == root or path.startswith(root.rstrip(os.sep) + os.sep)


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _tree_digest(files: list, dirs: list) -> str:
    text = json.dumps({"dirs": dirs, "files": [[rel, digest] for rel, digest, _, _ in files]}, sort_keys=True,
                      separators=(",", ":"))
    return _sha256(text.encode())


class Shipper:
    """Replaces the driver's input paths in items by placeholders; one per `map` call.

    `roots`: the folders whose contents workers cannot reach (the store, the project).
    `put(bytes) -> handle`: makes the bytes reachable from the workers (`ray.put`).
    """

    def __init__(self, roots: Iterable[str | os.PathLike], put: Callable[[bytes], Any]):
        forms: list[str] = []
        for root in roots:
            for form in (os.path.abspath(os.fspath(root)), os.path.realpath(os.fspath(root))):
                if form not in forms:
                    forms.append(form)
        self.roots = forms
        self._put = put
        self._refs: dict[str, Any] = {}           # content sha256 -> handle
        self._by_value: dict[tuple, Any] = {}     # (type, text) -> placeholder (or the value)
        self._files: dict[str, tuple[str, int, Any]] = {}  # real path -> (digest, size, handle)
        self.missing: list[str] = []              # paths under a root that do not exist
        self.shipped_bytes = 0                    # bytes put (each content once)

    @property
    def shipped_files(self) -> int:
        return len(self._refs)

    def pack(self, item: Any) -> Any:
        """`item` with the driver's input paths replaced by placeholders."""
        return transform(item, self._leaf, {})

    def _leaf(self, value: Any) -> Any:
        if type(value) is str:
            text = value
            if not os.path.isabs(text) and os.sep not in text:
                return value
        elif isinstance(value, PurePath):
            text = os.fspath(value)
        else:
            return value
        key = (type(value), text)
        if key not in self._by_value:
            self._by_value[key] = self._ship(value, text)
        found = self._by_value[key]
        return found if isinstance(found, PLACEHOLDERS) else value

    def _ship(self, value: Any, text: str) -> Any:
        if not text or "\x00" in text or len(text) > 4096:
            return value
        path = os.path.abspath(text)  # a relative one against the driver's working directory
        try:
            real = os.path.realpath(path)
        except (OSError, ValueError):
            return value
        if not any(_under(form, root) for form in (path, real) for root in self.roots):
            return value
        wrap = str if isinstance(value, str) else type(value)
        name = os.path.basename(path.rstrip(os.sep)) or "input"
        try:
            if os.path.isfile(real):
                digest, size, ref = self._file(real)
                return ShippedFile(digest, name, size, ref, wrap)
            if os.path.isdir(real):
                for root in self.roots:
                    if _under(root, path) or _under(root, real):
                        raise ShippingError(
                            f"{text!r} holds {root}: a ctx.map item may name files or folders inside "
                            "the store or the project, not the store or the project itself")
                return self._tree(real, name, wrap)
        except OSError as error:
            raise ShippingError(f"cannot ship {text!r} to the workers: {error}") from error
        if os.path.isabs(text) or isinstance(value, PurePath):  # not a word with a slash in it
            self.missing.append(text)
        return value

    def _file(self, real: str) -> tuple[str, int, Any]:
        found = self._files.get(real)
        if found is None:
            with open(real, "rb") as handle:
                data = handle.read()
            digest = _sha256(data)
            if digest not in self._refs:
                self._refs[digest] = self._put(data)
                self.shipped_bytes += len(data)
            found = self._files[real] = (digest, len(data), self._refs[digest])
        return found

    def _tree(self, real: str, name: str, wrap: type) -> ShippedTree:
        files: list[tuple] = []
        dirs: list[str] = []
        seen = {os.path.realpath(real)}
        for dirpath, dirnames, filenames in os.walk(real, followlinks=True):
            keep = []
            for d in sorted(dirnames):
                target = os.path.realpath(os.path.join(dirpath, d))
                if target not in seen:  # a link back up would loop
                    seen.add(target)
                    keep.append(d)
            dirnames[:] = keep
            rel_dir = os.path.relpath(dirpath, real)
            prefix = "" if rel_dir == "." else rel_dir.replace(os.sep, "/") + "/"
            dirs.extend(prefix + d for d in keep)
            for f in sorted(filenames):
                full = os.path.join(dirpath, f)
                if os.path.isfile(full):  # not a socket, a fifo or a dangling link
                    digest, size, ref = self._file(os.path.realpath(full))
                    files.append((prefix + f, digest, size, ref))
        files.sort(key=lambda entry: entry[0])
        dirs.sort()
        return ShippedTree(_tree_digest(files, dirs), name, tuple(files), tuple(dirs), wrap)


# ---- the worker's side -------------------------------------------------------------------
class Materializer:
    """Writes placeholders' contents under `root` (a worker-local directory) and substitutes
    the local paths; remembers, per process, what it wrote."""

    def __init__(self, root: str | os.PathLike, get: Callable[[Any], bytes]):
        self.root = Path(root)
        self._get = get
        self._done: dict[tuple, str] = {}

    def unpack(self, item: Any) -> Any:
        return transform(item, self._leaf, {})

    def _leaf(self, value: Any) -> Any:
        if isinstance(value, ShippedFile):
            return value.wrap(self._file(value.digest, value.name, value.ref))
        if isinstance(value, ShippedTree):
            return value.wrap(self._tree(value))
        return value

    def _file(self, digest: str, name: str, ref: Any) -> str:
        key = ("f", digest, name)
        path = self._done.get(key)
        if path is not None and os.path.isfile(path):
            return path
        folder = self.root / "f" / digest
        target = folder / name
        if not target.is_file():  # another worker on this node may have written it already
            data = self._get(ref)
            if _sha256(data) != digest:
                raise ShippingError(f"shipped input {name!r}: its bytes do not hash to {digest}")
            folder.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{name[:40]}.", suffix=".tmp")
            try:
                with os.fdopen(fd, "wb") as handle:
                    handle.write(data)
                os.chmod(tmp, READ_ONLY)
                os.replace(tmp, target)
            except BaseException:
                if os.path.exists(tmp):
                    os.unlink(tmp)
                raise
        path = self._done[key] = str(target)
        return path

    def _tree(self, tree: ShippedTree) -> str:
        key = ("d", tree.digest, tree.name)
        path = self._done.get(key)
        if path is not None and os.path.isdir(path):
            return path
        target = self.root / "d" / tree.digest / tree.name
        if not target.is_dir():
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=".tmp-"))
            try:
                for rel in tree.dirs:
                    (tmp / rel).mkdir(parents=True, exist_ok=True)
                for rel, digest, _size, ref in tree.files:
                    blob = self._file(digest, rel.rsplit("/", 1)[-1], ref)
                    dest = tmp / rel
                    dest.parent.mkdir(parents=True, exist_ok=True)
                    try:
                        os.link(blob, dest)
                    except OSError:
                        shutil.copyfile(blob, dest)
                        os.chmod(dest, READ_ONLY)
                try:
                    os.rename(tmp, target)
                except OSError:
                    if not target.is_dir():  # not a rename lost to another worker
                        raise
            finally:
                if tmp.exists():
                    shutil.rmtree(tmp, ignore_errors=True)
        path = self._done[key] = str(target)
        return path
