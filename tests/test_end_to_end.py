"""The whole default pipeline at profile=tiny, run the way a user runs it (the CLI)."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import yaml

from singer.pipeline.spec import load_spec


def singer(project: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    env = {**os.environ, "SINGER_STORE": str(project / "artifacts")}
    proc = subprocess.run([sys.executable, "-m", "singer", "--project", str(project), *args], cwd=project,
                          env=env, capture_output=True, text=True, timeout=900)
    if check and proc.returncode != 0:
        raise AssertionError(f"singer {' '.join(args)} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr[-4000:]}")
    return proc


def pipeline_stages(project: Path) -> dict[str, set[str]]:
    """Every stage of the project's pipeline.yaml (foreach expanded to name@variant, `$group`
    entries spliced) -> the stages it depends on directly, optional deps included."""
    spec = load_spec(project, check_imports=False)
    return {name: set(stage.dep_stages) for name, stage in spec.stages.items()}


def report_outs(project: Path) -> dict[str, str]:
    text = (project / "pipeline.yaml").read_text().replace("${variant}", "__VARIANT__")
    return yaml.safe_load(text)["stages"]["report"]["outs"]


def upstream_of(stage: str, stages: dict[str, set[str]]) -> set[str]:
    found, todo = set(), [stage]
    while todo:
        for dep in stages[todo.pop()]:
            if dep not in found:
                found.add(dep)
                todo.append(dep)
    return found


def markdown_tables(text: str) -> list[tuple[list[str], list[list[str]]]]:
    """(header cells, data rows) of every pipe table in `text`."""
    tables, block = [], []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            block.append([cell.strip() for cell in line.strip().strip("|").split("|")])
        elif block:
            tables.append((block[0], block[2:]))
            assert all(re.fullmatch(r":?-+:?", c) for c in block[1]), f"table without a separator row: {block[:2]}"
            block = []
    return tables


# A cell that is a number: "3", "0.2288", "~20.0%", "3.30 m", "0.0% [0.0, 56.1]", "0.2233 (1)", "0 (n/a)".
NUMERIC_CELL = re.compile(r"~?-?\d+(?:\.\d+)?(?:%| m)?(?: \[[^\]]+\])?(?: \([^)]+\))?")
PERCENT_CI = re.compile(r"(-?\d+(?:\.\d+)?)% \[(-?\d+(?:\.\d+)?), (-?\d+(?:\.\d+)?)\]")


@pytest.fixture(scope="module")
def tiny_run(project_copy):
    project = project_copy
    first = singer(project, "run", "profile=tiny", "--json")
    return project, json.loads(first.stdout)


def test_every_stage_runs_and_writes_its_artifacts(tiny_run):
    project, results = tiny_run
    names = [r["stage"] for r in results]
    for stage in ("scene", "expert", "augment", "perception_train", "heatmaps", "bc@plain", "bc@centroid",
                  "dagger@plain", "dagger@centroid", "failures", "iql@full", "iql@head", "eval_bc@plain",
                  "eval_bc@centroid", "eval_dagger@plain", "eval_dagger@centroid", "eval_dagger@verify", "eval_verify",
                  "eval_oracle", "eval_iql@full", "eval_iql@head", "evaluate", "report", "search", "bc@verify",
                  "dagger@verify"):
        assert stage in names
    assert [r["stage"] for r in results if r["status"] != "ran"] == []
    shown = json.loads(singer(project, "show", "evaluate", "profile=tiny", "--json").stdout)
    episodes = next(o for o in shown["outputs"] if o["name"] == "episodes")
    assert episodes["rows"] > 0 and "outcome" in episodes["columns"]
    # The flight log is the one variant's that declares it (a variant's own `outs`), and evaluate's copy of it.
    logged = {o["name"]: o for o in json.loads(singer(project, "show", "eval_dagger@centroid", "profile=tiny", "--json").stdout)["outputs"]}
    plain = {o["name"] for o in json.loads(singer(project, "show", "eval_dagger@plain", "profile=tiny", "--json").stdout)["outputs"]}
    merged = {o["name"]: o for o in shown["outputs"]}
    assert set(logged) == {"episodes", "mcap"} and plain == {"episodes"}
    assert merged["mcap"]["hash"] == logged["mcap"]["hash"] and logged["mcap"]["channels"]


def test_report_tables_hold_numbers_and_figures_are_drawn(tiny_run):
    project, _ = tiny_run
    latest = project / "reports" / "latest"
    report = (latest / "report.md").read_text()
    for heading in ("## Table 1", "## Table 2", "## Table 3"):
        assert heading in report
    tables = markdown_tables(report)
    assert len(tables) >= 8
    for header, rows in tables:
        assert rows, f"table {header} has no data rows"
        for row in rows:
            assert len(row) == len(header), f"row {row} does not fit header {header}"
        if header[-1] == "sha256":
            assert all(re.fullmatch(r"`[0-9a-f]{64}`", row[-1]) for row in rows), rows
            continue
        for row in rows:
            assert any(NUMERIC_CELL.fullmatch(cell) for cell in row), f"row {row} of table {header} holds no number"
        # Every "p% [lo, hi]" cell is a proportion inside its own Wilson interval.
        for cell in (c for row in rows for c in row):
            for p, lo, hi in PERCENT_CI.findall(cell):
                assert 0.0 <= float(lo) <= float(p) <= float(hi) <= 100.0, cell
    # The episode counts add up to the paper's rows of evaluate.episodes, and the verification
    # table's runs to the rest (dagger@centroid and dagger@verify on the verification regimes,
    # dagger@verify on seen and unseen).
    from singer.report.tables import ALL_POLICIES, REGIMES

    counts = next(rows for header, rows in tables if header == ["Policy", "Regime", "Perception", "Episodes"])
    exported = project / "episodes-export.parquet"
    singer(project, "export", "profile=tiny", "evaluate.episodes", str(exported), check=0)
    rows = pq.read_table(exported, columns=["policy", "regime", "perception"]).to_pylist()
    paper = [r for r in rows if r["policy"] in ALL_POLICIES and r["regime"] in REGIMES]
    assert sum(int(row[3]) for row in counts) == len(paper) > 0
    verification = next(rows for header, rows in tables if header[:3] == ["Policy", "Regime", "Runs"])
    beyond = [r for r in rows if r["perception"] == "learned" and (r["policy"] == "dagger@verify" or r["regime"] not in REGIMES)]
    assert sum(int(row[2]) for row in verification) == len(beyond) + sum(
        r["policy"] == "dagger@centroid" and r["regime"] in ("seen", "unseen") and r["perception"] == "learned" for r in rows)
    assert "## Beyond the paper: search and declared arrival" in report
    absent = sum(r["policy"] == "dagger@verify" and r["regime"] == "absent" and r["perception"] == "learned" for r in rows)
    assert absent > 0 and f"`dagger@verify` on `absent` queries ({absent} flights)" in report

    import matplotlib.image

    figures = [name for name in report_outs(project).values() if name.endswith(".png")]
    assert len(figures) >= 6
    for png in figures:
        assert f"]({png})" in report, f"report.md does not show {png}"
        image = matplotlib.image.imread(str(latest / png))
        assert image.ndim == 3 and min(image.shape[:2]) >= 100, (png, image.shape)
        rgb = image[..., :3].astype(float)
        assert rgb.std() > 0.01, f"{png} is a flat fill"
        assert (rgb.min(axis=2) < 0.95).mean() > 0.01, f"{png} is (nearly) all white"


def test_every_flight_is_judged_under_each_protocol_and_a_protocol_change_reflies_nothing(tiny_run):
    """The evaluate stage judges each flight's trace under paper_text and reference: paper_text
    is the flight's own outcome, both are exact (every trace covers the reference horizon unless
    it ended on a collision or a declaration), and switching protocols re-flies nothing."""
    project, _ = tiny_run
    exported = project / "episodes-judged.parquet"
    singer(project, "export", "profile=tiny", "evaluate.episodes", str(exported))
    rows = pq.read_table(exported).drop_columns(["traj_pos_m"]).to_pylist()
    assert rows
    for r in rows:
        states = len(r["trace_distance_m"])
        assert states >= r["steps"] + 1 and all(len(r[c]) == states for c in r if c.startswith("trace_") and
                                                 c != "trace_end")
        assert (r["outcome@paper_text"], r["final_distance_m@paper_text"]) == (r["outcome"], r["final_distance_m"])
        assert r["judged_step@paper_text"] == r["steps"] and r["exact@paper_text"] and r["exact@reference"]
        assert r["trace_end"] in ("collision", "declared") or states - 1 >= r["reference_steps"]
    report = (project / "reports" / "latest" / "report.md").read_text()
    assert "## Evaluation protocols" in report and report.count("**Judged by `reference`**") == 3
    plan = json.loads(singer(project, "run", "--dry-run", "profile=tiny", "evaluate.protocol=[reference,paper_text]",
                             "--json").stdout)
    assert {r["stage"] for r in plan if r["status"] == "would-run"} == {"evaluate", "report"}


def test_rerun_is_cached_and_lineage_reaches_every_upstream_stage(tiny_run):
    project, _ = tiny_run
    again = json.loads(singer(project, "run", "profile=tiny", "--json").stdout)
    assert [r["stage"] for r in again if r["status"] != "cached"] == []
    tree = json.loads(singer(project, "lineage", "report", "profile=tiny", "--json").stdout)["lineage"]
    keys: dict[str, set[str]] = {}

    def walk(node):
        keys.setdefault(node["name"], set()).add(node["key"])
        if node.get("repeated"):  # already expanded elsewhere in the tree
            return
        for edge in node["inputs"]:
            producer, out = edge["dep"].rsplit(".", 1)
            assert edge["producer"]["name"] == producer
            if not edge["producer"].get("repeated"):
                assert edge["producer"]["outputs"][out]["hash"] == edge["hash"], edge["dep"]
            walk(edge["producer"])

    walk(tree)
    stages = pipeline_stages(project)
    upstream = upstream_of("report", stages)
    assert upstream == set(stages) - {"report"}  # every other stage feeds the report
    assert set(keys) == upstream | {"report"}
    # Each stage appears as the very run that produced this pipeline's outputs.
    run_keys = {r["stage"]: r["key"] for r in again}
    assert keys == {name: {run_keys[name]} for name in keys}
    # The report's artifact table names the hashes it was computed from.
    report = (project / "reports" / "latest" / "report.md").read_text()
    table = next(rows for header, rows in markdown_tables(report) if header == ["Artifact", "sha256"])
    inputs = {edge["dep"]: edge["hash"] for edge in tree["inputs"]}
    assert table and all(inputs[name] == digest.strip("`") for name, digest in table)


def test_the_segmenter_stage_reproduces_byte_for_byte(tiny_run):
    # Its metrics once carried the training's wall time, so no rerun gave the same bytes.
    project, _ = tiny_run
    proc = singer(project, "reproduce", "perception_train", "profile=tiny", "--json", check=False)
    result = json.loads(proc.stdout)
    assert proc.returncode == 0 and result["identical"] is True, result


def test_changing_bc_epochs_reruns_only_bc_and_what_depends_on_it(tiny_run):
    """The ablation workflow: one value changed, and exactly bc and what reads it go stale.
    The whole pipeline's plan comes from a dry run (what the keys say); bc@plain then really
    reruns on the cached upstream, so a stale key is also a stage that runs."""
    project, _ = tiny_run
    epochs = json.loads(singer(project, "show", "bc@plain", "profile=tiny", "--json").stdout)["summary"]["epochs"]
    change = ("profile=tiny", f"bc.epochs={epochs + 1}")
    plan = {r["stage"]: r for r in json.loads(singer(project, "run", "--dry-run", *change, "--json").stdout)}
    rerun = {"bc@plain", "bc@centroid", "bc@verify", "dagger@plain", "dagger@centroid", "dagger@verify", "failures",
             "iql@full", "iql@head", "eval_bc@plain", "eval_bc@centroid", "eval_dagger@plain", "eval_dagger@centroid",
             "eval_dagger@verify", "eval_verify", "eval_oracle", "eval_iql@full", "eval_iql@head", "evaluate", "report"}
    assert {s for s, r in plan.items() if r["status"] == "would-run"} == rerun
    assert any("bc.epochs" in reason for reason in plan["bc@plain"]["reasons"]), plan["bc@plain"]["reasons"]
    statuses = {r["stage"]: r["status"] for r in json.loads(singer(project, "run", "bc@plain", *change, "--json").stdout)}
    assert statuses.pop("bc@plain") == "ran"
    assert set(statuses.values()) == {"cached"} and {"scene", "expert", "augment", "heatmaps"} <= set(statuses)
    summary = json.loads(singer(project, "show", "bc@plain", *change, "--json").stdout)["summary"]
    assert summary["epochs"] == epochs + 1


def test_an_arrival_weight_change_reruns_only_the_verify_variant(tiny_run):
    """verify.arrival_weight is bc@verify's own param: bc@plain and bc@centroid stay cached."""
    project, _ = tiny_run
    # A dry run says what the keys say: running it would only confirm the same statuses.
    statuses = {r["stage"]: r["status"] for r in json.loads(
        singer(project, "run", "--dry-run", "profile=tiny", "verify.arrival_weight=0.5", "--json").stdout)}
    assert statuses["bc@verify"] == "would-run" and statuses["dagger@verify"] == "would-run"
    assert all(statuses[s] == "cached" for s in ("bc@plain", "bc@centroid", "dagger@plain", "dagger@centroid",
                                                 "search", "failures", "iql@full", "iql@head"))


