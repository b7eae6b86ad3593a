"""Fixtures for the report tests; the data lives in report_testdata."""

import pytest
from report_testdata import make_curves, make_episodes, make_rounds, SPEC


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
