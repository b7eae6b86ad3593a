"""engine.jobs > 1: independent stale stages run at once in child processes, with the same keys,
records and outputs as a run one stage at a time."""

import json

from singer.pipeline.engine import exit_code, run_pipeline
from singer.store import Store


def _outputs(project, results):
    store = Store.for_project(project)
    return {r.stage: (r.key, store.read_record(r.key)["outputs"]) for r in results if r.key}


def test_concurrent_run_equals_the_sequential_one(toy, calls, tmp_path):
    concurrent = run_pipeline(toy, None, ["+engine.jobs=3"])
    assert {r.status for r in concurrent} == {"ran"}
    done = calls(toy)
    assert sorted(set(done) - {c for c in done if ":" in c}) == sorted(r.stage for r in concurrent)
    assert all(done.count(r.stage) == 1 for r in concurrent)  # each stage ran once, in one child
    # The same pipeline one stage at a time, in a fresh copy: the same keys and output hashes.
    import shutil
    other = tmp_path / "sequential"
    shutil.copytree(toy, other, ignore=shutil.ignore_patterns("artifacts", "reports"))
    sequential = run_pipeline(other, None, [])
    seq = {s: (k, {n: o["hash"] for n, o in outs.items()}) for s, (k, outs) in _outputs(other, sequential).items()}
    con = {s: (k, {n: o["hash"] for n, o in outs.items()}) for s, (k, outs) in _outputs(toy, concurrent).items()}
    assert seq == con
    # A rerun is all cached, whatever jobs says, and the publish folder was filled.
    assert {r.status for r in run_pipeline(toy, None, ["+engine.jobs=3"])} == {"cached"}
    assert {r.status for r in run_pipeline(toy, None, [])} == {"cached"}
    assert (toy / "reports/square/squares.parquet").is_file()


def test_concurrent_failures_skip_dependents_and_keep_exit_codes(toy):
    results = {r.stage: r for r in run_pipeline(toy, None, ["+engine.jobs=2", "square.fail=error"])}
    assert results["make_numbers"].status == "ran" and results["rounds"].status == "ran"
    assert results["square"].status == "failed" and "Traceback" in results["square"].error
    assert all(results[s].status == "skipped" for s in ("train@small", "train@large", "evaluate@small", "compare"))
    assert exit_code(list(results.values())) == 1
    bad = run_pipeline(toy, ["square"], ["+engine.jobs=2", "square.fail=bad_input"])
    assert bad[-1].status == "failed" and bad[-1].bad_input and exit_code(bad) == 2


def test_jobs_must_be_a_positive_integer(toy, singer):
    proc = singer(toy, "run", "+engine.jobs=0")
    assert proc.returncode == 2 and "engine.jobs" in proc.stderr
    out = singer(toy, "run", "+engine.jobs=2", "--json", check=0).stdout
    assert {r["status"] for r in json.loads(out)} == {"ran"}