def test_verify_values_rerun_only_the_stages_that_read_them(tiny_run):
    """dagger@verify and evaluate declare the verify keys they read: an evaluation count
    leaves the trained verify policy cached, an absent-demo count reaches it through search."""
    project, _ = tiny_run

    def would_run(*overrides):
        rows = json.loads(singer(project, "run", "--dry-run", "profile=tiny", *overrides, "--json").stdout)
        return {r["stage"] for r in rows if r["status"] == "would-run"}

    assert would_run("verify.search_per_object=2") == {"eval_verify", "evaluate", "report"}
    assert would_run("verify.absent_demos_per_query=1") == {"search", "bc@verify", "dagger@verify", "eval_dagger@verify",
                                                            "eval_verify", "evaluate", "report"}


def test_an_iql_budget_change_reruns_only_that_policy_and_its_flights(tiny_run):
    """Each IQL policy is flown by a stage of its own (eval_iql@full / @head): an IQL ablation
    leaves every other policy's flights cached (eval_bc@*, eval_dagger@*...), and only evaluate
    merges again."""
    project, _ = tiny_run
    rows = json.loads(singer(project, "run", "--dry-run", "profile=tiny", "iql.steps_full=1234", "--json").stdout)
    assert {r["stage"] for r in rows if r["status"] == "would-run"} == {"iql@full", "eval_iql@full", "evaluate",
                                                                           "report"}


