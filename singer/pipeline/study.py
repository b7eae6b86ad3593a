"""Studies: the pipeline run once per member (a list of overrides), all in one store, then one
cached aggregate over the members' outputs.

A study is a config file `conf/study/<name>.yaml`:

    members:                 # member name -> Hydra overrides (each member is one `singer run`)
      seed0: [seed=0]
      seed1: [seed=1]
    common: [profile=small]  # optional: overrides every member gets, before its own
    inputs: [evaluate.episodes]   # stage.out of every member that the aggregate reads
    aggregate: singer.report.study:aggregate   # module:function, called as fn(ctx)
    params: {...}            # free-form settings for the aggregate; they enter its key
    publish: reports/study/${name}   # optional: a copy of the aggregate's outputs

Every member's stages are cached as in `singer run`, so adding a member runs only that member.
The aggregate is a run record like a stage's. Its key covers the study's params and members,
the members' input hashes and the aggregate's traced code closure, and it is stored under the
ref `study@<name>`, so `singer lineage study@<name>` walks back through every member's stages.
The engine knows nothing of what the aggregate computes.

The aggregate's `ctx`:
- `ctx.name` is the study name and `ctx.params` its params (plain data).
- `ctx.members` lists the member names, in order.
- `ctx.overrides[member]` holds that member's overrides.
- `ctx.input(member, "stage.out")` gives the path of a member's input.
- `ctx.output(file_name)` gives a path to write (flat names only).
- `ctx.log` is a logger and `ctx.summary` a JSON-able dict.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from singer.pipeline.errors import PipelineError

STUDY_DIR = "conf/study"
FORMAT = "singer.study.v1"
_KEYS = {"name", "members", "common", "inputs", "aggregate", "params", "publish", "desc"}


@dataclass
class StudySpec:
    name: str
    members: dict[str, list[str]]
    inputs: list[str]
    aggregate: str
    params: dict = field(default_factory=dict)
    publish: str | None = None
    desc: str | None = None


def study_names(project_dir) -> list[str]:
    folder = Path(project_dir) / STUDY_DIR
    return sorted(p.stem for p in folder.glob("*.yaml")) if folder.is_dir() else []


def load_study(project_dir, name: str, extra_members: dict[str, list[str]] | None = None) -> StudySpec:
    """Read and check `conf/study/<name>.yaml`; a problem is a PipelineError (exit 2)."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    path = Path(project_dir) / STUDY_DIR / f"{name}.yaml"
    if not path.is_file():
        known = study_names(project_dir)
        raise PipelineError(f"no study '{name}' ({path} does not exist; studies: {', '.join(known) or 'none'})")
    try:
        raw = OmegaConf.load(path)
        if hasattr(raw, "keys") and "name" not in raw:
            raw["name"] = name  # so `publish: reports/study/${name}` resolves
        data = OmegaConf.to_container(raw, resolve=True)
    except (OmegaConfBaseException, ValueError) as error:
        raise PipelineError(f"{path}: {error}") from error
    if not isinstance(data, dict):
        raise PipelineError(f"{path}: a study is a mapping (members, inputs, aggregate, ...)")
    unknown = sorted(set(data) - _KEYS)
    if unknown:
        raise PipelineError(f"{path}: unknown key(s) {unknown} (allowed: {', '.join(sorted(_KEYS))})")
    members = data.get("members")
    if not isinstance(members, dict) or not members:
        raise PipelineError(f"{path}: 'members' must map member names to override lists")
    members = {**members, **(extra_members or {})}
    for member, overrides in members.items():
        if not isinstance(member, str) or not member or "/" in member:
            raise PipelineError(f"{path}: member name {member!r} must be a non-empty string without '/'")
        if not isinstance(overrides, list) or not all(isinstance(o, str) and "=" in o for o in overrides):
            raise PipelineError(f"{path}: member '{member}' needs a list of overrides like [seed=1], got {overrides!r}")
    common = data.get("common") or []
    if not isinstance(common, list) or not all(isinstance(o, str) and "=" in o for o in common):
        raise PipelineError(f"{path}: 'common' must be a list of overrides like [profile=small], got {common!r}")
    # A member's own overrides come last, so they win over the common ones.
    members = {member: [*common, *overrides] for member, overrides in members.items()}
    inputs = data.get("inputs")
    if not isinstance(inputs, list) or not inputs or not all(isinstance(i, str) and "." in i for i in inputs):
        raise PipelineError(f"{path}: 'inputs' must list stage.out names, got {inputs!r}")
    aggregate = data.get("aggregate")
    if not isinstance(aggregate, str) or ":" not in aggregate:
        raise PipelineError(f"{path}: 'aggregate' must be module:function, got {aggregate!r}")
    params = data.get("params") or {}
    if not isinstance(params, dict):
        raise PipelineError(f"{path}: 'params' must be a mapping")
    publish = data.get("publish")
    if publish is not None and (not isinstance(publish, str) or os.path.isabs(publish) or ".." in Path(publish).parts):
        raise PipelineError(f"{path}: 'publish' must be a relative folder inside the project, got {publish!r}")
    desc = data.get("desc")
    if desc is not None and not isinstance(desc, str):
        raise PipelineError(f"{path}: 'desc' must be a string (what the study asks), got {desc!r}")
    return StudySpec(name=str(data.get("name") or name), members=members, inputs=list(inputs),
                     aggregate=aggregate, params=params, publish=publish, desc=desc)


