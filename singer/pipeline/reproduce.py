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


def reproduce(project, target: str, *, keep: bool = False, echo=None, err=None) -> Reproduction:
    """Recompute `target` (one stage, cached with all its inputs) in a scratch store and
    compare. `project` is an engine Project; its store is only read."""
    from singer.pipeline.engine import Project, Runner, assess

    spec = project.spec
    names = spec.resolve_targets([target])
    if len(names) != 1:
        raise PipelineError(f"reproduce takes one stage; '{target}' names {len(names)}: {', '.join(names)} "
                            f"(name one variant)")
    name = names[0]
    rows = {row.stage: row for row in assess(project, [name])}
    not_cached = [stage for stage, row in rows.items() if row.state != "fresh"]
    if not_cached:
        missing = ", ".join(not_cached)
        raise PipelineError(f"reproduce compares with a cached run, but {missing} "
                            f"{'is' if len(not_cached) == 1 else 'are'} not cached with these settings: "
                            f"run `singer run {name}` (with the same overrides) first")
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
        runner = Runner(sub_project, echo=echo or (lambda line: None), err=err or (lambda line: None), publish=False)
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
