"""pipeline.yaml: parsing, variant expansion and structural validation.

Shape (keys other than these are an error, so a typo never silently disables something)::

    stages:
      NAME:
        run: module:function        # called as fn(ctx); module imported from the project dir
        code: [path, ...]           # optional: extra files or folders (relative to the project)
                                    # in the key; the Python closure of `run` is traced anyway
        params: [dotted.path, ...]  # config subtrees the stage may read (ctx.cfg)
        files: [dotted.path, ...]   # optional: params whose values name files or folders; their
                                    # content hashes enter the key (a folder: its sorted tree)
        deps: [stage.out, ...]      # `stage@variant.out`; `${variant}` = this variant;
                                    # `stage@*.out` = that output of every variant
        optional_deps: [stage.out]  # optional: inputs the stage can run without; when
                                    # `engine.skip` leaves their stage out, it runs without
                                    # them (`ctx.has_input`)
        outs: {name: file.name}     # outputs: name -> file name
        foreach:                    # optional variants: name -> {dotted.key: value} overrides
          small: {model.width: 8}   #   (Hydra override semantics: `+key` adds, groups work)
          big:                      #   or {set: overrides, deps: [...], params: [...],
            set: {model.width: 64}  #   optional_deps: [...], outs: {...}}: deps, params and
            deps: [extra.data]      #   outputs this variant alone adds to the stage's (an
            params: [extra]         #   ablation that needs one more input keeps the other
            outs: {log: run.log}    #   variants' keys as they were)
        desc: free text             # optional
        publish: reports/latest     # optional: after every run that includes the stage, ran
                                    # or cached, copy its outputs into this project folder

A variant is addressed `NAME@VARIANT`, its outputs `NAME@VARIANT.OUT`.

`PipelineSpec.without(names)` leaves stages out (the config's `engine.skip`): a stage whose
required dep comes from a left-out stage is left out too; an optional dep is dropped.

An optional top-level `groups:` names a list once: `groups: {deps: {scene: [scene.ply, scene.meta]},
params: {flight: [sim, camera]}, files: {weights: [model.path]}}`. An entry `$scene` in a stage's (or
a variant's) `deps` / `optional_deps`, `$flight` in `params`, `$weights` in `files` stands for that
list, spliced in place; a group may splice groups of its own kind. Expansion happens before anything
else, so a stage with groups is the same stage as one with the lists written out.

An optional top-level `schema: module:Dataclass` (imported from the project directory) is the
config's type: the engine checks every composed config against it before any stage runs.

An optional top-level `resolve: {config.path: module:function}` names settings a machine
decides (a precision `auto`, say): each function maps the composed value to what it means on
this machine, and that value replaces it before any key is built. A key then names the
computation a machine actually does, so a shared cache never serves one machine's result to
another as the same computation. The functions must be cheap (they run on every command); a
path the composed config does not have is left alone.
"""

from __future__ import annotations

import importlib.util
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import yaml

from singer.pipeline.errors import PipelineError

STAGE_KEYS = {"run", "code", "params", "files", "deps", "optional_deps", "outs", "foreach", "desc", "publish"}
TOP_KEYS = {"stages", "schema", "groups", "resolve"}
# A group's kind (its section under `groups:`) -> the list keys it may be spliced into.
GROUP_KINDS = {"deps": ("deps", "optional_deps"), "params": ("params",), "files": ("files",)}
GROUP_REF_RE = re.compile(r"^\$(?P<name>[A-Za-z_][A-Za-z0-9_\-]*)$")
NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_\-]*$")
RUN_RE = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")
DEP_RE = re.compile(r"^(?P<stage>[A-Za-z_][A-Za-z0-9_\-]*)(@(?P<variant>[A-Za-z0-9_\-]+|\*))?\.(?P<out>[A-Za-z_][\w\-]*)$")

_Loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


_VARIANT_TOKEN = "SINGERVARIANTx9q"


def _restore_variant(value: Any) -> Any:
    if isinstance(value, str):
        return value.replace(_VARIANT_TOKEN, "${variant}")
    if isinstance(value, list):
        return [_restore_variant(v) for v in value]
    if isinstance(value, dict):
        return {_restore_variant(k): _restore_variant(v) for k, v in value.items()}
    return value