def test_a_dagger_or_failure_change_leaves_the_other_policies_flights_cached(tiny_run):
    """The evaluation flies a stage per policy: a DAgger ablation re-flies DAgger's policies (and
    what reads them), never the BC policies; a failure-stage change only dagger@centroid's hard
    regimes, IQL's flights and the oracle re-flight that reads every Table-1 score."""
    project, _ = tiny_run

    def would_run(*overrides):
        rows = json.loads(singer(project, "run", "--dry-run", "profile=tiny", *overrides, "--json").stdout)
        return {r["stage"] for r in rows if r["status"] == "would-run"}

    dagger = would_run("dagger.lr=3.0e-4")
    assert {"eval_dagger@plain", "eval_dagger@centroid", "eval_oracle", "evaluate"} <= dagger
    assert not {"eval_bc@plain", "eval_bc@centroid", "bc@plain", "bc@centroid"} & dagger
    assert would_run("failures.max_hard=3") == {"failures", "iql@full", "iql@head", "eval_dagger@centroid",
                                                "eval_iql@full", "eval_iql@head", "eval_oracle", "evaluate", "report"}


def test_a_two_seed_study_runs_end_to_end(tiny_run):
    """`singer study` on the real pipeline: seed 0 is the fixture's run (cached), seed 1 runs;
    the aggregate has per-seed rows, intervals and one McNemar row per comparison."""
    project, _ = tiny_run
    (project / "conf/study/tiny2.yaml").write_text(
        # seed 1 leaves out the stages no comparison here reads (the verify variant; failures and IQL,
        # whose comparison may be missing in any tiny seed anyway): the study's test, half the run
        "members:\n  seed0: [profile=tiny]\n  seed1: [profile=tiny, seed=1, 'engine.skip=[search,failures]']\n"
        "inputs: [evaluate.episodes]\naggregate: singer.report.study:aggregate\npublish: reports/study/${name}\n"
        "params:\n  perception: learned\n  comparisons:\n"
        "    - [dagger@centroid, bc@centroid, seen]\n")
    result = json.loads(singer(project, "study", "tiny2", "--json").stdout)
    assert result["status"] == "ran" and result["members"] == {"seed0": 0, "seed1": 0}
    folder = project / "reports/study/tiny2"
    variants = json.loads((folder / "variants.json").read_text())
    dagger = next(v for v in variants if v["policy"] == "dagger@centroid" and v["regime"] == "seen")
    assert set(dagger["per_member"]) == {"seed0", "seed1"}
    assert dagger["pooled_ci"][0] <= dagger["pooled"] <= dagger["pooled_ci"][1]
    assert dagger["mean_ci"][0] <= dagger["mean"] <= dagger["mean_ci"][1]
    comparisons = json.loads((folder / "comparisons.json").read_text())
    assert [(c["a"], c["b"], c["regime"]) for c in comparisons] == [("dagger@centroid", "bc@centroid", "seen")]
    assert all(0.0 <= c["p_value"] <= 1.0 and c["seeds"] == 2 for c in comparisons)
    assert "## Paired comparisons" in (folder / "report.md").read_text()
    again = json.loads(singer(project, "study", "tiny2", "--json").stdout)
    assert again["status"] == "cached" and again["key"] == result["key"]
    tree = json.loads(singer(project, "lineage", "study@tiny2", "--json").stdout)["lineage"]
    assert {e["dep"] for e in tree["inputs"]} == {"seed0/evaluate.episodes", "seed1/evaluate.episodes"}
    assert all(e["producer"]["name"] == "evaluate" for e in tree["inputs"])


