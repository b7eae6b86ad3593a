"""Run benchmarks: `python -m bench` (all) or `python -m bench engine render` (some).

Each `bench/bench_<topic>.py` has `main() -> dict`; its result is written to
`bench/results/<cpu-kind>/<topic>.json` (the latest run of that topic on that CPU kind, committed)
with a `_meta` block (host, CPU count, CPU model and SIMD flags, CPU kind, commit, Python, date,
seconds), and docs/measurements.md is regenerated from all results (`bench/measurements.py`).
A result that says `_scratch` (a benchmark run in non-default settings) goes under
`bench/results/scratch/` instead, outside the document and git.
A benchmark that raises is reported and makes the exit status 1; the others still run.
"""

from __future__ import annotations

import datetime
import importlib
import json
import os
import platform
import socket
import sys
import time
import traceback
from pathlib import Path

import singer  # noqa: F401  (sets the reproducible-math environment before a benchmark imports torch)
from bench import measurements
from singer.pipeline.host import cpu_description

HERE = Path(__file__).resolve().parent


def topics() -> list[str]:
    return sorted(p.stem.removeprefix("bench_") for p in HERE.glob("bench_*.py"))


def _summary(result: dict) -> str:
    flat = [f"{key}={value}" for key, value in measurements.flatten(result).items() if not isinstance(value, list)]
    text = ", ".join(flat)
    return text if len(text) <= 300 else text[:297] + "..."


def main(argv: list[str], results_dir: Path = measurements.RESULTS, doc: Path = measurements.DOC) -> int:
    available = topics()
    wanted = argv or available
    unknown = [t for t in wanted if t not in available]
    if unknown:
        print(f"unknown benchmark(s): {', '.join(unknown)} (available: {', '.join(available)})", file=sys.stderr)
        return 2
    if str(HERE.parent) not in sys.path:
        sys.path.insert(0, str(HERE.parent))
    failed = 0
    cpu = cpu_description()
    kind = measurements.cpu_kind(cpu)
    for topic in wanted:
        print(f"== {topic}", flush=True)
        commit = measurements.git_commit(HERE.parent)  # before the run: the code it measures
        start = time.perf_counter()
        try:
            module = importlib.import_module(f"bench.bench_{topic}")
            result = module.main()
        except Exception:
            failed += 1
            traceback.print_exc()
            print(f"{topic}: FAILED", flush=True)
            continue
        seconds = time.perf_counter() - start
        result = dict(result)
        result["_meta"] = {
            "host": socket.gethostname(),
            "cpus": os.cpu_count(),
            "cpu": cpu,
            "cpu_kind": kind,
            "commit": commit,
            "python": platform.python_version(),
            "platform": platform.platform(),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "seconds": round(seconds, 2),
        }
        path = measurements.result_path(results_dir, kind, topic, scratch=bool(result.get("_scratch")))
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=1, sort_keys=True, default=str) + "\n")
        print(f"{topic} ({seconds:.1f}s) -> {path}: {_summary(result)}", flush=True)
    print(f"refreshed {measurements.write(results_dir, doc)}", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