def _check_duplicate_keys(node, path: list[str]) -> None:
    """PyYAML keeps the last of two equal keys silently; two outputs with one name must fail."""
    if isinstance(node, yaml.MappingNode):
        seen: dict[str, int] = {}
        for key_node, value_node in node.value:
            key = key_node.value if isinstance(key_node, yaml.ScalarNode) else str(key_node)
            if key in seen:
                where = ".".join(path) or "top level"
                stage = path[1] if len(path) >= 2 and path[0] == "stages" else (key if path == ["stages"] else None)
                raise _fail(
                    stage,
                    f"duplicate key '{key}' in {where} (lines {seen[key] + 1} and {key_node.start_mark.line + 1})",
                )
            seen[key] = key_node.start_mark.line
            _check_duplicate_keys(value_node, path + [key])
    elif isinstance(node, yaml.SequenceNode):
        for index, item in enumerate(node.value):
            _check_duplicate_keys(item, path + [str(index)])


@dataclass
class Stage:
    """One runnable stage: a plain stage, or one variant of a `foreach` stage."""

    name: str  # "train@small" or "square"
    base: str  # "train"
    variant: str | None
    run: str
    code: list[str]
    params: list[str]
    files: list[str]  # params naming files or folders, hashed by content
    deps: list[str]  # resolved: "square.table", "train@small.weights"
    dep_templates: dict[str, str]  # as written -> resolved, for ctx.input lookups
    outs: dict[str, str]
    overrides: dict[str, Any] = field(default_factory=dict)
    desc: str | None = None
    publish: str | None = None  # project-relative folder the outputs are copied to after a run
    optional: list[str] = field(default_factory=list)  # resolved deps from `optional_deps`
    declared: list[str] = field(default_factory=list)  # every resolved dep as written, before `without`

    @property
    def dep_stages(self) -> list[str]:
        return sorted({split_dep(d)[0] for d in self.deps})


def split_dep(dep: str) -> tuple[str, str]:
    """'train@small.weights' -> ('train@small', 'weights')."""
    stage, _, out = dep.rpartition(".")
    return stage, out


@dataclass
class PipelineSpec:
    path: Path
    stages: dict[str, Stage]  # expanded, in topological order
    bases: dict[str, list[str]]  # base name -> its stage names (variants, or itself)
    schema: str | None = None  # "module:attribute" of the config's dataclass schema
    skipped: dict[str, str] = field(default_factory=dict)  # left-out stage -> why (see `without`)
    resolve: dict[str, str] = field(default_factory=dict)  # config path -> "module:function" (per machine)

    def without(self, names: list[str]) -> "PipelineSpec":
        """This pipeline with the stages `names` left out ('train' = every variant). A stage
        that needs an output of a left-out stage is left out too, unless that dep is optional
        (`optional_deps`): then it runs without it, and its key says so (the input is not in it)."""
        if not names:
            return self
        skip: dict[str, str] = {}
        for name in names:
            if name not in self.stages and name not in self.bases:
                raise PipelineError(f"config: engine.skip names unknown stage '{name}' (stages: {', '.join(self.stages)})")
            for one in self.resolve_targets([name]):
                skip[one] = "engine.skip"
        kept: dict[str, Stage] = {}
        for name, stage in self.stages.items():  # topological order: producers are decided first
            if name in skip:
                continue
            needed = [d for d in stage.deps if split_dep(d)[0] in skip and d not in stage.optional]
            if needed:
                skip[name] = f"needs {', '.join(needed)}"
                continue
            dropped = {d for d in stage.deps if split_dep(d)[0] in skip}
            if dropped:
                stage = replace(stage, deps=[d for d in stage.deps if d not in dropped],
                                dep_templates={t: d for t, d in stage.dep_templates.items() if d not in dropped},
                                optional=[d for d in stage.optional if d not in dropped])
            kept[name] = stage
        bases = {b: [n for n in ns if n in kept] for b, ns in self.bases.items()}
        return PipelineSpec(path=self.path, stages=kept, bases={b: ns for b, ns in bases.items() if ns},
                            schema=self.schema, skipped={n: skip[n] for n in self.stages if n in skip},
                            resolve=dict(self.resolve))

    def resolve_targets(self, names: list[str]) -> list[str]:
        """Stage names for CLI targets: 'train' means every variant; 'train@small' one."""
        out: list[str] = []
        for name in names:
            if name in self.stages:
                out.append(name)
            elif name in self.bases:
                out.extend(self.bases[name])
            elif name in self.skipped or any(n.split("@", 1)[0] == name for n in self.skipped):
                raise PipelineError(f"stage '{name}' is left out of this run (engine.skip: "
                                    f"{self.skipped.get(name) or 'its variants are'})")
            else:
                raise PipelineError(f"unknown stage '{name}' (stages: {', '.join(self.stages)})")
        return out

    def ancestors(self, names: list[str]) -> list[str]:
        """`names` and everything they depend on, in topological order."""
        needed: set[str] = set()
        stack = list(names)
        while stack:
            name = stack.pop()
            if name in needed:
                continue
            needed.add(name)
            stack.extend(self.stages[name].dep_stages)
        return [n for n in self.stages if n in needed]

    def descendants(self, name: str) -> set[str]:
        found = {name}
        for other in self.stages.values():  # topological order: one pass suffices
            if any(d in found for d in other.dep_stages):
                found.add(other.name)
        found.discard(name)
        return found


