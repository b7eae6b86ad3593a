"""The engine on the toy project, in process: caching, keys, early cutoff, variants, failures."""

from __future__ import annotations

import json
import stat

import pytest

from singer.pipeline.engine import Project, assess, run_pipeline
from singer.pipeline.errors import PipelineError
from singer.store import Store, sha256_file

ALL = ["make_numbers", "square", "train@small", "train@large", "evaluate@small", "evaluate@large", "compare", "rounds"]


def test_first_run_runs_everything_then_all_cached(toy, calls, run_statuses):
    first = run_statuses(toy)
    assert list(first) == ALL
    assert set(first.values()) == {"ran"}
    executed = calls(toy)
    second = run_statuses(toy)
    assert set(second.values()) == {"cached"}
    assert calls(toy) == executed  # nothing executed again


def test_outputs_are_read_only_objects_named_by_their_hash(toy, run_statuses):
    run_statuses(toy)
    store = Store(toy / "artifacts")
    objects = list(store.iter_objects())
    assert objects
    for digest, path in objects:
        assert sha256_file(path) == digest
        assert not path.stat().st_mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH)
    assert not any((toy / "artifacts" / "staging").iterdir())


def test_param_change_reruns_exactly_the_dependents(toy, run_statuses):
    run_statuses(toy)
    statuses = run_statuses(toy, "square.power=3")
    ran = {s for s, v in statuses.items() if v == "ran"}
    assert ran == {"square", "train@small", "train@large", "evaluate@small", "evaluate@large", "compare"}
    assert statuses["make_numbers"] == statuses["rounds"] == "cached"


def test_publish_folder_shows_this_runs_outputs_even_when_cached(toy, run_statuses):
    published = toy / "reports" / "square" / "squares.parquet"
    run_statuses(toy)
    first = published.read_bytes()
    assert run_statuses(toy, "square.power=3")["square"] == "ran"
    cubes = published.read_bytes()
    assert cubes != first
    # Back to the first config: every stage comes from the cache, and the folder follows.
    assert run_statuses(toy)["square"] == "cached"
    assert published.read_bytes() == first
    assert published.stat().st_mode & 0o200  # a plain writable copy, not the read-only object
    assert sorted(p.name for p in published.parent.iterdir()) == ["squares.parquet"]


def test_status_names_the_changed_param(toy, run_statuses):
    run_statuses(toy)
    rows = {a.stage: a for a in assess(Project(toy, ["square.power=3"]))}
    assert rows["make_numbers"].state == "fresh"
    assert rows["square"].state == "stale"
    assert "param square.power changed: 2 -> 3" in rows["square"].reasons
    assert any("upstream square" in r for r in rows["train@small"].reasons)


def test_a_stage_whose_last_param_goes_names_only_that_param(toy, run_statuses):
    """compare declares no params; with `params: [evaluate]` added and then removed, the reason
    names evaluate.threshold, not an empty path."""
    path = toy / "pipeline.yaml"
    text = path.read_text()
    path.write_text(text.replace("    deps: [evaluate@*.score]\n", "    params: [evaluate]\n    deps: [evaluate@*.score]\n"))
    run_statuses(toy)
    path.write_text(text)
    reasons = {a.stage: a for a in assess(Project(toy))}["compare"].reasons
    assert [r for r in reasons if r.startswith("param ")] == ["param evaluate.threshold removed (was 0.5)"], reasons


def test_code_edit_makes_every_stage_whose_closure_holds_it_stale(toy, run_statuses):
    run_statuses(toy)
    source = toy / "stages" / "toy.py"
    source.write_text(source.read_text() + "\n# an edit that changes no behaviour\n")
    rows = {a.stage: a for a in assess(Project(toy))}
    # Every toy stage runs from stages/toy.py, `code:` or not (train declares none): the
    # closure is traced from the run module, not read from a hand-kept list.
    assert all(row.state == "stale" for row in rows.values())
    assert "code stages/toy.py changed" in rows["make_numbers"].reasons
    assert "code stages/toy.py changed" in rows["train@small"].reasons
    statuses = run_statuses(toy)
    assert set(statuses.values()) == {"ran"}


