"""`singer study`: members cached per stage in one store, a cached aggregate in the lineage."""

import json

import pytest

from singer.pipeline.errors import PipelineError
from singer.pipeline.study import load_study, run_study
from singer.store import Store

STUDY = "seeds"


def _run(project, **kw):
    lines = []
    result = run_study(project, STUDY, echo=lines.append, **kw)
    return result, lines


def _study_calls(calls, project, since):
    return calls(project)[since:]


def test_members_run_once_and_the_aggregate_is_cached(toy, calls):
    result, lines = _run(toy)
    assert result.status == "ran" and result.members == {"s1": 0, "s2": 0}
    done = calls(toy)
    # Every stage upstream of the inputs ran once per member; the aggregate once.
    assert done.count("make_numbers") == 2 and done.count("compare") == 2 and done.count(f"study:{STUDY}") == 1
    assert "rounds" not in done  # not upstream of the study's inputs
    rows = json.loads((toy / "reports/study/seeds/members.json").read_text())
    assert [r["member"] for r in rows] == ["s1", "s2"] and rows[1]["overrides"] == ["seed=2"]
    assert (toy / "reports/study/seeds/report.md").read_text().startswith("# toy seeds")

    store = Store.for_project(toy)
    record = store.read_record(store.read_ref(f"study@{STUDY}")["key"])
    assert record["stage"] == "study" and record["variant"] == STUDY and record["status"] == "ok"
    assert set(record["inputs"]) == {"s1/compare.table", "s2/compare.table", "s1/make_numbers.table",
                                     "s2/make_numbers.table"}
    assert "stages/toy_study.py" in record["code"] and record["summary"] == {"members": 2}

    before = len(calls(toy))
    again, _ = _run(toy)
    assert again.status == "cached" and again.key == result.key and len(calls(toy)) == before

    # A third member later: only its stages run, then the aggregate (its inputs changed).
    third, _ = _run(toy, extra_members={"s3": ["seed=3"]})
    added = calls(toy)[before:]
    assert third.status == "ran" and third.key != result.key
    assert added.count("make_numbers") == 1 and added.count("compare") == 1 and added.count(f"study:{STUDY}") == 1


def test_lineage_of_a_study_reaches_every_member(toy, singer):
    _run(toy)
    tree = json.loads(singer(toy, "lineage", f"study@{STUDY}", "--json", check=0).stdout)["lineage"]
    assert tree["name"] == f"study@{STUDY}"
    producers = {entry["dep"]: entry["producer"]["name"] for entry in tree["inputs"]}
    assert producers["s1/compare.table"] == "compare" and producers["s2/make_numbers.table"] == "make_numbers"
    compare = next(e["producer"] for e in tree["inputs"] if e["dep"] == "s2/compare.table")
    assert compare["seed"] == 2 and {e["dep"] for e in compare["inputs"]} == {"evaluate@small.score", "evaluate@large.score"}
    shown = singer(toy, "show", f"study@{STUDY}.report.md", check=0).stdout
    assert "report.md" in shown


def test_an_edit_to_the_aggregate_reruns_only_the_aggregate(toy, calls):
    first, _ = _run(toy)
    before = len(calls(toy))
    path = toy / "stages/toy_study.py"
    path.write_text(path.read_text().replace('"member": member', '"member": member, "edited": True'))
    second, _ = _run(toy)
    assert second.status == "ran" and second.key != first.key
    assert calls(toy)[before:] == [f"study:{STUDY}"]


def test_bad_studies_are_bad_input(toy, singer):
    with pytest.raises(PipelineError, match="no study 'nope'.*studies: seeds"):
        load_study(toy, "nope")
    bad = toy / "conf/study/bad.yaml"
    bad.write_text("members: {a: [seed=1]}\ninputs: [compare.table]\naggregate: stages.toy_study:aggregate\nmembrs: 1\n")
    with pytest.raises(PipelineError, match="unknown key.*membrs"):
        load_study(toy, "bad")
    bad.write_text("members: {a: seed=1}\ninputs: [compare.table]\naggregate: stages.toy_study:aggregate\n")
    with pytest.raises(PipelineError, match="member 'a' needs a list of overrides"):
        load_study(toy, "bad")
    bad.write_text("members: {a: [seed=1]}\ninputs: [nosuch.table]\naggregate: stages.toy_study:aggregate\n")
    proc = singer(toy, "study", "bad")
    assert proc.returncode == 2 and "unknown stage" in proc.stderr
    proc = singer(toy, "study", "bad", "numbers.count=abc")
    assert proc.returncode == 2


def test_common_overrides_come_before_each_members_own(toy):
    path = toy / "conf/study/shared.yaml"
    path.write_text("members:\n  a: [seed=1]\n  b: [seed=2, numbers.count=5]\ncommon: [numbers.count=9]\n"
                    "inputs: [compare.table]\naggregate: stages.toy_study:aggregate\n")
    spec = load_study(toy, "shared")
    assert spec.members == {"a": ["numbers.count=9", "seed=1"], "b": ["numbers.count=9", "seed=2", "numbers.count=5"]}
    path.write_text("members: {a: [seed=1]}\ncommon: seed=3\ninputs: [compare.table]\n"
                    "aggregate: stages.toy_study:aggregate\n")
    with pytest.raises(PipelineError, match="'common' must be a list of overrides"):
        load_study(toy, "shared")


def test_a_subset_of_members_is_its_own_partial_study(toy, calls):
    result, _ = _run(toy, only=["s2"])
    assert result.status == "ran" and result.name == f"{STUDY}-partial" and result.members == {"s2": 0}
    assert calls(toy).count("make_numbers") == 1  # s1 did not run
    rows = json.loads((toy / f"reports/study/{STUDY}-partial/members.json").read_text())
    assert [r["member"] for r in rows] == ["s2"]
    assert not (toy / f"reports/study/{STUDY}").exists()  # the whole study's folder is not written
    whole, _ = _run(toy, only=["s2", "s1"])  # every member: the study itself
    assert whole.name == STUDY and calls(toy).count("make_numbers") == 2
    with pytest.raises(PipelineError, match="unknown member.*s9"):
        _run(toy, only=["s9"])