def _fail(stage: str | None, message: str) -> PipelineError:
    return PipelineError(f"pipeline.yaml: stage '{stage}': {message}" if stage else f"pipeline.yaml: {message}")


def _str_list(stage: str, key: str, value: Any) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise _fail(stage, f"`{key}` must be a list of strings, got {value!r}")
    return list(value)


@dataclass
class Group:
    kind: str  # "deps", "params" or "files"
    items: list[str]  # expanded: no `$name` left


def _load_groups(raw: Any) -> dict[str, Group]:
    """`groups:` checked and expanded: every group's list with its own `$name` entries spliced."""
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise _fail(None, f"`groups` must map kinds ({', '.join(GROUP_KINDS)}) to named lists, got {raw!r}")
    unknown = sorted(map(str, set(raw) - set(GROUP_KINDS)))
    if unknown:
        raise _fail(None, f"`groups`: unknown kind(s) {', '.join(unknown)} (kinds: {', '.join(GROUP_KINDS)})")
    kinds: dict[str, str] = {}  # group name -> kind
    lists: dict[str, list[str]] = {}
    for kind, named in raw.items():
        if not isinstance(named, dict):
            raise _fail(None, f"`groups.{kind}` must map group names to lists, got {named!r}")
        for name, items in named.items():
            where = f"groups.{kind}.{name}"
            if not isinstance(name, str) or not NAME_RE.match(name) or name == "variant":
                raise _fail(None, f"{where}: a group name must match [A-Za-z_][A-Za-z0-9_-]* "
                                  f"(and not be 'variant', which `${{variant}}` means)")
            if name in kinds:
                # One `$name` must mean one list, whatever key it stands in.
                raise _fail(None, f"{where}: group '${name}' is already declared in `groups.{kinds[name]}`")
            if not isinstance(items, list) or not all(isinstance(v, str) and v for v in items):
                raise _fail(None, f"`{where}` must be a list of strings, got {items!r}")
            kinds[name], lists[name] = kind, list(items)
    done: dict[str, Group] = {}

    def expand(name: str, path: list[str]) -> Group:
        if name in done:
            return done[name]
        kind, where = kinds[name], f"groups.{kinds[name]}.{name}"
        if name in path:
            cycle = path[path.index(name):] + [name]
            raise _fail(None, f"groups.{kinds[cycle[0]]}.{cycle[0]}: group cycle {' -> '.join('$' + n for n in cycle)}")
        items: list[str] = []
        for item in lists[name]:
            ref = GROUP_REF_RE.match(item)
            if ref is None:
                if item.startswith("$"):
                    raise _fail(None, f"{where}: '{item}' is not a group reference ($name)")
                if item not in items:
                    items.append(item)
                continue
            inner = ref["name"]
            if inner not in kinds:
                raise _fail(None, f"{where}: unknown group '{item}' ({_group_names(kinds, kind)})")
            if kinds[inner] != kind:
                raise _fail(None, f"{where}: '{item}' is a {kinds[inner]} group; a {kind} group splices "
                                  f"{kind} groups only ({_group_names(kinds, kind)})")
            items += [one for one in expand(inner, path + [name]).items if one not in items]
        done[name] = Group(kind, items)
        return done[name]

    for name in lists:
        expand(name, [])
    return done