def test_leaving_stages_out_reruns_only_the_evaluation_and_report_without_them(tiny_run):
    """`engine.skip=[search,failures,dagger@plain]` (what the scale study runs): the verify and
    IQL variants go with their inputs, every kept stage stays cached, and evaluate flies only
    the policies the run has, under a key of its own."""
    project, _ = tiny_run
    skip = "engine.skip=[search,failures,dagger@plain]"
    rows = json.loads(singer(project, "run", "profile=tiny", skip, "--json").stdout)
    statuses = {r["stage"]: r["status"] for r in rows}
    # dagger@centroid's flights lose their hard regimes, and the oracle its dagger@plain candidate:
    # the BC policies' flights stay cached.
    assert {s for s, v in statuses.items() if v == "ran"} == {"eval_dagger@centroid", "eval_oracle", "evaluate",
                                                                "report"}
    assert statuses["eval_bc@plain"] == statuses["eval_bc@centroid"] == "cached"
    assert not {"search", "bc@verify", "dagger@verify", "dagger@plain", "failures", "iql@full", "iql@head",
                "eval_iql@full", "eval_iql@head", "eval_dagger@plain", "eval_dagger@verify", "eval_verify"} & set(statuses)
    exported = project / "episodes-skip.parquet"
    singer(project, "export", "profile=tiny", skip, "evaluate.episodes", str(exported))
    flown = pq.read_table(exported, columns=["policy", "regime"]).to_pylist()
    assert {r["policy"] for r in flown} == {"bc@plain", "bc@centroid", "dagger@centroid"}
    assert {r["regime"] for r in flown} <= {"seen", "unseen"}  # no hard branches, no verification regimes
    report = (project / "reports/latest/report.md").read_text()
    assert "## Beyond the paper" not in report
    # The full run's evaluate is still its own cached key.
    again = {r["stage"]: r["status"] for r in json.loads(singer(project, "run", "profile=tiny", "--json").stdout)}
    assert set(again.values()) == {"cached"}


