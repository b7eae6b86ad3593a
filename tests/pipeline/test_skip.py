"""`engine.skip` and `optional_deps`: leaving stages out of a run, on the toy project."""

from __future__ import annotations

import json

import pytest

from singer.pipeline.engine import Project, assess
from singer.pipeline.errors import PipelineError
from singer.pipeline.spec import load_spec


def _optional_compare(toy):
    """The toy pipeline with compare's dep on every evaluate variant made optional."""
    path = toy / "pipeline.yaml"
    text = path.read_text()
    assert "deps: [evaluate@*.score]" in text
    path.write_text(text.replace("deps: [evaluate@*.score]", "optional_deps: [evaluate@*.score]"))


def test_leaving_a_stage_out_leaves_out_what_needs_it(toy):
    spec = load_spec(toy, check_imports=False).without(["train@large"])
    assert "train@large" not in spec.stages and "train@small" in spec.stages
    # evaluate@large needs train@large's weights; compare needs every evaluate variant.
    assert spec.skipped == {"train@large": "engine.skip", "evaluate@large": "needs train@large.weights",
                            "compare": "needs evaluate@large.score"}
    assert spec.bases["train"] == ["train@small"]
    assert "rounds" in spec.stages


def test_a_base_name_leaves_out_every_variant(toy):
    spec = load_spec(toy, check_imports=False).without(["evaluate"])
    assert {"evaluate@small", "evaluate@large", "compare"} <= set(spec.skipped)
    assert "evaluate" not in spec.bases


def test_an_optional_dep_is_dropped_and_the_stage_runs_without_it(toy, run_statuses):
    _optional_compare(toy)
    statuses = run_statuses(toy, "+engine.skip=[train@large]")
    assert "train@large" not in statuses and "evaluate@large" not in statuses
    assert statuses["compare"] == "ran"
    assert set(_compare_output_for(toy, "+engine.skip=[train@large]")) == {"small"}
    # The full run is a different key: compare runs again, with both variants.
    full = run_statuses(toy)
    assert full["compare"] == "ran" and full["train@small"] == "cached"
    assert set(_compare_output_for(toy)) == {"small", "large"}
    # And back: the left-out run is cached under its own key.
    assert run_statuses(toy, "+engine.skip=[train@large]")["compare"] == "cached"


def _compare_output_for(toy, *overrides) -> dict:
    project = Project(toy, list(overrides))
    row = [a for a in assess(project, ["compare"]) if a.stage == "compare"][0]
    project.close()
    assert row.state == "fresh"
    return json.loads(project.store.object_path(row.record["outputs"]["table"]["hash"]).read_text())


def test_marking_a_dep_optional_changes_no_key_while_nothing_is_left_out(toy, run_statuses):
    run_statuses(toy)
    _optional_compare(toy)
    assert set(run_statuses(toy).values()) == {"cached"}


def test_has_input_rejects_a_dep_the_stage_never_declared(toy):
    source = toy / "stages" / "toy.py"
    source.write_text(source.read_text().replace('ctx.has_input(f"evaluate@{variant}.score")',
                                                 'ctx.has_input("rounds.final")'))
    from singer.pipeline.engine import run_pipeline

    results = {r.stage: r for r in run_pipeline(toy, ["compare"], [])}
    assert results["compare"].status == "failed"
    assert "asked whether it has input 'rounds.final', which is not in its `deps:`" in results["compare"].error


def test_unknown_or_malformed_skip_is_bad_input(toy):
    with pytest.raises(PipelineError, match="engine.skip names unknown stage 'trian'"):
        Project(toy, ["+engine.skip=[trian]"])
    with pytest.raises(PipelineError, match="engine.skip must be a list of stage names"):
        Project(toy, ["+engine.skip=train"])


def test_asking_to_run_a_left_out_stage_is_an_error(toy):
    project = Project(toy, ["+engine.skip=[train@large]"])
    with pytest.raises(PipelineError, match="'evaluate@large' is left out of this run"):
        project.spec.resolve_targets(["evaluate@large"])
    project.close()


def test_cli_dry_run_and_status_list_what_is_left_out(toy, singer):
    out = singer(toy, "run", "--dry-run", "+engine.skip=[train@large]", check=0).stdout
    assert "evaluate@large  left-out  (needs train@large.weights)" in out
    assert "train@large  left-out  (engine.skip)" in out
    status = singer(toy, "status", "+engine.skip=[train@large]", check=0).stdout
    assert "compare" in status and "left-out" in status
    bad = singer(toy, "run", "+engine.skip=[nope]")
    assert bad.returncode == 2 and "engine.skip names unknown stage 'nope'" in bad.stderr


def test_a_dep_cannot_be_both_required_and_optional(toy):
    path = toy / "pipeline.yaml"
    path.write_text(path.read_text().replace("deps: [evaluate@*.score]",
                                             "deps: [evaluate@*.score]\n    optional_deps: [evaluate@*.score]"))
    with pytest.raises(PipelineError, match="listed in both `deps` and `optional_deps`"):
        load_spec(toy, check_imports=False)


def test_a_variant_may_add_optional_deps_of_its_own(toy, run_statuses):
    """{optional_deps: [...]} in a variant: only that variant waits for, and keys on, the input;
    leaving its stage out keeps the variant, which then runs without it."""
    path = toy / "pipeline.yaml"
    path.write_text(path.read_text().replace(
        "    foreach: [small, large]\n", "    foreach:\n      small: {}\n      large: {optional_deps: [rounds.final]}\n"))
    spec = load_spec(toy, check_imports=False)
    assert spec.stages["evaluate@large"].optional == ["rounds.final"]
    assert "rounds.final" not in spec.stages["evaluate@small"].deps
    kept = spec.without(["rounds"])
    assert "evaluate@large" in kept.stages and "rounds.final" not in kept.stages["evaluate@large"].deps
    run_statuses(toy)
    again = run_statuses(toy, "rounds.count=2")
    assert again["evaluate@large"] == "ran" and again["evaluate@small"] == "cached"


def test_a_variant_dep_cannot_be_both_required_and_optional(toy):
    path = toy / "pipeline.yaml"
    path.write_text(path.read_text().replace(
        "    foreach: [small, large]\n",
        "    foreach:\n      small: {}\n      large: {deps: [rounds.final], optional_deps: [rounds.final]}\n"))
    with pytest.raises(PipelineError, match="evaluate@large.*listed in both `deps` and `optional_deps`"):
        load_spec(toy, check_imports=False)
