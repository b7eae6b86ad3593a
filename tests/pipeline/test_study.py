"""`singer study`: members cached per stage in one store, a cached aggregate in the lineage."""

import json
import subprocess

import pytest

from singer.pipeline.errors import PipelineError
from singer.pipeline.provenance import GENERATED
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
    report = (toy / "reports/study/seeds/report.md").read_text()
    assert report.startswith(GENERATED) and "\n# toy seeds\n" in report  # the provenance header, then the aggregate's

    store = Store.for_project(toy)
    record = store.read_record(store.read_ref(f"study@{STUDY}")["key"])
    assert record["stage"] == "study" and record["variant"] == STUDY and record["status"] == "ok"
    assert set(record["inputs"]) == {"s1/compare.table", "s2/compare.table", "s1/make_numbers.table",
                                     "s2/make_numbers.table"}
    assert "stages/toy_study.py" in record["code"] and record["summary"] == {"members": 2, "verdicts": ["2 members aggregated"]}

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


def _git(project, *args):
    subprocess.run(["git", "-C", str(project), *args], check=True, capture_output=True)


def test_publish_writes_the_report_with_its_provenance_and_the_index(toy, singer):
    _git(toy, "init", "-q")
    _git(toy, "add", ".")
    _git(toy, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "toy")
    head = subprocess.run(["git", "-C", str(toy), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    proc = singer(toy, "study", STUDY, "--publish", "docs/results/seeds", check=0)
    dest = toy / "docs/results/seeds"
    provenance = json.loads((dest / "provenance.json").read_text())
    assert provenance["commit"] == head and provenance["dirty"] == []
    assert provenance["command"] == f"singer study {STUDY} --publish docs/results/seeds"
    # make_numbers and compare per member and what they need: every distinct stage run, all on this CPU
    assert provenance["stage_runs"] >= 4 and list(provenance["cpu"].values()) == [provenance["stage_runs"]]
    assert provenance["verdicts"] == ["2 members aggregated"]
    assert sorted(provenance["files"]) == sorted(["members.json", "report.md", "provenance.json"])
    # each member's stage runs, with their wall times: a run two members share is listed under both
    stages = provenance["member_stages"]
    members = list(load_study(toy, STUDY).members)
    assert list(stages) == members and all(stages[m] for m in members)
    shared = set(stages[members[0]]) & set(stages[members[1]])
    assert sum(len(runs) for runs in stages.values()) - len(shared) <= provenance["stage_runs"]
    assert all(run["wall_s"] >= 0 and len(run["key"]) == 12 for runs in stages.values() for run in runs.values())
    report = (dest / "report.md").read_text()
    assert report.startswith(GENERATED) and f"| commit | {head[:10]} |" in report and "# toy seeds" in report
    assert "| stage | " + " | ".join(members) + " |" in report and "| **total** |" in report
    assert f"`singer study {STUDY} --publish docs/results/seeds`" in report
    index = (toy / "docs/results/README.md").read_text()
    assert index.startswith(GENERATED) and "## [seeds](seeds/report.md)" in index
    assert "- 2 members aggregated" in index and head[:10] in index
    assert "--publish docs/results/NAME" in index and "## Not published here yet" not in index  # seeds is the toy's only study
    # The study's own publish folder carries the same header.
    own = (toy / "reports/study/seeds/report.md").read_text()
    assert own.startswith(GENERATED) and f"| commit | {head[:10]} |" in own

    # A tracked change shows as uncommitted; a file an earlier publish wrote and this one does not is removed,
    # anything else in the folder is left alone.
    (toy / "pipeline.yaml").write_text((toy / "pipeline.yaml").read_text() + "\n")
    (dest / "old.png").write_text("x")
    (dest / "notes.txt").write_text("mine")
    provenance["files"].append("old.png")
    (dest / "provenance.json").write_text(json.dumps(provenance))
    singer(toy, "study", STUDY, "--publish", "docs/results/seeds", check=0)
    again = json.loads((dest / "provenance.json").read_text())
    assert again["dirty"] == ["pipeline.yaml"] and "uncommitted changes in 1 file" in (dest / "report.md").read_text()
    assert not (dest / "old.png").exists() and (dest / "notes.txt").exists()

    # Another study of the project, not yet published, is listed with what it asks and how to publish it.
    (toy / "conf/study/more.yaml").write_text((toy / "conf/study/seeds.yaml").read_text() + "desc: More seeds.\n")
    singer(toy, "study", STUDY, "--publish", "docs/results/seeds", check=0)
    index = (toy / "docs/results/README.md").read_text()
    assert "## Not published here yet" in index
    assert "- `more`: More seeds. `singer study more --publish docs/results/more`" in index


def test_publish_refuses_a_folder_outside_the_project_or_a_partial_study(toy, singer, tmp_path):
    proc = singer(toy, "study", STUDY, "--publish", str(tmp_path / "elsewhere" / "seeds"))
    assert proc.returncode == 2 and "must lie inside the project" in proc.stderr
    proc = singer(toy, "study", STUDY, "--publish", "seeds")
    assert proc.returncode == 2 and "docs/results/NAME" in proc.stderr
    proc = singer(toy, "study", STUDY, "--members", "s1", "--publish", "docs/results/seeds")
    assert proc.returncode == 2 and "partial study" in proc.stderr
    assert not (toy / "docs").exists()
