"""Shared fixtures: a fresh copy of the engine's toy project, and ways to run `singer` on it."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from singer.pipeline.scratch import scratch_project

TOY_PROJECT = Path(__file__).parent / "pipeline" / "toy_project"
REPO = Path(__file__).resolve().parents[1]
PROJECT_FILES = ("pipeline.yaml", "conf", "stages")  # what a run of the repository's pipeline reads


@pytest.fixture
def toy(tmp_path, monkeypatch) -> Path:
    """A copy of tests/pipeline/toy_project in tmp_path; $TOY_CALL_LOG counts stage calls."""
    project = tmp_path / "toy"
    shutil.copytree(TOY_PROJECT, project, ignore=shutil.ignore_patterns("artifacts", "__pycache__"))
    monkeypatch.setenv("TOY_CALL_LOG", str(tmp_path / "calls.log"))
    monkeypatch.delenv("SINGER_STORE", raising=False)
    return project


def _calls(project: Path) -> list[str]:
    """Stage (and sub-step) executions logged by the toy stages so far."""
    log = project.parent / "calls.log"
    return log.read_text().split() if log.exists() else []


def _singer(project: Path, *args: str, check: int | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
    """`python -m singer --project PROJECT ARGS...` in a subprocess."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run(
        [sys.executable, "-m", "singer", "--project", str(project), *args],
        capture_output=True, text=True, env=env, timeout=timeout,
    )
    if check is not None:
        assert proc.returncode == check, f"exit {proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}"
    return proc


def _run_statuses(project: Path, *items: str, force=None) -> dict[str, str]:
    """In-process `singer run`: {stage: ran|cached|failed|skipped}."""
    from singer.pipeline.engine import run_pipeline

    targets = [i for i in items if "=" not in i]
    overrides = [i for i in items if "=" in i]
    results = run_pipeline(project, targets or None, overrides, force=force)
    return {r.stage: r.status for r in results}


@pytest.fixture
def calls():
    return _calls


@pytest.fixture
def singer():
    return _singer


@pytest.fixture
def run_statuses():
    return _run_statuses


@pytest.fixture(scope="session")
def tiny_bc(tmp_path_factory):
    """(project, store): one tiny run up to bc@plain (scene, expert, augment, perception,
    heatmaps, bc@plain) that tests copy instead of each building its own (its users share an
    xdist group, so it is built once per test run)."""
    project = scratch_project(REPO, tmp_path_factory.mktemp("tiny-project"), copy=PROJECT_FILES, link=("singer",))
    store = tmp_path_factory.mktemp("tiny-bc") / "store"
    proc = subprocess.run([sys.executable, "-m", "singer", "--project", str(project), "run", "bc@plain",
                           "profile=tiny", "executor.workers=1"], cwd=project, env={**os.environ, "SINGER_STORE": str(store)},
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return project, store


@pytest.fixture(scope="module")
def project_copy(tmp_path_factory) -> Path:
    """A copy of this repository's own pipeline (pipeline.yaml, conf/, stages/) with its
    singer/ linked in, so a test runs the real pipeline without touching the checkout."""
    return scratch_project(REPO, tmp_path_factory.mktemp("project"), copy=PROJECT_FILES, link=("singer",))


# Shared expensive fixtures, by name: tests that use one run on the same xdist worker, so it is
# built once per test run (`make test` runs two workers with --dist loadgroup).
SHARED_RUN_FIXTURES = ("tiny_bc",)


def pytest_collection_modifyitems(config, items):
    """One xdist group per test module (its module-scoped fixtures are built once), except that
    the tests using a shared run fixture form one group across modules."""
    for item in items:
        shared = next((name for name in SHARED_RUN_FIXTURES if name in getattr(item, "fixturenames", ())), None)
        item.add_marker(pytest.mark.xdist_group(shared or item.nodeid.split("::", 1)[0]))
