"""Config composition (Hydra) and the read-only, params-restricted view stages see.

`compose_config(conf_dir, overrides)` runs Hydra's compose API over `<project>/conf`
(`config.yaml` plus groups) and returns the resolved config as plain Python data. Results are
cached under the store's `cache/compose/`, keyed by the stat signature of every file in conf/
and the override list, so a no-op `singer run` does not even import Hydra. A config that reads
environment variables (`${oc.env:...}`) is never cached.

`ConfigView` is `ctx.cfg`: the composed config restricted to a stage's declared `params:`
(dotted paths) plus `seed`. Attribute and item access, `.get`, `to_dict()`; nested dicts are
views too, lists come back as tuples. Reading anything else raises `UndeclaredParamError`.
"""

from __future__ import annotations

import difflib
import json
import math
import os
import re
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Iterator

from singer.pipeline.errors import PipelineError, UndeclaredParamError
from singer.store.canonical import canonical_json, sha256_json
from singer.store.fsutil import atomic_write_text

COMPOSE_CACHE_VERSION = 1


# ---- composition -------------------------------------------------------------------------
def _conf_fingerprint(conf_dir: Path) -> list:
    entries = []
    for dirpath, dirnames, filenames in os.walk(conf_dir):
        dirnames.sort()
        for name in sorted(filenames):
            path = os.path.join(dirpath, name)
            st = os.stat(path)
            entries.append([os.path.relpath(path, conf_dir), st.st_ino, st.st_mtime_ns, st.st_size])
    return entries


def _reads_environment(conf_dir: Path) -> bool:
    for dirpath, _, filenames in os.walk(conf_dir):
        for name in filenames:
            try:
                if "oc.env" in Path(dirpath, name).read_text(errors="replace"):
                    return True
            except OSError:
                continue
    return False


def compose_config(conf_dir: Path, overrides: list[str], cache_dir: Path | None = None) -> dict:
    """Hydra-compose `conf_dir/config.yaml` with `overrides`; plain, resolved data."""
    conf_dir = Path(conf_dir).absolute()
    if not (conf_dir / "config.yaml").is_file():
        raise PipelineError(f"no config: {conf_dir / 'config.yaml'} does not exist")
    cache_file = None
    if cache_dir is not None:
        key = sha256_json(
            {
                "v": COMPOSE_CACHE_VERSION,
                "prefix": sys.prefix,
                "conf": str(conf_dir),
                "files": _conf_fingerprint(conf_dir),
                "overrides": list(overrides),
            }
        )
        cache_file = Path(cache_dir) / f"{key}.json"
        try:
            return json.loads(cache_file.read_text())
        except (OSError, ValueError):
            pass
    config = _hydra_compose(conf_dir, list(overrides))
    non_finite = _non_finite(config)
    if non_finite:
        # Every config value goes into a stage's key as canonical JSON, which has no NaN or
        # infinity: refuse them here with their names, not later as a JSON traceback.
        shown = ", ".join(f"{path} = {value}" for path, value in non_finite)
        raise PipelineError(f"config: {shown}: expected a finite number")
    if cache_file is not None and not _reads_environment(conf_dir):
        atomic_write_text(cache_file, canonical_json(config))
    return config


def _non_finite(data: Any, path: str = "") -> list[tuple[str, float]]:
    """(dotted path, value) of every NaN or infinite number in the composed config."""
    if isinstance(data, float):
        return [] if math.isfinite(data) else [(path, data)]
    if isinstance(data, dict):
        return [found for key, value in data.items() for found in _non_finite(value, f"{path}.{key}" if path else str(key))]
    if isinstance(data, list):
        return [found for i, value in enumerate(data) for found in _non_finite(value, f"{path}[{i}]")]
    return []


def _hydra_compose(conf_dir: Path, overrides: list[str], hint: bool = True) -> dict:
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    _register_resolvers(OmegaConf)
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(conf_dir), version_base="1.3", job_name="singer"):
            cfg = compose(config_name="config", overrides=overrides)
            data = OmegaConf.to_container(cfg, resolve=True)
    except (HydraException, OmegaConfBaseException) as error:
        missing = _MISSING_KEY.match(str(error))
        text = _unknown_key_hint(conf_dir, overrides, missing.group(1)) if hint and missing else None
        raise PipelineError(f"config: {text or error}") from None
    except ValueError as error:  # Hydra raises plain ValueError for some override mistakes
        raise PipelineError(f"config: {error}") from None
    finally:
        GlobalHydra.instance().clear()
    if not isinstance(data, dict):
        raise PipelineError("config: the composed config is not a mapping")
    return data


# Hydra's words for an override of a key the config lacks (not a group missing from the
# defaults list, which says "No match in the defaults list" and rightly suggests +group=...).
_MISSING_KEY = re.compile(r"Could not override '([^']+)'\.\s*To append to your config use \+")


def _unknown_key_hint(conf_dir: Path, overrides: list[str], key: str) -> str | None:
    """'unknown key bc.epoch (did you mean bc.epochs?) ...' for an override of a key the config
    lacks, instead of Hydra's advice to append it with '+' (which the schema then rejects);
    None when the key turns out to exist (the failure was something else)."""
    def override_key(text: str) -> str:
        return text.split("=", 1)[0].lstrip("+~")

    unknown = {key}
    while True:  # drop every unknown key (two typos at once), up to one per override
        try:
            config = _hydra_compose(conf_dir, [o for o in overrides if override_key(o) not in unknown], hint=False)
            break
        except PipelineError as error:
            another = _MISSING_KEY.search(str(error))
            if another is None or another.group(1) in unknown or len(unknown) >= len(overrides):
                return None
            unknown.add(another.group(1))
    node: Any = config
    parts = key.split(".")
    for depth, part in enumerate(parts):
        if not isinstance(node, dict):
            return None
        if part not in node:
            where = ".".join(parts[:depth])
            close = difflib.get_close_matches(part, [str(k) for k in node], n=1)
            guess = f" (did you mean {'.'.join(parts[:depth] + close)}?)" if close else ""
            has = ", ".join(sorted(str(k) for k in node))
            return f"unknown key {key}{guess}; {where or 'the config'} has: {has}"
        node = node[part]
    return None