def test_early_cutoff_same_bytes_leave_downstream_cached(toy, calls, run_statuses):
    run_statuses(toy)
    statuses = run_statuses(toy, "numbers.note=changed")
    assert statuses["make_numbers"] == "ran"
    assert all(v == "cached" for s, v in statuses.items() if s != "make_numbers")
    assert calls(toy).count("make_numbers") == 2


def test_foreach_variants_get_their_overrides_and_variant_deps(toy, run_statuses):
    statuses = run_statuses(toy, "train@small")
    assert statuses == {"make_numbers": "ran", "square": "ran", "train@small": "ran"}
    project = Project(toy)
    spec = project.spec
    assert spec.stages["evaluate@large"].deps == ["train@large.weights", "square.table"]
    assert spec.stages["compare"].deps == ["evaluate@small.score", "evaluate@large.score"]
    assert project.params(spec.stages["train@large"]) == {"model": {"width": 64, "depth": 2}}
    run_statuses(toy)
    store = Store(toy / "artifacts")
    for variant, width in (("small", 8), ("large", 64)):
        record = store.read_record(store.read_ref(f"train@{variant}")["key"])
        weights = json.loads(store.object_path(record["outputs"]["weights"]["hash"]).read_text())
        assert weights["width"] == width
        evaluation = store.read_record(store.read_ref(f"evaluate@{variant}")["key"])
        assert evaluation["inputs"][f"train@{variant}.weights"]["key"] == record["key"]


def test_user_override_does_not_beat_a_variant_override(toy, run_statuses):
    run_statuses(toy, "train")
    statuses = run_statuses(toy, "train", "model.width=5")
    assert statuses["train@small"] == statuses["train@large"] == "cached"


def test_failure_records_error_skips_dependents_and_keeps_finished_stages(toy, run_statuses):
    results = run_pipeline(toy, None, ["square.fail=error"])
    by = {r.stage: r for r in results}
    assert by["square"].status == "failed"
    assert "square was told to fail" in by["square"].error
    assert {by[s].status for s in ["train@small", "evaluate@large", "compare"]} == {"skipped"}
    assert by["make_numbers"].status == by["rounds"].status == "ran"
    store = Store(toy / "artifacts")
    record = store.read_record(by["square"].key)
    assert record["status"] == "failed" and record["outputs"] == {}
    assert record["error"]["type"] == "RuntimeError"
    from singer.pipeline.engine import exit_code

    assert exit_code(results) == 1
    again = run_statuses(toy, "square.fail=error")
    assert again["make_numbers"] == again["rounds"] == "cached"
    assert again["square"] == "failed"


def test_bad_input_exception_from_a_stage_means_exit_2(toy):
    from singer.pipeline.engine import exit_code

    results = run_pipeline(toy, ["square"], ["square.fail=bad_input"])
    assert results[-1].status == "failed" and results[-1].bad_input
    assert exit_code(results) == 2


def test_undeclared_param_access_fails_the_stage(toy):
    (toy / "pipeline.yaml").write_text(
        "stages:\n  peek:\n    run: stages.toy:peek_undeclared\n    code: [stages/toy.py]\n    params: [square]\n"
    )
    (result,) = run_pipeline(toy)
    assert result.status == "failed"
    assert "UndeclaredParamError" in result.error
    assert "'model'" in result.error and "params:" in result.error


def test_same_config_and_seed_give_byte_identical_objects(tmp_path, toy, run_statuses):
    import shutil

    twin = tmp_path / "twin"
    shutil.copytree(toy, twin)
    first = run_pipeline(toy)
    second = run_pipeline(twin)
    assert [(r.stage, r.key, r.outputs) for r in first] == [(r.stage, r.key, r.outputs) for r in second]
    a = {d for d, _ in Store(toy / "artifacts").iter_objects()}
    b = {d for d, _ in Store(twin / "artifacts").iter_objects()}
    outputs = {h for r in first for h in r.outputs.values()}
    assert outputs <= a and outputs <= b


