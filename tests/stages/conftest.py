"""Stage tests run the repository's pipeline copied by the shared `project_copy` fixture."""

import sys
from pathlib import Path

import pytest

from singer.pipeline.scratch import scratch_project

# pytest's importlib mode puts no test folder on sys.path; the helpers module sits here.
sys.path.insert(0, str(Path(__file__).resolve().parent))


@pytest.fixture(scope="module")
def project(project_copy):
    return project_copy


TINY = ("profile=tiny", "executor.workers=1")


@pytest.fixture(scope="session")
def tiny_bc(tmp_path_factory):
    """(project, store): one tiny run up to bc@plain (scene, expert, augment, perception,
    heatmaps, bc@plain) that the stage tests copy instead of each building its own."""
    from conftest_stages import run_project

    repo = Path(__file__).resolve().parents[2]
    project = scratch_project(repo, tmp_path_factory.mktemp("tiny-project"), copy=("pipeline.yaml", "conf", "stages"),
                              link=("singer",))
    store = tmp_path_factory.mktemp("tiny-bc") / "store"
    run_project(project, store, "run", "bc@plain", *TINY)
    return project, store