def _group_names(kinds: dict[str, str], kind: str) -> str:
    names = sorted(n for n, k in kinds.items() if k == kind)
    return f"{kind} groups: {', '.join('$' + n for n in names)}" if names else f"no {kind} groups declared"


def _splice(stage: str, key: str, items: list[str], groups: dict[str, Group]) -> list[str]:
    """`items` with each `$name` replaced by that group's list, in place (a repeat keeps its first place)."""
    kind = next(k for k, keys in GROUP_KINDS.items() if key in keys)
    out: list[str] = []
    for item in items:
        ref = GROUP_REF_RE.match(item)
        if ref is None:
            if item.startswith("$"):
                raise _fail(stage, f"`{key}`: '{item}' is not a group reference ($name)")
            if item not in out:
                out.append(item)
            continue
        group = groups.get(ref["name"])
        kinds = {n: g.kind for n, g in groups.items()}
        if group is None:
            raise _fail(stage, f"`{key}`: unknown group '{item}' ({_group_names(kinds, kind)})")
        if group.kind != kind:
            raise _fail(stage, f"`{key}`: '{item}' is a {group.kind} group; `{key}` takes {kind} groups "
                               f"({_group_names(kinds, kind)})")
        out += [one for one in group.items if one not in out]
    return out


def load_spec(project: Path, check_imports: bool = True) -> PipelineSpec:
    """Parse and validate `<project>/pipeline.yaml` (everything but config params)."""
    path = project / "pipeline.yaml"
    try:
        text = path.read_text()
    except OSError as error:
        raise PipelineError(f"cannot read {path}: {error.strerror}") from None
    # `${variant}` would end a YAML flow list (`deps: [bc@${variant}.weights]`): hide the
    # braces from the YAML parser and put them back in every string afterwards.
    text = text.replace("${variant}", _VARIANT_TOKEN)
    try:
        _check_duplicate_keys(yaml.compose(text, Loader=_Loader), [])
        raw = _restore_variant(yaml.load(text, Loader=_Loader))
    except yaml.YAMLError as error:
        raise PipelineError(f"pipeline.yaml is not valid YAML: {error}".replace(_VARIANT_TOKEN, "${variant}")) from None
    if not isinstance(raw, dict) or "stages" not in raw:
        raise _fail(None, "must be a mapping with a `stages:` key")
    unknown = set(raw) - TOP_KEYS
    if unknown:
        raise _fail(None, f"unknown top-level key(s): {', '.join(sorted(map(str, unknown)))}")
    schema = raw.get("schema")
    if schema is not None and (not isinstance(schema, str) or not RUN_RE.match(schema)):
        raise _fail(None, f"`schema` must be 'module:attribute' (a dataclass), got {schema!r}")
    groups = _load_groups(raw.get("groups"))
    resolve = raw.get("resolve") or {}
    if not isinstance(resolve, dict) or not all(
            isinstance(k, str) and k and isinstance(v, str) and RUN_RE.match(v) for k, v in resolve.items()):
        raise _fail(None, f"`resolve` must map config paths to 'module:function', got {resolve!r}")
    stages_raw = raw["stages"]
    if not isinstance(stages_raw, dict) or not stages_raw:
        raise _fail(None, "`stages:` must be a non-empty mapping")

    # Pass 1: each definition on its own.
    definitions: dict[str, dict] = {}
    for base, body in stages_raw.items():
        if not isinstance(base, str) or not NAME_RE.match(base):
            raise _fail(str(base), "a stage name must match [A-Za-z_][A-Za-z0-9_-]*")
        if not isinstance(body, dict):
            raise _fail(base, "must be a mapping")
        unknown = set(body) - STAGE_KEYS
        if unknown:
            raise _fail(base, f"unknown key(s) {', '.join(sorted(map(str, unknown)))} (allowed: {', '.join(sorted(STAGE_KEYS))})")
        run = body.get("run")
        if not isinstance(run, str) or not RUN_RE.match(run):
            raise _fail(base, f"`run` must be 'module:function', got {run!r}")
        code = _str_list(base, "code", body.get("code"))
        for rel in code:
            if not (project / rel).exists():
                raise _fail(base, f"code path '{rel}' does not exist")
        params = _splice(base, "params", _str_list(base, "params", body.get("params")), groups)
        files = _splice(base, "files", _str_list(base, "files", body.get("files")), groups)
        for dotted in files:
            if not any(dotted == p or dotted.startswith(p + ".") for p in params):
                raise _fail(base, f"`files` entry '{dotted}' is outside the stage's params ({', '.join(params) or 'none'}), "
                                  f"so the stage could not read it")
        deps = _splice(base, "deps", _str_list(base, "deps", body.get("deps")), groups)
        optional_deps = _splice(base, "optional_deps", _str_list(base, "optional_deps", body.get("optional_deps")), groups)
        both = sorted(set(deps) & set(optional_deps))
        if both:
            raise _fail(base, f"{', '.join(both)} listed in both `deps` and `optional_deps`")
        outs = _outs(base, body.get("outs"))
        foreach = body.get("foreach")
        variants: dict[str, dict] | None = None
        if foreach is not None:
            if isinstance(foreach, list):
                foreach = {v: {} for v in foreach}
            if not isinstance(foreach, dict) or not foreach:
                raise _fail(base, "`foreach` must map variant names to override mappings")
            variants = {}
            variant_deps: dict[str, list[str]] = {}
            variant_params: dict[str, list[str]] = {}
            variant_optional: dict[str, list[str]] = {}
            variant_outs: dict[str, dict[str, str]] = {}
            for variant, overrides in foreach.items():
                if not isinstance(variant, str) or not re.match(r"^[A-Za-z0-9_\-]+$", variant):
                    raise _fail(base, f"variant name {variant!r} must match [A-Za-z0-9_-]+")
                if overrides is None:
                    overrides = {}
                extras = {"deps", "params", "optional_deps", "outs"}
                if isinstance(overrides, dict) and overrides and set(overrides) <= {"set", *extras} and (
                        extras & set(overrides) or isinstance(overrides.get("set"), dict)):
                    for key, what in (("deps", "'stage.output'"), ("params", "dotted config"),
                                      ("optional_deps", "'stage.output'")):
                        extra = overrides.get(key) or []
                        if not isinstance(extra, list) or not all(isinstance(x, str) for x in extra):
                            raise _fail(f"{base}@{variant}", f"`{key}` must be a list of {what} strings, got {extra!r}")
                    own = {key: _splice(f"{base}@{variant}", key, list(overrides.get(key) or []), groups)
                           for key in ("deps", "params", "optional_deps")}
                    variant_deps[variant] = own["deps"]
                    variant_params[variant] = own["params"]
                    variant_optional[variant] = own["optional_deps"]
                    own_outs = _outs(f"{base}@{variant}", overrides.get("outs"))
                    clash = sorted(set(own_outs) & set(outs))
                    if clash:
                        raise _fail(f"{base}@{variant}", f"output(s) {', '.join(clash)} already in the stage's `outs`")
                    variant_outs[variant] = own_outs
                    _outs(f"{base}@{variant}", {**outs, **own_outs})  # one file name per output, all told
                    both = sorted(set(deps + variant_deps[variant]) & set(optional_deps + variant_optional[variant]))
                    if both:
                        raise _fail(f"{base}@{variant}", f"{', '.join(both)} listed in both `deps` and `optional_deps`")
                    overrides = overrides.get("set") or {}
                if not isinstance(overrides, dict) or not all(isinstance(k, str) for k in overrides):
                    raise _fail(f"{base}@{variant}", f"overrides must be a mapping of dotted keys, got {overrides!r}")
                variants[variant] = overrides
        elif any("${variant}" in d for d in deps + optional_deps):
            raise _fail(base, "`${variant}` in deps, but the stage has no `foreach`")
        desc = body.get("desc")
        if desc is not None and not isinstance(desc, str):
            raise _fail(base, "`desc` must be a string")
        publish = body.get("publish")
        if publish is not None:
            if not isinstance(publish, str) or not publish.strip():
                raise _fail(base, f"`publish` must be a folder path relative to the project, got {publish!r}")
            rel = Path(publish)
            if rel.is_absolute() or ".." in rel.parts:
                raise _fail(base, f"`publish` must stay inside the project (relative, no '..'), got {publish!r}")
            if variants is not None:
                # Variants would overwrite each other's files in one folder.
                raise _fail(base, "`publish` cannot be used with `foreach`")
        if check_imports:
            _check_run_target(project, base, run)
        definitions[base] = dict(run=run, code=code, params=params, files=files, deps=deps, optional_deps=optional_deps,
                                 outs=outs, variants=variants, desc=desc,
                                 publish=publish, variant_deps=variant_deps if variants is not None else {},
                                 variant_params=variant_params if variants is not None else {},
                                 variant_optional=variant_optional if variants is not None else {},
                                 variant_outs=variant_outs if variants is not None else {})

    # Pass 2: expand variants, resolve deps.
    bases: dict[str, list[str]] = {}
    for base, d in definitions.items():
        bases[base] = [f"{base}@{v}" for v in d["variants"]] if d["variants"] is not None else [base]
    # A wrong dep in a group is reported where it is written (a `${variant}` one only where it is used).
    for name, group in groups.items():
        for dep in group.items if group.kind == "deps" else []:
            if "${variant}" not in dep:
                _expand_dep(None, dep, definitions, bases, where=f"groups.deps.{name}")
    expanded: dict[str, Stage] = {}
    for base, d in definitions.items():
        for name in bases[base]:
            variant = name.split("@", 1)[1] if "@" in name else None
            resolved: list[str] = []
            templates: dict[str, str] = {}
            optional: list[str] = []
            required = d["deps"] + (d["variant_deps"].get(variant, []) if variant else [])
            optional_templates = d["optional_deps"] + (d["variant_optional"].get(variant, []) if variant else [])
            for index, template in enumerate(required + optional_templates):
                is_optional = index >= len(required)
                dep = template.replace("${variant}", variant) if variant else template
                for one in _expand_dep(name, dep, definitions, bases):
                    if one not in resolved:
                        resolved.append(one)
                        if is_optional:  # a dep also required (through another template) stays required
                            optional.append(one)
                    templates.setdefault(template, one)
            expanded[name] = Stage(
                name=name,
                base=base,
                variant=variant,
                run=d["run"],
                code=d["code"],
                params=d["params"] + [p for p in (d["variant_params"].get(variant, []) if variant else [])
                                      if p not in d["params"]],
                files=d["files"],
                deps=resolved,
                dep_templates=templates,
                outs=_outs_of(d, variant),
                overrides=dict(d["variants"][variant]) if variant else {},
                desc=d["desc"],
                publish=d["publish"],
                optional=[o for o in optional if o in resolved],
                declared=list(resolved),
            )
    order = _topological_order(expanded)
    return PipelineSpec(path=path, stages={n: expanded[n] for n in order}, bases=bases, schema=schema,
                        resolve=dict(resolve))