@pytest.mark.heavy
def test_an_evaluation_stage_on_a_three_node_ray_cluster_flies_the_local_pools_episodes(tiny_run, tmp_path):
    """A head and two worker nodes (one CPU each, each with its own temp dir) on this machine:
    the same evaluation stage, forced, gives the very episodes the local pool gave."""
    import shutil
    import tempfile

    from ray.cluster_utils import Cluster

    project, results = tiny_run
    local = {r["stage"]: r["key"] for r in results}["eval_bc@centroid"]
    record = json.loads((project / "artifacts" / "actions" / f"{local}.json").read_text())
    from ray._common.utils import get_ray_address_file

    temp_dirs = [tempfile.mkdtemp(prefix=f"sgr-e2e{i}-", dir="/tmp") for i in range(3)]  # short: Ray's sockets
    # `Cluster` writes its address where `address=auto` looks for this machine's cluster: put
    # back what was there at once, so no other Ray user here joins the test's cluster.
    address_file = Path(get_ray_address_file(None))
    before = address_file.read_text() if address_file.is_file() else None
    try:
        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "temp_dir": temp_dirs[0]})
    finally:
        if before is None:
            address_file.unlink(missing_ok=True)
        else:
            address_file.write_text(before)
    try:
        for path in temp_dirs[1:]:
            cluster.add_node(num_cpus=1, temp_dir=path)
        cluster.wait_for_nodes()
        forced = singer(project, "run", "eval_bc@centroid", "--force", "eval_bc@centroid", "profile=tiny",
                        "executor=ray", f"executor.address={cluster.address}", "--json")
        row = {r["stage"]: r for r in json.loads(forced.stdout)}["eval_bc@centroid"]
        assert row["status"] == "ran" and row["key"] == local  # the executor is not in the key
        rerun = json.loads((project / "artifacts" / "actions" / f"{local}.json").read_text())
        assert rerun["outputs"]["episodes"]["hash"] == record["outputs"]["episodes"]["hash"]
    finally:
        cluster.shutdown()
        for path in temp_dirs:
            shutil.rmtree(path, ignore_errors=True)
