"""Traced code closures: which project files a stage's key must cover.

A stage's closure is every project-local Python file reachable by imports from its `run`
module (and from any `.py` file listed in its `code:`): an AST walk that sees imports at
any depth, inside functions too, relative imports, and `importlib.import_module("literal")`.
A name is project-local when its top-level package or module lies in the project root;
third-party and standard-library modules end the walk there (the third-party top-level
names are kept, so the engine can record and compare their versions).

Importing `a.b.c` runs `a/__init__.py` and `a/b/__init__.py` too, so every package on the
way is in the closure. `from a.b import c` adds `a/b/c.py` when `c` is a submodule.

Parsing is cached per file by stat signature (`ImportCache`), so a no-op run parses nothing.

`loaded_project_modules` is the runtime half: given the names in `sys.modules`, it returns
the project-local ones with their files, so the engine can check that what a stage really
loaded lies inside its traced closure.
"""

from __future__ import annotations

import ast
import sys
from dataclasses import dataclass
from pathlib import Path

from singer.store.hashing import FileFactCache

IMPORT_CACHE_VERSION = 4  # 4: an entry holds [imports, bindings] as one fact
_STDLIB = frozenset(sys.stdlib_module_names) | {"__future__", "__main__"}


@dataclass(frozen=True)
class Closure:
    files: tuple[str, ...]  # project-relative posix paths, sorted
    third_party: tuple[str, ...]  # top-level module names outside the project and stdlib, sorted


class ImportCache(FileFactCache):
    """Persistent map from a source file's stat signature to the module names it imports and
    the names its top level binds (`bindings`)."""

    version = IMPORT_CACHE_VERSION

    def imports(self, path: Path, module: str, is_package: bool) -> list[str]:
        return self._facts(path, module, is_package)[0]

    def bindings(self, path: Path, module: str, is_package: bool) -> list[str]:
        """Names the module's top level binds (see `top_level_bindings`)."""
        return self._facts(path, module, is_package)[1]

    def _facts(self, path: Path, module: str, is_package: bool) -> list:
        def parse(absolute: str) -> list:
            tree = _parse(Path(absolute).read_bytes(), absolute)
            return [_imported_names(tree, module, is_package), top_level_bindings(tree)]

        return self.fact(path, parse, module)


def _prefixes(dotted: str) -> list[str]:
    parts = dotted.split(".")
    return [".".join(parts[: i + 1]) for i in range(len(parts))]


def _parse(source: bytes, filename: str) -> ast.Module:
    from singer.pipeline.errors import PipelineError

    try:
        return ast.parse(source, filename=filename)
    except SyntaxError as error:
        raise PipelineError(f"code closure: cannot parse {filename}: {error.msg} (line {error.lineno})") from None


# Compound statements whose bodies run at import in some branch: their definitions count.
_BRANCHING = (ast.If, ast.Try, ast.TryStar, ast.With, ast.AsyncWith, ast.For, ast.AsyncFor, ast.While, ast.Match)
# Calls through which a module can bind names no statement shows.
_DYNAMIC_BINDERS = frozenset({"globals", "setattr", "exec", "vars", "__import__"})


def top_level_bindings(tree: ast.Module) -> list[str]:
    """Names a module's top level may bind: def, class, assignment, import, walrus, in any
    branch of an if / try / with / for / while / match. "*" when it may bind others the
    statements do not show (a star import, a module `__getattr__`, a `global` statement, a
    call of globals / setattr / exec / vars), so a check of a name never fails wrongly."""
    names: set[str] = set()

    def statements(body) -> None:
        for node in body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                names.add(node.name)
            elif isinstance(node, (ast.Import, ast.ImportFrom)):
                for alias in node.names:
                    names.add("*" if alias.name == "*" else alias.asname or alias.name.partition(".")[0])
            elif isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                for target in targets:
                    names.update(n.id for n in ast.walk(target) if isinstance(n, ast.Name))
            if isinstance(node, _BRANCHING):
                for field in ("body", "orelse", "finalbody"):
                    statements(getattr(node, field, []) or [])
                for handler in getattr(node, "handlers", []) or []:
                    statements(handler.body)
                for case in getattr(node, "cases", []) or []:
                    statements(case.body)
                if isinstance(node, (ast.For, ast.AsyncFor)):
                    names.update(n.id for n in ast.walk(node.target) if isinstance(n, ast.Name))
                if isinstance(node, (ast.With, ast.AsyncWith)):
                    for item in node.items:
                        if item.optional_vars is not None:
                            names.update(n.id for n in ast.walk(item.optional_vars) if isinstance(n, ast.Name))

    statements(tree.body)
    for node in ast.walk(tree):
        if isinstance(node, ast.NamedExpr) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
        elif isinstance(node, ast.Global):
            names.add("*")
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in _DYNAMIC_BINDERS:
            names.add("*")
    if "__getattr__" in names:
        names.add("*")
    return sorted(names)