def test_seed_change_changes_every_key(toy):
    first = {r.stage: r.key for r in run_pipeline(toy, ["make_numbers"])}
    second = {r.stage: r.key for r in run_pipeline(toy, ["make_numbers"], ["seed=8"])}
    assert first["make_numbers"] != second["make_numbers"]


def test_force_reruns_a_cached_stage(toy, run_statuses):
    run_statuses(toy)
    statuses = run_statuses(toy, "square", force=["square"])
    assert statuses == {"make_numbers": "cached", "square": "ran"}


def test_process_pool_gives_the_same_bytes_as_inline(tmp_path, toy):
    import shutil

    twin = tmp_path / "twin"
    shutil.copytree(toy, twin)
    inline = run_pipeline(toy, ["square"])
    pooled = run_pipeline(twin, ["square"], ["executor.workers=2"])
    assert inline[-1].status == pooled[-1].status == "ran"
    assert inline[-1].outputs == pooled[-1].outputs


def test_substeps_are_reused_within_the_stage_key(toy, calls, run_statuses):
    run_statuses(toy, "rounds")
    assert [c for c in calls(toy) if c.startswith("rounds:")] == ["rounds:0", "rounds:1", "rounds:2"]
    run_statuses(toy, "rounds", force=["rounds"])
    # the forced rerun has the same stage key, so every sub-step is found finished
    assert [c for c in calls(toy) if c.startswith("rounds:")] == ["rounds:0", "rounds:1", "rounds:2"]
    run_statuses(toy, "rounds", "rounds.count=4")
    assert calls(toy).count("rounds:3") == 1 and calls(toy).count("rounds:0") == 2


def test_missing_output_fails_the_stage(toy):
    (toy / "stages" / "lazy.py").write_text("def run(ctx):\n    pass\n")
    (toy / "pipeline.yaml").write_text("stages:\n  lazy:\n    run: stages.lazy:run\n    outs: {x: x.json}\n")
    (result,) = run_pipeline(toy)
    assert result.status == "failed" and "did not write its output 'x'" in result.error


def test_ctx_input_rejects_undeclared_deps(toy):
    (toy / "stages" / "greedy.py").write_text(
        "def first(ctx):\n    ctx.output('x').write_text('1')\n\n"
        "def second(ctx):\n    ctx.input('square.table')\n"
    )
    (toy / "pipeline.yaml").write_text(
        "stages:\n  a:\n    run: stages.greedy:first\n    outs: {x: x.txt}\n"
        "  b:\n    run: stages.greedy:second\n    deps: [a.x]\n    outs: {y: y.txt}\n"
    )
    results = run_pipeline(toy)
    assert results[-1].status == "failed"
    assert "not in its `deps:`" in results[-1].error


def test_ctx_summary_and_environment_are_recorded(toy):
    results = run_pipeline(toy, ["make_numbers"])
    record = Store(toy / "artifacts").read_record(results[0].key)
    assert record["summary"] == {"rows": 20}
    for field in ("started", "ended", "wall_s", "host", "python", "packages", "code", "params", "inputs"):
        assert field in record
    assert record["params"] == {"numbers": {"count": 20, "note": "plain"}}
    assert "pyarrow" in record["packages"]
    assert set(record["cpu"]) == {"model", "flags"} and record["cpu"]["model"]


def test_profile_override_changes_params(toy):
    project = Project(toy, ["profile=tiny"])
    assert project.params(project.spec.stages["make_numbers"])["numbers"]["count"] == 5


def test_bad_override_is_a_pipeline_error(toy):
    with pytest.raises(PipelineError, match="model.widt"):
        Project(toy, ["model.widt=3"])
    with pytest.raises(PipelineError, match="seed"):
        Project(toy, ["seed=abc"])
