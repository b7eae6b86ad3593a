"""The whole pipeline, as `make run` runs it: wall time and peak memory per profile, and
stage wall times on the small profile.

Each profile runs `singer run profile=P --json` in a scratch copy of the project with its own
store, so nothing in the checkout (artifacts/, reports/latest/) is touched. Peak memory is
the largest resident set of any process of the run (the CLI or a worker), as
`/usr/bin/time -v` reports it. Goals (`GOALS`, from issue 7): small <= 15 min and < 6 GiB,
tiny <= 3 min; issue 11: the default pipeline's no-op run (traced closures) < 0.25 s.

`BENCH_PROFILES=tiny python -m bench stages` runs the quick half alone; such a result is a
scratch one (`_scratch`), kept apart from the latest full run's.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from singer.pipeline.scratch import scratch_project

ROOT = Path(__file__).resolve().parents[1]
PROFILES = ("tiny", "small")
# Judged in docs/measurements.md (bench/measurements.py reads this literal).
GOALS = {
    "small.wall_s": ("<=", 900, "`make run` (profile=small), fresh store: 15 min"),
    "small.peak_rss_gib": ("<", 6.0, "`make run` peak memory, largest process (GiB)"),
    "small.noop_run.median_s": ("<", 0.25, "no-op `singer run` of the default pipeline (s)"),
    "tiny.wall_s": ("<=", 180, "`singer run profile=tiny`, fresh store: 3 min"),
    "tiny.peak_rss_gib": ("<", 6.0, "profile=tiny peak memory, largest process (GiB)"),
}


def _run_profile(profile: str) -> tuple[list[dict], float, float, dict]:
    """(stage results, wall s, peak RSS GiB, bc@centroid summary) of one fresh run."""
    script = (
        "import json, resource, subprocess, sys, time\n"
        "t = time.perf_counter()\n"
        "p = subprocess.run(sys.argv[1:], capture_output=True, text=True)\n"
        "wall = time.perf_counter() - t\n"
        "sys.stderr.write(p.stderr[-2000:])\n"
        "print(json.dumps({'rc': p.returncode, 'stdout': p.stdout, 'wall': wall,\n"
        "                  'maxrss_kb': resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss}))\n")
    with tempfile.TemporaryDirectory() as tmp:
        project = scratch_project(ROOT, Path(tmp) / "project", copy=("pipeline.yaml", "conf", "stages"),
                                  link=("singer",))
        env = {**os.environ, "SINGER_STORE": str(Path(tmp) / "store")}
        singer = [sys.executable, "-m", "singer", "--project", str(project)]
        # A fresh interpreter measures the run alone: RUSAGE_CHILDREN there covers the CLI and
        # every worker it waited for, and nothing this benchmark process ran before.
        proc = subprocess.run([sys.executable, "-c", script, *singer, "run", f"profile={profile}", "--json"],
                              capture_output=True, text=True, env=env, timeout=3600)
        measured = json.loads(proc.stdout)
        if measured["rc"] != 0:
            raise RuntimeError(f"singer run profile={profile} failed ({measured['rc']}): {proc.stderr[-2000:]}")
        shown = subprocess.run([*singer, "show", "bc@centroid", f"profile={profile}", "--json"],
                               capture_output=True, text=True, env=env, timeout=300)
        summary = json.loads(shown.stdout).get("summary", {}) if shown.returncode == 0 else {}
        summary["noop"] = _noop(singer, profile, env, Path(tmp) / "pycache")
    return json.loads(measured["stdout"]), measured["wall"], measured["maxrss_kb"] / 2**20, summary


def _noop(singer: list[str], profile: str, env: dict, bytecode: Path, repeats: int = 7) -> dict:
    """A no-op `singer run` of the default pipeline once everything is cached (traced
    closures, schema check and all), with compiled bytecode as on a normal install."""
    env = {**env, "PYTHONPYCACHEPREFIX": str(bytecode)}
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    times = []
    for index in range(repeats + 1):
        start = time.perf_counter()
        subprocess.run([*singer, "run", f"profile={profile}"], check=True, capture_output=True, env=env, timeout=300)
        if index:  # the first one compiles the bytecode
            times.append(time.perf_counter() - start)
    times.sort()
    return {"median_s": round(times[len(times) // 2], 4), "min_s": round(times[0], 4), "runs": len(times)}


def main(profiles: tuple[str, ...] | None = None) -> dict:
    # BENCH_PROFILES=tiny python -m bench stages: the quick half alone.
    profiles = profiles or tuple(p for p in os.environ.get("BENCH_PROFILES", ",".join(PROFILES)).split(",") if p)
    out: dict = {}
    if tuple(profiles) != PROFILES:
        out["_scratch"] = f"profiles {', '.join(profiles)} only"
    for profile in profiles:
        started = time.perf_counter()
        results, wall, peak_gib, summary = _run_profile(profile)
        seconds = {r["stage"]: round(float(r["seconds"]), 2) for r in results}
        row = {"wall_s": round(wall, 1), "peak_rss_gib": round(peak_gib, 3), "stage_seconds": seconds,
               "bench_s": round(time.perf_counter() - started, 1)}
        row["noop_run"] = summary.pop("noop")
        if summary.get("epochs"):
            # The stage also trains the (cheap, image-free) history net first: an upper bound.
            row["bc_seconds_per_epoch_at_most"] = round(seconds.get("bc@centroid", 0.0) / summary["epochs"], 2)
            row["bc_epochs"] = summary["epochs"]
            row["bc_peak_rss_mb"] = summary.get("peak_rss_mb")
        out[profile] = row
    return out
