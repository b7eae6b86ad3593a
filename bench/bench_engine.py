"""Benchmark: the pipeline engine.

* no-op `singer run` on an up-to-date 12-stage pipeline: wall time of the whole command
  (a fresh `python -m singer` process, bytecode cached as on a normal install), median of
  several. Goal: < 0.5 s (DVC: ~0.6 s).
* sha256 ingest of a 1 GiB file: `sha256_file` alone, and `Store.put_file` (hash + rename
  into objects/). The file is sparse, so this measures hashing, not the disk. Goal: >= 1 GB/s.
* engine overhead per stage: a forced in-process run of 12 stages whose bodies write a few
  bytes, divided by 12 (key, staging, logging, hashing, record, ref).
"""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

STAGES = 12
NOOP_REPEATS = 7
GIB = 1024**3
# Judged in docs/measurements.md (bench/measurements.py reads this literal).
GOALS = {
    "noop_run_median_s": ("<", 0.5, "no-op `singer run`, 12 up-to-date stages (s; DVC ~0.6)"),
    "sha256_gb_per_s": (">=", 1.0, "sha256 of a 1 GiB file (GB/s)"),
    "put_file_gb_per_s": (">=", 1.0, "ingest of a 1 GiB file, `Store.put_file` (GB/s)"),
}


def _write_project(root: Path) -> None:
    """12 stages: a source, then layers of three fed by the previous layer, then a sink."""
    (root / "stages").mkdir(parents=True)
    (root / "conf" / "executor").mkdir(parents=True)
    (root / "stages" / "__init__.py").write_text("")
    (root / "stages" / "chain.py").write_text(
        "import json\n\n"
        "def step(ctx):\n"
        "    total = ctx.cfg.p.get(ctx.stage, 0)\n"
        "    for dep in ctx._spec.deps:\n"
        "        total += json.loads(ctx.input(dep).read_text())['total']\n"
        "    ctx.output('out').write_text(json.dumps({'total': total}))\n"
    )
    names = [f"s{i:02d}" for i in range(STAGES)]
    lines = ["stages:"]
    for index, name in enumerate(names):
        if index == 0:
            deps = []
        elif index == STAGES - 1:
            deps = names[index - 3:index]
        else:
            layer_start = 1 + ((index - 1) // 3) * 3
            deps = [names[0]] if layer_start == 1 else names[layer_start - 3:layer_start]
        lines += [
            f"  {name}:",
            "    run: stages.chain:step",
            "    code: [stages/chain.py]",
            "    params: [p]",
            f"    deps: [{', '.join(d + '.out' for d in deps)}]",
            f"    outs: {{out: {name}.json}}",
        ]
    (root / "pipeline.yaml").write_text("\n".join(lines) + "\n")
    params = "\n".join(f"  {n}: {i}" for i, n in enumerate(names))
    (root / "conf" / "config.yaml").write_text(
        f"defaults:\n  - _self_\n  - executor: local\nseed: 0\np:\n{params}\n"
    )
    (root / "conf" / "executor" / "local.yaml").write_text("kind: local\nworkers: 1\n")
    old = time.time() - 60  # outside the stat cache's racy window, as real source files are
    for dirpath, _, files in os.walk(root):
        for name in files:
            os.utime(os.path.join(dirpath, name), (old, old))


def _singer(root: Path, *args: str, bytecode: Path | None = None) -> float:
    repo = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(repo) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    if bytecode is not None:
        # As on a normal install: compiled modules are cached (here in a temp prefix, so the
        # repository is not touched even where PYTHONDONTWRITEBYTECODE is set).
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        env["PYTHONPYCACHEPREFIX"] = str(bytecode)
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "singer", "--project", str(root), *args], check=True,
                   capture_output=True, env=env)
    return time.perf_counter() - start


def bench_noop(root: Path) -> dict:
    bytecode = root.parent / "pycache"
    first = _singer(root, "run", bytecode=bytecode)
    _singer(root, "run", bytecode=bytecode)  # warms the compose, stat and bytecode caches
    times = [_singer(root, "run", bytecode=bytecode) for _ in range(NOOP_REPEATS)]
    uncompiled = [_singer(root, "run") for _ in range(3)]
    startup = statistics.median(
        [_timed([sys.executable, "-c", "pass"]) for _ in range(3)]
    )
    return {
        "noop_run_median_s": round(statistics.median(times), 4),
        "noop_run_min_s": round(min(times), 4),
        "noop_run_max_s": round(max(times), 4),
        "noop_runs": len(times),
        # the same, inheriting this environment (PYTHONDONTWRITEBYTECODE=1 here: every import
        # compiles from source)
        "noop_run_inherited_env_median_s": round(statistics.median(uncompiled), 4),
        "python_startup_s": round(startup, 4),
        "first_cold_run_s": round(first, 3),
        "stages": STAGES,
    }


def _timed(cmd: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    return time.perf_counter() - start


def bench_overhead(root: Path) -> dict:
    from singer.pipeline.engine import Project, Runner

    names = [f"s{i:02d}" for i in range(STAGES)]
    runs = []
    for _ in range(3):
        project = Project(root)
        start = time.perf_counter()
        results = Runner(project, echo=lambda line: None, err=lambda line: None).run(force=names)
        runs.append(time.perf_counter() - start)
        assert all(r.status == "ran" for r in results), [r.status for r in results]
    best = min(runs)
    return {"forced_run_12_stages_s": round(best, 4), "overhead_per_stage_ms": round(best / STAGES * 1000, 2)}


def bench_ingest(tmp: Path) -> dict:
    from singer.store import Store, sha256_file

    store = Store(tmp / "store")
    path = store.new_staging_dir("bench") / "big.bin"
    with open(path, "wb") as handle:
        handle.truncate(GIB)
    import hashlib

    block = bytes(256 * 1024 * 1024)
    start = time.perf_counter()
    hashlib.sha256(block).hexdigest()
    memory_gbps = len(block) / (time.perf_counter() - start) / 1e9
    del block
    try:
        sha256_file(path)  # first pass: page-cache and CPU frequency warm-up
        start = time.perf_counter()
        sha256_file(path)
        hash_s = time.perf_counter() - start
        start = time.perf_counter()
        store.put_file(path)
        put_s = time.perf_counter() - start
    finally:
        shutil.rmtree(tmp / "store", ignore_errors=True)
    return {
        "sha256_1gib_s": round(hash_s, 3),
        "sha256_gb_per_s": round(GIB / hash_s / 1e9, 3),
        "put_file_1gib_s": round(put_s, 3),
        "put_file_gb_per_s": round(GIB / put_s / 1e9, 3),
        "sha256_in_memory_gb_per_s": round(memory_gbps, 3),  # the CPU's ceiling right now
    }


def main() -> dict:
    result: dict = {}
    tmp = Path(tempfile.mkdtemp(prefix="singer-bench-engine-", dir="/tmp"))
    try:
        root = tmp / "project"
        _write_project(root)
        result.update(bench_noop(root))
        result.update(bench_overhead(root))
        result.update(bench_ingest(tmp))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    result["note"] = "measured on a shared, loaded 2-core machine: timings are noisy"
    return result


if __name__ == "__main__":
    import json

    print(json.dumps(main(), indent=1))
