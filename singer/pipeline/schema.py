"""Typed config: check composed config data against a dataclass schema.

`validate_config(data, Schema)` walks plain config data (what `compose_config` returns) along
the type hints of a dataclass and raises `PipelineError` (exit code 2) listing every problem,
one line each, by dotted key, value and what was expected::

    config: bc.epochs = 'abc': expected an integer >= 1
    config: bc.nosuch = 1: unknown key (bc has: batch_size, epochs, history_epochs, lr, val_fraction)

Supported annotations: int (not bool, not float), float (ints accepted), bool, str, `X | None`,
other unions (a mapping against a union with one dataclass member gets that member's messages),
`Literal[...]`, `list[X]`, `tuple[X, ...]`, `tuple[X, Y]`, `dict[str, X]`,
`typing.Any` and nested dataclasses. Bounds come from field metadata, `field(metadata={"ge": 1})`
with `ge`, `gt`, `le`, `lt`; they apply to every number under the field (list items too). A
field without a default is required; one with a default may be absent (the default is not
filled in: the data is only checked). Keys not in the schema are errors. The top-level schema
class may define `cross_checks(data) -> list[str]` (a staticmethod) for rules across keys; it runs once
the types are right, and its problems are reported like the others.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from typing import Any, Literal, Union

from singer.pipeline.errors import PipelineError

MAX_PROBLEMS = 20  # enough to fix a bad override line at once, short enough to read


def validate_config(data: Any, schema_cls: type, *, prefix: str = "config: ") -> None:
    """Raise PipelineError naming each key of `data` that does not fit `schema_cls`."""
    if not (isinstance(schema_cls, type) and dataclasses.is_dataclass(schema_cls)):
        raise PipelineError(f"schema {schema_cls!r} is not a dataclass")
    problems: list[str] = []
    _check_dataclass(data, schema_cls, "", problems)
    cross_checks = getattr(schema_cls, "cross_checks", None)
    if not problems and callable(cross_checks):
        # Rules across keys (a backend that needs a path, a low bound above a high one), run
        # once every key has its type, so the schema's own code may index freely.
        problems.extend(cross_checks(data))
    if problems:
        shown = problems[:MAX_PROBLEMS]
        if len(problems) > MAX_PROBLEMS:
            shown.append(f"... and {len(problems) - MAX_PROBLEMS} more")
        raise PipelineError("\n".join(prefix + p for p in shown))


@functools.lru_cache(maxsize=None)
def _fields(cls: type) -> tuple[tuple[str, Any, dict, bool], ...]:
    """(name, type, metadata, required) per field; hints resolved once per class."""
    try:
        hints = typing.get_type_hints(cls)
    except Exception as error:  # an unresolvable string annotation is a schema bug
        raise PipelineError(f"schema {cls.__qualname__}: cannot resolve its annotations: {error}") from None
    out = []
    for f in dataclasses.fields(cls):
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        out.append((f.name, hints[f.name], dict(f.metadata), required))
    return tuple(out)


def _show(value: Any) -> str:
    """A value as the user wrote it in YAML/Hydra terms (null, true), strings quoted."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _key(path: str, part: Any) -> str:
    return f"{path}.{part}" if path else str(part)


def _num(bound: Any) -> str:
    return str(int(bound)) if isinstance(bound, float) and bound.is_integer() else str(bound)


def _bounds(meta: dict) -> str:
    lo = ("ge", meta["ge"]) if "ge" in meta else ("gt", meta["gt"]) if "gt" in meta else None
    hi = ("le", meta["le"]) if "le" in meta else ("lt", meta["lt"]) if "lt" in meta else None
    if lo and hi:
        return f" in {'[' if lo[0] == 'ge' else '('}{_num(lo[1])}, {_num(hi[1])}{']' if hi[0] == 'le' else ')'}"
    ops = {"ge": ">=", "gt": ">", "le": "<=", "lt": "<"}
    bound = lo or hi
    return f" {ops[bound[0]]} {_num(bound[1])}" if bound else ""


def _in_bounds(value: float, meta: dict) -> bool:
    if isinstance(value, float) and math.isnan(value) and any(k in meta for k in ("ge", "gt", "le", "lt")):
        return False
    return not (("ge" in meta and not value >= meta["ge"]) or ("gt" in meta and not value > meta["gt"])
                or ("le" in meta and not value <= meta["le"]) or ("lt" in meta and not value < meta["lt"]))


