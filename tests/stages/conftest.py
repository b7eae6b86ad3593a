"""Fixtures for stage tests: a copy of the project (its singer/ linked) and a CLI runner."""

import os
import shutil
import sys
from pathlib import Path

import pytest

# pytest's importlib mode puts no test folder on sys.path; the helpers module sits here.
sys.path.insert(0, str(Path(__file__).resolve().parent))

from conftest_stages import ROOT  # noqa: E402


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
