"""`singer reproduce STAGE`: recompute a cached stage from its cached inputs, sub-steps
included, and compare the bytes with the cached run. The cache is left as it was.

The recomputation runs against a scratch store inside the store's staging area: the
upstream stages' run records are copied there and their output objects hard-linked, so they
are cached in the scratch store and only STAGE runs, with none of its sub-steps reused. A
stage is a pure function of its key, so every output and every sub-step file should come out
byte-identical; what differs is named (output, sub-step, file). Nothing here knows what the
stages compute.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

from singer.pipeline.errors import PipelineError
from singer.store import Store
from singer.store.fsutil import remove_tree


@dataclasses.dataclass
class OutputComparison:
    name: str
    cached: str
    recomputed: str | None

    @property
    def identical(self) -> bool:
        return self.cached == self.recomputed


@dataclasses.dataclass
class SubstepComparison:
    name: str
    identity: object
    differing: list[str]  # file names whose bytes differ (or that only one side has)


@dataclasses.dataclass
class Reproduction:
    stage: str
    key: str
    seconds: float
    outputs: list[OutputComparison]
    substeps: list[SubstepComparison]  # only the sub-steps that differ
    substeps_compared: int
    kept: Path | None = None
    error: str | None = None  # the recomputation failed (the cached run did not): its error

    @property
    def identical(self) -> bool:
        return self.error is None and all(o.identical for o in self.outputs) and not self.substeps

    def to_json(self) -> dict:
        return {
            "stage": self.stage, "key": self.key, "identical": self.identical, "seconds": round(self.seconds, 3),
            "outputs": [{"name": o.name, "cached": o.cached, "recomputed": o.recomputed, "identical": o.identical}
                        for o in self.outputs],
            "substeps_compared": self.substeps_compared,
            "substeps_differing": [dataclasses.asdict(s) for s in self.substeps],
            "kept": str(self.kept) if self.kept else None,
            "error": self.error,
        }


def _link_object(source: Store, dest: Store, digest: str) -> None:
    target = dest.object_path(digest)
    if not target.is_file():
        source.materialize(digest, target)


def _one_stage(project, target: str) -> str:
    names = project.spec.resolve_targets([target])
    if len(names) != 1:
        raise PipelineError(f"reproduce takes one stage; '{target}' names {len(names)}: {', '.join(names)} "
                            f"(name one variant)")
    return names[0]


def chosen_run(project, target: str, *, key: str | None = None, latest: bool = False):
    """For `--latest` / `--key`: (a Project composed with the overrides that run was made
    with, its key, a note naming it or None). `project` is closed when it is replaced."""
    from singer.pipeline.engine import Project, assess
    from singer.pipeline.targets import describe_run, differences, pick_run

    if key is not None and latest:
        raise PipelineError("--key and --latest each choose a run; pass one of them")
    name = _one_stage(project, target)
    record = pick_run(project.store, name, key=key, latest=latest)
    rows = assess(project, [name])
    if rows[-1].state == "fresh" and rows[-1].key == record["key"]:
        return project, record["key"], None  # the composed config's own run
    how = "--latest" if latest else f"--key {key}"
    note = (f"note: {name}: {how} picks a run other than this config's, recomputed under the overrides it was made with: "
            f"{describe_run(record, differences(project, rows, name, record))}")
    project.close()
    made_with = list(record.get("overrides") or [])
    try:
        return Project(project.root, made_with, store=project.store), record["key"], note
    except PipelineError as error:
        raise PipelineError(f"run {record['key'][:12]} of {name} was made with overrides that do not compose "
                            f"now ({' '.join(made_with)}): {error}") from None


def reproduce(project, target: str, *, keep: bool = False, echo=None, err=None, key: str | None = None) -> Reproduction:
    """Recompute `target` (one stage, cached with all its inputs) in a scratch store and
    compare. `project` is an engine Project; its store is only read. `key`: the run that is
    meant (`chosen_run`); its key must be the stage's key under `project`."""
    from singer.pipeline.engine import Project, Runner, assess
    from singer.pipeline.targets import differences, not_computed

    name = _one_stage(project, target)
    assessed = assess(project, [name])
    rows = {row.stage: row for row in assessed}
    if key is not None and rows[name].key != key:
        # The run's own overrides give another key now: other code, inputs or files.
        record = project.store.read_record(key) or {"key": key}
        reasons = "; ".join(differences(project, assessed, name, record)) or "its key material differs"
        raise PipelineError(f"run {key[:12]} of {name} cannot be recomputed from this checkout: under the overrides "
                            f"it was made with, {name} has another key now ({reasons}); reproduce recomputes "
                            f"with the code and files as they are")
    if rows[name].state != "fresh":
        raise PipelineError(f"reproduce compares with a cached run: {not_computed(project, assessed, name)}")
    reference = rows[name].record
    store: Store = project.store
    scratch_root = store.new_staging_dir(f"reproduce-{reference['key'][:12]}")
    scratch = Store(scratch_root)
    started = time.perf_counter()
    try:
        for stage, row in rows.items():
            if stage == name:
                continue
            for out in row.record["outputs"].values():
                _link_object(store, scratch, out["hash"])
            scratch.write_record(row.key, row.record)
        sub_project = Project(project.root, list(project.overrides), store=scratch)
        sub_project.jobs = 1  # in this process, against the scratch store
        # publish=False: the project's publish folders keep showing the cached run.
        runner = Runner(sub_project, echo=echo or (lambda line: None), err=err or (lambda line: None), publish=False, remote=False)
        result = {r.stage: r for r in runner.run([name])}[name]
        error = None
        if result.status == "failed":  # e.g. hidden state that makes the stage fail this time
            error = (result.error or "failed").strip()
        elif result.status != "ran":
            raise PipelineError(f"reproduce: stage '{name}' did not run in the scratch store ({result.status})")
        if result.key != reference["key"]:
            raise PipelineError(f"reproduce: the recomputed key {result.key[:12]} is not the cached one "
                                f"{reference['key'][:12]} (did the project change while it ran?)")
        outputs = [OutputComparison(out, meta["hash"], (result.outputs or {}).get(out))
                   for out, meta in sorted(reference["outputs"].items())]
        substeps = []
        keys = list(dict.fromkeys(reference.get("substeps", [])))
        for key in keys:
            mine, theirs = store.read_substep(key) or {}, scratch.read_substep(key) or {}
            files_a, files_b = mine.get("files", {}), theirs.get("files", {})
            differing = sorted(f for f in set(files_a) | set(files_b) if files_a.get(f) != files_b.get(f))
            if differing:
                substeps.append(SubstepComparison(mine.get("name") or theirs.get("name", "?"),
                                                  mine.get("identity", theirs.get("identity")), differing))
        kept = None
        if keep:  # out of staging, which the next run cleans: a store of its own, to export from
            kept = store.root / "reproduced" / f"{name.replace('@', '-')}-{reference['key'][:12]}"
            kept.parent.mkdir(parents=True, exist_ok=True)
            remove_tree(kept)
            scratch_root.rename(kept)
        return Reproduction(name, reference["key"], time.perf_counter() - started, outputs, substeps, len(keys), kept,
                            error)
    finally:
        remove_tree(scratch_root)


def format_text(result: Reproduction) -> list[str]:
    lines = [f"{result.stage}  key {result.key[:12]}  recomputed in {result.seconds:.1f}s from cached inputs, "
             f"{result.substeps_compared} sub-step(s) recomputed too"]
    for out in result.outputs:
        if out.identical:
            lines.append(f"  {out.name}  identical  {out.cached[:12]}")
        else:
            lines.append(f"  {out.name}  DIFFERS    cached {out.cached[:12]}, recomputed {(out.recomputed or 'none')[:12]}")
    for step in result.substeps:
        lines.append(f"  sub-step {step.name} {json.dumps(step.identity, sort_keys=True)}: {', '.join(step.differing)} differ")
    if result.error:
        lines.append("  the recomputation failed:")
        lines.extend("    " + line for line in result.error.splitlines()[-12:])
    if result.kept:
        lines.append(f"  the recomputation is kept in {result.kept}")
    if result.identical:
        lines.append("reproduced: byte-identical")
    elif result.error:
        lines.append("NOT reproduced: the recomputation failed where the cached run succeeded (the cache is unchanged)")
    else:
        lines.append("NOT reproduced: the same key gave different bytes (the cache itself is unchanged)")
    return lines
