"""A capture as its training tool exported it (tests/data/scan), through `singer scene check` and
every stage of the pipeline at profile=tiny, the way a user brings their own scan."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import yaml

SCAN = Path(__file__).resolve().parent / "data" / "scan"
QUERIES = {"front of the donut", "left of the donut", "right of the donut"}


def singer(project: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "SINGER_STORE": str(project / "artifacts")}
    return subprocess.run([sys.executable, "-m", "singer", "--project", str(project), *args], cwd=project, env=env,
                          capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def scan(project_copy, tmp_path_factory):
    folder = tmp_path_factory.mktemp("scan")
    for name in ("donut.ply", "donut.yaml"):
        shutil.copy(SCAN / name, folder / name)
    return project_copy, folder / "donut.ply"


@pytest.mark.heavy
def test_the_scan_passes_the_check_and_runs_every_stage(scan, tmp_path):
    project, ply = scan
    # every stage of the default pipeline (which leaves the verify variant out, as `make run` does)
    scene = ("scene=ply", f"scene.path={ply}", "profile=tiny", "executor.workers=1", "engine.skip=[search]")
    check = singer(project, "scene", "check", *scene, "--out", str(tmp_path / "check"))
    assert check.returncode == 0, check.stdout + check.stderr[-3000:]
    assert "ok: every start region is free" in check.stdout
    assert "larger than collision_max_scale_m 0.3" in check.stdout
    assert (tmp_path / "check" / "map.png").stat().st_size > 1000
    assert (tmp_path / "check" / "views.png").stat().st_size > 1000
    run = singer(project, "run", *scene, "--json")
    assert run.returncode == 0, run.stderr[-4000:]
    statuses = {r["stage"]: r["status"] for r in json.loads(run.stdout)}
    assert statuses["scene"] == "cached"  # the check ran it
    assert {s for s, status in statuses.items() if status == "failed"} == set()
    assert statuses["report"] == "ran"
    export = tmp_path / "episodes.parquet"
    assert singer(project, "export", "evaluate.episodes", str(export), *scene).returncode == 0
    rows = pq.read_table(export, columns=["query", "regime"]).to_pylist()
    assert {r["query"] for r in rows if r["regime"] == "seen"} == QUERIES


def test_an_impossible_scan_is_named_before_training(scan, tmp_path):
    project, ply = scan
    meta = yaml.safe_load((ply.with_suffix(".yaml")).read_text())
    meta["start_regions"]["seen"] = [[3.9, 3.9, 0.75], [4.05, 4.1, 0.85]]  # on the ring's outer face
    broken = tmp_path / "broken.yaml"
    broken.write_text(yaml.safe_dump(meta))
    proc = singer(project, "scene", "check", "scene=ply", f"scene.path={ply}", f"scene.yaml={broken}",
                  "profile=tiny", "--out", str(tmp_path / "check"))
    assert proc.returncode == 2, proc.stdout + proc.stderr[-3000:]
    assert "start region 'seen' is in collision" in proc.stderr
    meta["regions"][0]["box"]["center"] = [50.0, 50.0, 50.0]
    broken.write_text(yaml.safe_dump(meta))
    proc = singer(project, "scene", "check", "scene=ply", f"scene.path={ply}", f"scene.yaml={broken}",
                  "profile=tiny")
    assert proc.returncode == 2
    assert "regions[0] ('left of the donut') selects no Gaussians" in proc.stderr
