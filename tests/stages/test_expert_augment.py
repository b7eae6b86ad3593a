"""The expert and augment stages at profile=tiny: expert flights succeed, and augmentation
is deterministic for a seed and independent of the number of workers."""

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def run_project(project: Path, store: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "SINGER_STORE": str(store)}
    proc = subprocess.run([sys.executable, "-m", "singer", "--project", str(project), *args], cwd=project, env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    root = tmp_path_factory.mktemp("project")
    for name in ("pipeline.yaml", "conf", "stages"):
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, root / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy(src, root / name)
    os.symlink(ROOT / "singer", root / "singer")
    return root


def samples_digest(project: Path, store: Path, workers: int) -> tuple[str, dict]:
    run_project(project, store, "run", "augment", "profile=tiny", f"executor.workers={workers}")
    out = store.parent / f"samples-{workers}.parquet"
    run_project(project, store, "export", "profile=tiny", "augment.samples", str(out))
    shown = json.loads(run_project(project, store, "show", "expert", "profile=tiny", "--json").stdout)
    return hashlib.sha256(out.read_bytes()).hexdigest(), shown


def test_augment_is_identical_with_one_and_two_workers(project, tmp_path):
    one, shown = samples_digest(project, tmp_path / "store1", 1)
    two, _ = samples_digest(project, tmp_path / "store2", 2)
    assert one == two
    summary = json.dumps(shown)
    assert "branches_failed" in summary


def test_expert_flights_on_tiny_succeed_without_collision(project, tmp_path):
    store = tmp_path / "store"
    run_project(project, store, "run", "expert", "profile=tiny", "executor.workers=1")
    record = json.loads(run_project(project, store, "show", "expert", "profile=tiny", "--json").stdout)
    text = json.dumps(record)
    summary = record.get("summary") or {}
    assert summary, f"no summary in {text[:400]}"
    assert summary["branches_failed"] == 0 and summary["expert_collisions"] == 0
    assert summary["branches_kept"] >= 3


def test_a_tiny_dagger_round_on_ray_matches_the_local_run(project, tmp_path):
    digests = {}
    for executor in ("executor=ray", "executor=local"):
        store = tmp_path / executor.split("=")[1]
        extra = ["executor.workers=2"] if executor == "executor=ray" else ["executor.workers=1"]
        run_project(project, store, "run", "dagger@plain", "profile=tiny", executor, *extra)
        out = tmp_path / f"rounds-{executor}.parquet"
        run_project(project, store, "export", "profile=tiny", "dagger@plain.rounds", str(out))
        digests[executor] = hashlib.sha256(out.read_bytes()).hexdigest()
    assert digests["executor=ray"] == digests["executor=local"]