def _expand_dep(stage: str | None, dep: str, definitions: dict, bases: dict, where: str | None = None) -> list[str]:
    """`dep` of `stage` (or of the group at `where`) resolved to the outputs it names."""
    def fail(message: str) -> PipelineError:
        return PipelineError(f"pipeline.yaml: {where}: {message}") if where else _fail(stage, message)

    match = DEP_RE.match(dep)
    if not match:
        raise fail(f"dep '{dep}' must look like 'stage.output' or 'stage@variant.output'")
    base, variant, out = match["stage"], match["variant"], match["out"]
    if base not in definitions:
        raise fail(f"dep '{dep}': unknown stage '{base}'")
    target = definitions[base]
    if target["variants"] is None:
        if out not in target["outs"]:
            raise fail(f"dep '{dep}': stage '{base}' has no output '{out}' "
                       f"(outputs: {', '.join(target['outs']) or 'none'})")
        if variant is not None:
            raise fail(f"dep '{dep}': stage '{base}' has no variants")
        return [f"{base}.{out}"]
    if variant is None:
        if not any(out in _outs_of(target, v) for v in target["variants"]):
            raise fail(f"dep '{dep}': stage '{base}' has no output '{out}' "
                       f"(outputs: {', '.join(target['outs']) or 'none'})")
        raise fail(f"dep '{dep}': stage '{base}' has variants; name one ({', '.join(bases[base])}) or use '{base}@*.{out}'")
    if variant == "*":
        lacking = [v for v in target["variants"] if out not in _outs_of(target, v)]
        if lacking:
            raise fail(f"dep '{dep}': stage '{base}' has no output '{out}' in variant(s) {', '.join(lacking)} "
                       f"(outputs of every variant: {', '.join(target['outs']) or 'none'})")
        return [f"{name}.{out}" for name in bases[base]]
    if variant not in target["variants"]:
        raise fail(f"dep '{dep}': stage '{base}' has no variant '{variant}' (variants: {', '.join(target['variants'])})")
    own = _outs_of(target, variant)
    if out not in own:
        raise fail(f"dep '{dep}': stage '{base}@{variant}' has no output '{out}' (outputs: {', '.join(own) or 'none'})")
    return [f"{base}@{variant}.{out}"]