def imported_names(source: bytes, module: str, is_package: bool, filename: str = "<source>") -> list[str]:
    """Absolute module names a file may import (packages on the way included; a `from x
    import y` contributes `x.y`, which resolution later keeps only if it is a module)."""
    return _imported_names(_parse(source, filename), module, is_package)


def _imported_names(tree: ast.Module, module: str, is_package: bool) -> list[str]:
    package = module if is_package else module.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                names.update(_prefixes(alias.name))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".") if package else []
                if node.level > 1:
                    base_parts = base_parts[: len(base_parts) - (node.level - 1)]
                base = ".".join(base_parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            if base:
                names.update(_prefixes(base))
            for alias in node.names:
                if alias.name != "*":
                    names.add(f"{base}.{alias.name}" if base else alias.name)
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else None
            if name in ("import_module", "__import__") and node.args[0].value and not node.args[0].value.startswith("."):
                names.update(_prefixes(node.args[0].value))
    return sorted(names)


class Resolver:
    """Module names -> files under one project root (memoized stat look-ups)."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self._local_top: dict[str, bool] = {}
        self._files: dict[str, tuple[Path, bool] | None] = {}

    def is_local(self, name: str) -> bool:
        top = name.partition(".")[0]
        found = self._local_top.get(top)
        if found is None:
            # A package (with __init__.py) or a module: a bare folder (data/, docs/) that shares
            # its name with a third-party or stdlib module must not capture it.
            found = (self.root / top / "__init__.py").is_file() or (self.root / f"{top}.py").is_file()
            self._local_top[top] = found
        return found

    def file_of(self, name: str) -> tuple[Path, bool] | None:
        """(file, is_package) for a project-local module name, or None (not a module here)."""
        if name in self._files:
            return self._files[name]
        found = None
        if self.is_local(name):
            base = self.root.joinpath(*name.split("."))
            if (base / "__init__.py").is_file():
                found = (base / "__init__.py", True)
            elif base.with_name(base.name + ".py").is_file():
                found = (base.with_name(base.name + ".py"), False)
        self._files[name] = found
        return found

    def relpath(self, path: Path) -> str:
        return path.relative_to(self.root).as_posix()


def trace(resolver: Resolver, cache: ImportCache, roots: list[str], extra_files: list[Path] = ()) -> Closure:
    """The closure of module names `roots` plus the imports of `extra_files` (project files)."""
    files: set[str] = set()
    third_party: set[str] = set()
    queue: list[tuple[str, Path, bool]] = []
    seen: set[str] = set()

    def visit(name: str) -> None:
        if name in seen:
            return
        seen.add(name)
        if not resolver.is_local(name):
            top = name.partition(".")[0]
            if top and top not in _STDLIB:
                third_party.add(top)
            return
        found = resolver.file_of(name)
        if found is not None:
            queue.append((name, *found))

    for name in roots:
        for prefix in _prefixes(name):
            visit(prefix)
    for path in extra_files:
        rel = resolver.relpath(path)
        module = rel[:-3].replace("/", ".")
        is_package = module.endswith(".__init__")
        queue.append((module.removesuffix(".__init__"), path, is_package))
    while queue:
        name, path, is_package = queue.pop()
        rel = resolver.relpath(path)
        if rel in files:
            continue
        files.add(rel)
        for imported in cache.imports(path, name, is_package):
            visit(imported)
    return Closure(tuple(sorted(files)), tuple(sorted(third_party)))


def loaded_project_modules(resolver: Resolver, names) -> dict[str, str]:
    """{module name: project-relative file} for the project-local names among `names`."""
    out: dict[str, str] = {}
    for name in names:
        if not resolver.is_local(name):
            continue
        found = resolver.file_of(name)
        if found is not None:
            out[name] = resolver.relpath(found[0])
    return out


_provided: dict | None = None


def distribution_versions(top_level_names) -> dict[str, str]:
    """{distribution: version} of the installed distributions providing these top-level modules."""
    from importlib import metadata

    global _provided
    if _provided is None:  # scanning every installed distribution takes ~0.25 s: once per process
        _provided = metadata.packages_distributions()
    provided = _provided
    out: dict[str, str] = {}
    for name in top_level_names:
        for dist in provided.get(name, ()):
            try:
                out[dist] = metadata.version(dist)
            except metadata.PackageNotFoundError:
                continue
    return dict(sorted(out.items()))