class StudyContext:
    def __init__(self, spec: StudySpec, inputs: dict[str, dict[str, Path]], workdir: Path, log: logging.Logger):
        self.name = spec.name
        self.params = json.loads(json.dumps(spec.params))
        self.members = list(spec.members)
        self.overrides = {m: list(o) for m, o in spec.members.items()}
        self._inputs = inputs
        self._workdir = workdir
        self.log = log
        self.summary: dict = {}

    def input(self, member: str, dep: str) -> Path:
        try:
            return self._inputs[member][dep]
        except KeyError:
            raise PipelineError(f"study input {member}/{dep} is not declared (members: {', '.join(self.members)}; "
                                f"inputs: {', '.join(next(iter(self._inputs.values()), {}))})") from None

    def output(self, file_name: str) -> Path:
        if not file_name or "/" in file_name or file_name.startswith("."):
            raise PipelineError(f"study output {file_name!r} must be a plain file name")
        return self._workdir / file_name


@dataclass
class StudyResult:
    name: str
    status: str                      # ran | cached | failed
    key: str | None
    members: dict[str, int]          # member -> exit code of its run
    outputs: dict[str, str]          # file name -> hash
    seconds: float
    error: str | None = None
    bad_input: bool = False


def _member_inputs(project, results, spec: StudySpec, member: str) -> dict[str, dict]:
    by_stage = {r.stage: r for r in results}
    found = {}
    for dep in spec.inputs:
        stage, out = dep.rsplit(".", 1)
        result = by_stage.get(stage)
        if result is None or result.status not in ("ran", "cached") or out not in result.outputs:
            raise PipelineError(f"study '{spec.name}': member '{member}' has no output {dep} "
                                f"(stage status: {result.status if result else 'not in the pipeline'})")
        found[dep] = {"hash": result.outputs[out], "key": result.key}
    return found


def select_members(spec: StudySpec, only: list[str]) -> StudySpec:
    """The study restricted to the members `only` (in the study's order): the results so far
    of a long study. It is its own study, `<name>-partial`, with its own key, ref and publish
    folder, so it never stands in for the whole."""
    unknown = [m for m in only if m not in spec.members]
    if unknown:
        raise PipelineError(f"study '{spec.name}': unknown member(s) {', '.join(unknown)} "
                            f"(members: {', '.join(spec.members)})")
    if set(only) == set(spec.members):
        return spec
    return StudySpec(name=f"{spec.name}-partial", members={m: o for m, o in spec.members.items() if m in only},
                     inputs=spec.inputs, aggregate=spec.aggregate, params=spec.params,
                     publish=f"{spec.publish}-partial" if spec.publish else None, desc=spec.desc)