def _register_resolvers(omegaconf) -> None:
    """`${with_suffix:${a.path},.yaml}`: a sibling file's path, so a config can name a derived
    file explicitly (and `files:` can hash it) instead of a stage guessing it."""
    if not omegaconf.has_resolver("with_suffix"):
        omegaconf.register_new_resolver("with_suffix", _with_suffix)


def _with_suffix(path, suffix):
    return None if path is None else str(Path(str(path)).with_suffix(str(suffix)))


def expand_sweep(overrides: list[str]) -> list[list[str]]:
    """Hydra multirun: the cartesian product of sweep overrides (`a=1,2 b=x,y` -> 4 lists)."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    try:
        parsed = OverridesParser.create().parse_overrides(overrides=list(overrides))
        batches = BasicSweeper.split_arguments(parsed, None)
    except HydraException as error:
        raise PipelineError(f"config: {error}") from None
    return [list(member) for batch in batches for member in batch]


def hydra_value(value: Any) -> str:
    """A Python value from pipeline.yaml written in Hydra's override grammar."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return "'" + value.replace("\\", "\\\\").replace("'", "\\'") + "'"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(hydra_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ",".join(f"{k}:{hydra_value(v)}" for k, v in value.items()) + "}"
    raise PipelineError(f"cannot write {value!r} as a config override")


def get_path(config: Mapping, dotted: str) -> Any:
    node: Any = config
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            raise KeyError(dotted)
        node = node[part]
    return node


# ---- the restricted view -----------------------------------------------------------------
def declared_tree(paths: list[str]) -> dict:
    """{"bc": True, "scene": {"objects": True}}: True marks a fully readable subtree."""
    tree: dict = {}
    for path in sorted(set(paths), key=lambda p: p.count(".")):
        node = tree
        parts = path.split(".")
        for part in parts[:-1]:
            child = node.get(part)
            if child is True:
                break
            node = node.setdefault(part, {})
        else:
            node[parts[-1]] = True
    return tree


def restrict(config: Mapping, paths: list[str]) -> dict:
    """The sub-config made of the declared paths only (plain data)."""
    out: dict = {}
    for path in sorted(set(paths)):
        value = get_path(config, path)
        node = out
        parts = path.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = json.loads(json.dumps(value))
    return out


class MissingParamError(KeyError, AttributeError):
    """A declared subtree has no such key."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class ConfigView(Mapping):
    """Read-only view of a stage's declared params (see the module docstring)."""

    __slots__ = ("_data", "_declared", "_prefix", "_stage", "_declared_paths")

    def __init__(self, data: Mapping, declared: dict | bool, stage: str, declared_paths: list[str], prefix: str = ""):
        object.__setattr__(self, "_data", data)
        object.__setattr__(self, "_declared", declared)
        object.__setattr__(self, "_prefix", prefix)
        object.__setattr__(self, "_stage", stage)
        object.__setattr__(self, "_declared_paths", declared_paths)

    def _full_key(self, key: str) -> str:
        return f"{self._prefix}{key}"

    def _wrap(self, key: str, value: Any, declared: dict | bool) -> Any:
        if isinstance(value, Mapping):
            return ConfigView(value, declared, self._stage, self._declared_paths, f"{self._full_key(key)}.")
        if isinstance(value, list):
            return tuple(self._wrap(f"{key}[{i}]", v, True) for i, v in enumerate(value))
        return value

    def __getitem__(self, key: str) -> Any:
        if self._declared is not True:
            child = self._declared.get(key) if isinstance(key, str) else None
            if child is None:
                raise UndeclaredParamError(self._stage, self._full_key(key), self._declared_paths)
        else:
            child = True
        if key not in self._data:
            raise MissingParamError(f"config has no key '{self._full_key(key)}' (stage '{self._stage}')")
        return self._wrap(key, self._data[key], child)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__"):
            raise AttributeError(name)
        return self[name]

    def __setattr__(self, name: str, value: Any) -> None:
        raise TypeError("ctx.cfg is read-only")

    def __setitem__(self, key: str, value: Any) -> None:
        raise TypeError("ctx.cfg is read-only")

    def __iter__(self) -> Iterator[str]:
        if self._declared is True:
            return iter(self._data)
        return iter(k for k in self._data if k in self._declared)

    def __len__(self) -> int:
        return sum(1 for _ in self)

    def __contains__(self, key: object) -> bool:
        if self._declared is not True and key not in self._declared:
            raise UndeclaredParamError(self._stage, self._full_key(str(key)), self._declared_paths)
        return key in self._data

    def get(self, key: str, default: Any = None) -> Any:
        try:
            return self[key]
        except MissingParamError:
            return default

    def to_dict(self) -> dict:
        """Plain (deep-copied) data of the readable part."""
        return json.loads(json.dumps({k: self._data[k] for k in self}))

    def __repr__(self) -> str:
        return f"ConfigView({self.to_dict()!r})"

    def __reduce__(self):
        # Pickling (e.g. passing cfg to ctx.map) yields plain data: workers get values, not views.
        return (dict, (self.to_dict(),))