def _outs_of(definition: dict, variant: str | None) -> dict[str, str]:
    """A stage's outputs, with those its variant adds (pass 1's definition)."""
    return {**definition["outs"], **(definition["variant_outs"].get(variant, {}) if variant else {})}


def _outs(where: str, outs) -> dict[str, str]:
    """`outs:` checked: output names to plain, distinct file names."""
    outs = outs or {}
    if not isinstance(outs, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in outs.items()):
        raise _fail(where, f"`outs` must map output names to file names, got {outs!r}")
    files_seen: dict[str, str] = {}
    for out_name, file_name in outs.items():
        if not re.match(r"^[A-Za-z_][\w\-]*$", out_name):
            raise _fail(where, f"output name '{out_name}' must match [A-Za-z_][A-Za-z0-9_-]*")
        if not file_name or "/" in file_name or file_name in (".", ".."):
            raise _fail(where, f"output '{out_name}': file name '{file_name}' must be a plain file name")
        if file_name in files_seen:
            raise _fail(where, f"outputs '{files_seen[file_name]}' and '{out_name}' have one file name '{file_name}'")
        files_seen[file_name] = out_name
    return dict(outs)


def _topological_order(stages: dict[str, Stage]) -> list[str]:
    """Kahn's algorithm, ties broken by declaration order; a cycle is reported by its path."""
    order: list[str] = []
    state: dict[str, int] = {}  # 1 visiting, 2 done

    def visit(name: str, path: list[str]) -> None:
        if state.get(name) == 2:
            return
        if state.get(name) == 1:
            cycle = path[path.index(name):] + [name]
            raise _fail(cycle[0], f"dependency cycle: {' -> '.join(cycle)}")
        state[name] = 1
        for dep in stages[name].dep_stages:
            visit(dep, path + [name])
        state[name] = 2
        order.append(name)

    for name in stages:
        visit(name, [])
    return order


def _check_run_target(project: Path, stage: str, run: str) -> None:
    """The module must be findable without executing it (cheap: a no-op run imports nothing)."""
    module = run.split(":", 1)[0]
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError) as error:
        raise _fail(stage, f"run target '{run}' does not import: {error}") from None
    if spec is None:
        raise _fail(stage, f"run target '{run}' does not import: no module named '{module}' (looked in {project} and sys.path)")