def run_study(project_dir, name: str, overrides: list[str] | None = None, *, echo: Callable = print,
              err: Callable = None, extra_members: dict[str, list[str]] | None = None,
              only: list[str] | None = None, publish_to: str | None = None,
              command: str | None = None) -> StudyResult:
    """Run every member (cached per stage), then the aggregate (cached by its key); `only`:
    just those members (`select_members`). `publish_to`: also publish the outputs there with
    their provenance (`singer.pipeline.provenance`), and rebuild that folder's parent index."""
    from singer.pipeline.closure import trace
    from singer.pipeline.engine import Project, Runner, _now, environment, exit_code, key_of
    from singer.store.fsutil import remove_tree

    err = err or (lambda line: print(line, file=sys.stderr))
    t0 = time.perf_counter()
    spec = load_study(project_dir, name, extra_members)
    if only:
        spec = select_members(spec, only)
    overrides = list(overrides or [])
    explicit = None
    if publish_to is not None:
        from singer.pipeline.provenance import publish_folder

        if only and set(only) != set(load_study(project_dir, name, extra_members).members):
            raise PipelineError(f"--publish: a partial study ({', '.join(only)}) is not the study '{name}'; "
                                f"publish the whole study")
        explicit = publish_folder(Path(project_dir), publish_to)
    command = command or " ".join(["singer", "study", name, *overrides])
    stages = [dep.rsplit(".", 1)[0] for dep in spec.inputs]
    stage_keys: list[str] = []  # every stage run the members needed, for the provenance
    member_keys: dict[str, list[str]] = {}  # each member's own stage runs (its wall times in the report)
    member_codes: dict[str, int] = {}
    member_inputs: dict[str, dict[str, dict]] = {}
    store = None
    for index, (member, member_overrides) in enumerate(spec.members.items()):
        echo(f"== study {spec.name}: member {index + 1}/{len(spec.members)} {member}: "
             f"{' '.join(overrides + member_overrides) or '(no overrides)'}")
        project = Project(project_dir, overrides + member_overrides)
        unknown = [s for s in stages if s not in project.spec.stages]
        if unknown:
            project.close()
            raise PipelineError(f"study '{spec.name}': inputs name unknown stage(s) {unknown}")
        store = project.store
        results = Runner(project, echo=echo, err=err).run(stages)
        member_codes[member] = exit_code(results)
        if member_codes[member] != 0:
            return StudyResult(spec.name, "failed", None, member_codes, {}, time.perf_counter() - t0,
                               error=f"member '{member}' failed", bad_input=member_codes[member] == 2)
        member_inputs[member] = _member_inputs(project, results, spec, member)
        member_keys[member] = [r.key for r in results if r.key and r.status in ("ran", "cached")]
        stage_keys += [k for k in member_keys[member] if k not in stage_keys]

    # The aggregate's own closure, traced like a stage's run module.
    base = Project(project_dir, overrides)
    module = spec.aggregate.split(":", 1)[0]
    if base.resolver.file_of(module) is None:
        base.close()
        raise PipelineError(f"study '{spec.name}': aggregate module '{module}' is not a Python file of the project")
    closure = trace(base.resolver, base.import_cache, [module])
    code = {rel: base.store.stat_cache.hash(base.root / rel) for rel in sorted(closure.files)}
    material = {"format": FORMAT, "stage": "study", "variant": spec.name, "run": spec.aggregate,
                "params": spec.params, "members": spec.members, "overrides": overrides,
                "member_inputs": {m: {d: v["hash"] for d, v in deps.items()} for m, deps in member_inputs.items()},
                "code": code}
    key = key_of(material)
    store = base.store
    base.close()
    record = store.read_record(key)
    if store.record_complete(record):
        store.update_ref(f"study@{spec.name}", key, _now())
        outputs = {n: o["hash"] for n, o in record["outputs"].items()}
        _publish(project_dir, spec, store, record, stage_keys, explicit, command, time.perf_counter() - t0, member_keys)
        echo(f"study@{spec.name}  cached  {time.perf_counter() - t0:.2f}s")
        return StudyResult(spec.name, "cached", key, member_codes, outputs, time.perf_counter() - t0)

    workdir = store.new_staging_dir(f"study-{key[:12]}")
    logger = logging.getLogger(f"singer.study.{spec.name}")
    if not logger.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter(f"[study@{spec.name}] %(message)s"))
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
        logger.propagate = False
    started = _now()
    inputs = {m: {d: store.object_path(v["hash"]) for d, v in deps.items()} for m, deps in member_inputs.items()}
    ctx = StudyContext(spec, inputs, workdir, logger)
    error_info = None
    outputs: dict[str, dict] = {}
    try:
        module_name, function = spec.aggregate.split(":", 1)
        import importlib

        fn = getattr(importlib.import_module(module_name), function)
        fn(ctx)
        files = sorted(p for p in workdir.iterdir() if p.is_file())
        if not files:
            raise PipelineError(f"study '{spec.name}': the aggregate wrote no outputs")
        summary = json.loads(json.dumps(ctx.summary, allow_nan=False, default=str))
        for path in files:
            digest, size = store.put_file(path)
            outputs[path.name] = {"hash": digest, "size": size, "file": path.name}
    except Exception as error:  # noqa: BLE001 - recorded, reported, exit 1 or 2
        from singer.pipeline.errors import is_bad_input

        error_info = {"type": type(error).__name__, "message": str(error),
                      "traceback": "".join(traceback.format_exception(error)), "bad_input": is_bad_input(error)}
        summary, outputs = {}, {}
    finally:
        remove_tree(workdir)
    wall = time.perf_counter() - t0
    env = environment()
    record = {**material, "key": key, "status": "failed" if error_info else "ok", "outputs": outputs,
              "inputs": {f"{m}/{d}": v for m, deps in member_inputs.items() for d, v in deps.items()},
              "seed": None, "started": started, "ended": _now(), "wall_s": round(wall, 4), "host": env["host"],
              "cpu": env["cpu"], "platform": env["platform"], "python": env["python"], "packages": env["packages"], "summary": summary}
    if error_info:
        record["error"] = error_info
    store.write_record(key, record)
    if error_info:
        store.mark_ref_failed(f"study@{spec.name}", key, record["ended"])
        text = f"{error_info['type']}: {error_info['message']}" if error_info["bad_input"] else error_info["traceback"]
        err(text.rstrip())
        return StudyResult(spec.name, "failed", key, member_codes, {}, wall, error=text, bad_input=error_info["bad_input"])
    store.update_ref(f"study@{spec.name}", key, record["ended"])
    _publish(project_dir, spec, store, record, stage_keys, explicit, command, time.perf_counter() - t0, member_keys)
    echo(f"study@{spec.name}  ran  {wall:.2f}s")
    return StudyResult(spec.name, "ran", key, member_codes, {n: o["hash"] for n, o in outputs.items()}, wall)


