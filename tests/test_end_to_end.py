"""The whole default pipeline at profile=tiny, run the way a user runs it (the CLI)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest


def singer(project: Path, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    env = {**os.environ, "SINGER_STORE": str(project / "artifacts")}
    proc = subprocess.run([sys.executable, "-m", "singer", "--project", str(project), *args], cwd=project,
                          env=env, capture_output=True, text=True, timeout=900)
    if check and proc.returncode != 0:
        raise AssertionError(f"singer {' '.join(args)} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr[-4000:]}")
    return proc


@pytest.fixture(scope="module")
def tiny_run(project_copy):
    project = project_copy
    first = singer(project, "run", "profile=tiny", "--json")
    return project, json.loads(first.stdout)


def test_every_stage_runs_and_writes_its_artifacts(tiny_run):
    project, results = tiny_run
    names = [r["stage"] for r in results]
    for stage in ("scene", "expert", "augment", "perception_train", "heatmaps", "bc@plain", "bc@centroid",
                  "dagger@plain", "dagger@centroid", "failures", "iql@full", "iql@head", "evaluate", "report"):
        assert stage in names
    assert [r["stage"] for r in results if r["status"] != "ran"] == []
    shown = json.loads(singer(project, "show", "evaluate", "--json").stdout)
    episodes = next(o for o in shown["outputs"] if o["name"] == "episodes")
    assert episodes["rows"] > 0 and "outcome" in episodes["columns"]


def test_report_has_the_papers_tables(tiny_run):
    project, _ = tiny_run
    report = (project / "reports" / "latest" / "report.md").read_text()
    for heading in ("Table 1", "Table 2", "Table 3", "nseen", "racle"):
        assert heading in report
    for png in ("outcomes.png", "dagger_curve.png", "trajectories.png", "heatmaps.png", "failures.png", "bc_loss.png"):
        assert (project / "reports" / "latest" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_rerun_is_cached_and_lineage_reaches_the_scene(tiny_run):
    project, _ = tiny_run
    again = json.loads(singer(project, "run", "profile=tiny", "--json").stdout)
    assert [r["stage"] for r in again if r["status"] != "cached"] == []
    lineage = singer(project, "lineage", "report", "profile=tiny", "--json").stdout
    assert "scene" in lineage and "evaluate" in lineage


def test_changing_bc_epochs_reruns_only_bc_and_what_depends_on_it(tiny_run):
    project, _ = tiny_run
    epochs = json.loads(singer(project, "show", "bc@plain", "profile=tiny", "--json").stdout)["summary"]["epochs"]
    statuses = {r["stage"]: r["status"]
                for r in json.loads(singer(project, "run", "profile=tiny", f"bc.epochs={epochs + 1}", "--json").stdout)}
    rerun = {"bc@plain", "bc@centroid", "dagger@plain", "dagger@centroid", "failures", "iql@full", "iql@head",
             "evaluate", "report"}
    assert {s for s, v in statuses.items() if v == "ran"} <= rerun
    assert {"bc@plain", "bc@centroid"} <= {s for s, v in statuses.items() if v == "ran"}
    assert all(statuses[s] == "cached" for s in ("scene", "expert", "augment", "perception_train", "heatmaps"))
