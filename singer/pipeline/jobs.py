"""`engine.jobs` > 1: stages in child `singer run STAGE` processes, sharing the cores.

A stage whose inputs are ready and whose key is not cached runs in a child process, up to
`jobs` at a time, so independent stages (the two BC variants, the two DAgger variants)
overlap. Each child computes the same key, takes the same lock and writes the same record as
an in-process run, so results and the cache are the same as with jobs = 1; only the wall time
changes.

With the local executor at its default worker count, the children share the cores instead of
each starting a pool as wide as the machine: the engine keeps each child's share in a file
(`core_shares`, rewritten whenever a child starts or ends) and the child's `ctx.map` follows it
(`SharedCoresExecutor`). Two stages at once on 2 cores then run one core each, and a stage left
alone gets both.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path

from singer.pipeline import host
from singer.pipeline.project import key_of
from singer.pipeline.records import StageResult
from singer.pipeline.spec import Stage, split_dep


def run_concurrently(runner, order: list[str], forced: set[str], results: dict[str, StageResult]) -> list[StageResult]:
    """Run `order` (topological) for `runner`, up to `runner.project.jobs` children at a time."""
    import subprocess
    import tempfile

    from singer.pipeline.executor import CORE_SHARE_ENV, core_shares, write_core_share

    spec = runner.project.spec
    pending = list(order)
    running: dict[str, tuple] = {}  # name -> (process, key, t0), in start order
    cores = runner._shared_cores()
    share_dir = Path(tempfile.mkdtemp(prefix="singer-cores-")) if cores else None

    def rebalance(starting: str | None = None) -> None:
        if share_dir is not None:
            names = list(running) + ([starting] if starting else [])
            for stage_name, share in core_shares(cores, names).items():
                write_core_share(share_dir / stage_name, share)

    try:
        while pending or running:
            progressed = False
            for name in list(pending):
                stage = spec.stages[name]
                if any(p not in results for p in stage.dep_stages):
                    continue
                if any(results[p].status in ("failed", "skipped") for p in stage.dep_stages) or any(
                        r.out_of_space for r in results.values()):
                    results[name] = StageResult(name, "skipped", 0.0, None)
                    pending.remove(name)
                    runner._report(stage, results[name])
                    progressed = True
                    continue
                t0 = time.perf_counter()
                inputs = {dep: results[split_dep(dep)[0]].outputs[split_dep(dep)[1]] for dep in stage.deps}
                key = key_of(runner.project.material(stage, inputs))
                cached = None if name in forced else runner._if_cached(stage, key, t0)
                if cached is not None:
                    results[name] = cached
                    pending.remove(name)
                    runner._report(stage, results[name])
                    progressed = True
                    continue
                if len(running) >= runner.project.jobs:
                    continue
                # The child runs its stage in-process (engine.jobs=1; not in any key).
                overrides = [o for o in runner.project.overrides if not o.lstrip("+~").startswith("engine.jobs=")]
                command = [sys.executable, "-m", "singer", "--project", str(runner.project.root), "run", name,
                           *overrides, "++engine.jobs=1", "--json"] + (["--force", name] if name in forced else [])
                from singer.pipeline.executor import _set_pdeathsig

                env = None
                if share_dir is not None:
                    rebalance(starting=name)  # its share is written before it can read it
                    env = {**os.environ, CORE_SHARE_ENV: str(share_dir / name)}
                # The child dies with this run (SIGKILL on Linux), as pool workers do.
                running[name] = (subprocess.Popen(command, stdout=subprocess.PIPE, text=True, env=env,
                                                  preexec_fn=_set_pdeathsig if sys.platform == "linux" else None),
                                 key, t0)
                pending.remove(name)
                progressed = True
            for name, (proc, key, t0) in list(running.items()):
                if proc.poll() is None:
                    continue
                out = proc.stdout.read()
                proc.stdout.close()
                del running[name]
                rebalance()
                results[name] = runner._child_result(spec.stages[name], key, t0, proc.returncode, out)
                runner._report(spec.stages[name], results[name])
                progressed = True
            if not progressed:
                time.sleep(0.05)
    except BaseException:
        for proc, _, _ in running.values():
            proc.terminate()
        for proc, _, _ in running.values():
            proc.wait()
        raise
    finally:
        if share_dir is not None:
            shutil.rmtree(share_dir, ignore_errors=True)
    return [results[n] for n in order]


def shared_cores(project) -> int | None:
    """The cores concurrent children share, or None where the user fixed the worker count
    or the executor is not local (a Ray cluster schedules its own CPUs)."""
    cfg = project.executor_config
    if cfg.get("kind", "local") != "local" or cfg.get("workers") is not None:
        return None
    return host.available_cores()


def child_result(store, stage: Stage, key: str, t0: float, returncode: int, stdout: str) -> StageResult:
    """A child's outcome, from its `--json` rows and the record it wrote for `key`."""
    wall = time.perf_counter() - t0
    try:
        rows = {r["stage"]: r for r in json.loads(stdout or "[]")}
    except ValueError:
        rows = {}
    row = rows.get(stage.name)
    record = store.read_record(key)
    if row is not None and row.get("key") != key:
        return StageResult(stage.name, "failed", wall, key, error=f"the child run computed key {row.get('key')}, "
                           f"this run {key}: the project changed while it ran")
    if row is not None and row["status"] in ("ran", "cached") and store.record_complete(record):
        outputs = {n: o["hash"] for n, o in record["outputs"].items()}
        return StageResult(stage.name, row["status"], wall, key, outputs, source=row.get("source", "local"))
    error = (record or {}).get("error") or {}
    text = f"{error.get('type')}: {error.get('message')}" if error.get("bad_input") else error.get("traceback")
    return StageResult(stage.name, "failed", wall, key,
                       error=text or f"`singer run {stage.name}` exited {returncode}",
                       bad_input=bool(error.get("bad_input")) or returncode == 2)