def _publish(project_dir, spec: StudySpec, store, record: dict, stage_keys: list[str], explicit: Path | None,
             command: str, seconds: float, member_keys: dict[str, list[str]] | None = None) -> None:
    """The study's own `publish:` folder and the `--publish` one, each with the provenance
    header; the `--publish` folder's parent gets its index rebuilt."""
    from singer.pipeline.provenance import publish_study, study_provenance, write_index

    root = Path(project_dir)
    folders = [root / spec.publish] if spec.publish else []
    if explicit is not None and explicit not in folders:
        folders.append(explicit)
    if not folders:
        return
    records = [r for r in (store.read_record(k) for k in stage_keys) if r]
    by_key = {r["key"]: r for r in records if r.get("key")}
    members = {m: [by_key[k] for k in keys if k in by_key] for m, keys in (member_keys or {}).items()}
    files = {n: store.object_path(o["hash"]) for n, o in record["outputs"].items()}
    for dest in folders:
        provenance = study_provenance(root, dest, name=spec.name, desc=spec.desc, key=record["key"], record=record,
                                      stage_records=records, command=command, seconds=seconds,
                                      member_records=members)
        publish_study(dest, files, provenance)
    if explicit is not None:
        others = {}
        for other in study_names(project_dir):
            try:
                others[other] = load_study(project_dir, other).desc
            except PipelineError:
                others[other] = None  # a broken study file still gets listed; `singer study` names its fault
        write_index(explicit.parent, others, explicit.parent.relative_to(root.resolve()).as_posix())
