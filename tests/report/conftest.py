"""Fixtures for the report tests; the data lives in report_testdata."""

import sys
from pathlib import Path

import pytest

# pytest runs in importlib mode (test basenames repeat across folders), which puts no test
# folder on sys.path; the shared test data module lives beside this file.
sys.path.insert(0, str(Path(__file__).resolve().parent))

from report_testdata import SPEC, make_curves, make_episodes, make_rounds  # noqa: E402


@pytest.fixture
def episodes():
    return make_episodes(SPEC)


@pytest.fixture
def rounds():
    return make_rounds()


@pytest.fixture
def curves():
    return make_curves()


@pytest.fixture
def sources():
    return {"episodes.parquet": "a" * 64, "rounds.parquet": "b" * 64, "curves.parquet": "c" * 64}