def _describe(tp: Any, meta: dict) -> str:
    """What a value of type `tp` looks like, for messages."""
    if tp is Any:
        return "anything"
    if tp is bool:
        return "a boolean (true or false)"
    if tp is int:
        return "an integer" + _bounds(meta)
    if tp is float:
        return "a number" + _bounds(meta)
    if tp is str:
        return "a string"
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Literal:
        return "one of " + ", ".join(_show(a) for a in args)
    if origin in (Union, types.UnionType):
        others = [a for a in args if a is not type(None)]
        text = " or ".join(_describe(a, meta) for a in others)
        return text + " or null" if len(others) < len(args) else text
    if origin in (list, tuple) or tp in (list, tuple):
        if origin is tuple and args and args[-1] is not Ellipsis:
            return f"a list of {len(args)} items"
        return "a list"
    if origin is dict or tp is dict:
        return "a mapping"
    raise PipelineError(f"schema: unsupported annotation {tp!r}")


def _check(value: Any, tp: Any, meta: dict, path: str, problems: list[str]) -> None:
    def bad() -> None:
        problems.append(f"{path} = {_show(value)}: expected {_describe(tp, meta)}")

    if tp is Any:
        return
    if tp is bool:
        if not isinstance(value, bool):
            bad()
        return
    if tp is int or tp is float:
        numeric = isinstance(value, int) or (tp is float and isinstance(value, float))
        if isinstance(value, bool) or not numeric or not _in_bounds(value, meta):
            bad()
        return
    if tp is str:
        if not isinstance(value, str):
            bad()
        return
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            bad()
        else:
            _check_dataclass(value, tp, path, problems)
        return
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Literal:
        # `type(a) is type(value)`: true must not pass as Literal[1], nor 1 as Literal[1.0].
        if not any(type(a) is type(value) and a == value for a in args):
            bad()
        return
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return
        members = [a for a in args if a is not type(None)]
        mappings = [a for a in members if dataclasses.is_dataclass(a)]
        if isinstance(value, dict) and len(mappings) == 1:
            # A mapping against `name | Schema`: Schema's own messages, naming the wrong key.
            _check(value, mappings[0], meta, path, problems)
            return
        if len(members) == 1:  # `X | None` with a value: X's own (nested, precise) messages
            before = len(problems)
            _check(value, members[0], meta, path, problems)
            if len(problems) == before + 1 and type(None) in args and problems[-1].startswith(f"{path} = "):
                problems[-1] += " or null"
            return
        for member in members:
            trial: list[str] = []
            _check(value, member, meta, path, trial)
            if not trial:
                return
        bad()
        return
    if origin in (list, tuple) or tp in (list, tuple):
        if not isinstance(value, (list, tuple)):
            bad()
            return
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                bad()
                return
            item_types = list(args)
        else:
            item_types = [args[0] if args else Any] * len(value)
        for index, (item, item_tp) in enumerate(zip(value, item_types)):
            _check(item, item_tp, meta, f"{path}[{index}]", problems)
        return
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            bad()
            return
        key_tp, value_tp = args if args else (Any, Any)
        for k, v in value.items():
            if key_tp is str and not isinstance(k, str):
                problems.append(f"{_key(path, k)}: expected a string key, got {_show(k)}")
            _check(v, value_tp, meta, _key(path, k), problems)
        return
    raise PipelineError(f"schema: unsupported annotation {tp!r} for '{path}'")


def _check_dataclass(value: Any, cls: type, path: str, problems: list[str]) -> None:
    if not isinstance(value, dict):
        problems.append(f"{path or '(top level)'} = {_show(value)}: expected a mapping")
        return
    fields = _fields(cls)
    names = {f[0] for f in fields}
    for name, tp, meta, required in fields:
        if name in value:
            _check(value[name], tp, meta, _key(path, name), problems)
        elif required:
            problems.append(f"{_key(path, name)}: missing (expected {_describe(tp, meta)})")
    for k in value:
        if k not in names:
            where = path or "the top level"
            problems.append(f"{_key(path, k)} = {_show(value[k])}: unknown key ({where} has: {', '.join(sorted(names))})")


def load_schema(ref: str) -> type:
    """The dataclass named by `module:attribute` (pipeline.yaml's `schema:`); PipelineError if
    it does not import or is not a dataclass. The project directory must be on sys.path."""
    import importlib

    module_name, _, attribute = ref.partition(":")
    try:
        module = importlib.import_module(module_name)
    except Exception as error:  # anything a broken schema module raises is bad input, exit 2
        raise PipelineError(f"pipeline.yaml: schema '{ref}' does not import: {type(error).__name__}: {error}") from None
    cls = getattr(module, attribute, None)
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        what = "is missing" if cls is None else f"is not a dataclass ({type(cls).__name__})"
        raise PipelineError(f"pipeline.yaml: schema '{ref}': '{attribute}' {what} in module '{module_name}'")
    return cls
