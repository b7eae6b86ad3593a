"""Stage tests run the repository's pipeline copied by the shared `project_copy` fixture."""

import sys
from pathlib import Path

import pytest

# pytest's importlib mode puts no test folder on sys.path; the helpers module sits here.
sys.path.insert(0, str(Path(__file__).resolve().parent))


@pytest.fixture(scope="module")
def project(project_copy):
    return project_copy

