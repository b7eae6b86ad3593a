"""Fixtures of the remote-cache tests: one SeaweedFS server per module (s3server.py), one
bucket on it, a fresh prefix per test."""

from __future__ import annotations

import sys
import uuid
from pathlib import Path

import pytest

# importlib mode puts no test folder on sys.path; the server helpers live beside this file.
sys.path.insert(0, str(Path(__file__).resolve().parent))

from s3server import start_server, stop_server  # noqa: E402


@pytest.fixture(scope="module")
def s3_server(tmp_path_factory):
    server = start_server(tmp_path_factory.mktemp("seaweedfs"))
    try:
        yield server
    finally:
        stop_server(server.process)


@pytest.fixture(scope="module")
def s3_bucket(s3_server) -> str:
    """One bucket per server: a bucket is a SeaweedFS collection with volumes of its own."""
    return s3_server.new_bucket()


@pytest.fixture
def remote_env(s3_server, s3_bucket, monkeypatch):
    """A fresh prefix in the bucket, the credentials in the environment, and the overrides
    that point a project at it: (url, overrides)."""
    for name, value in s3_server.env().items():
        monkeypatch.setenv(name, value)
    url = f"s3://{s3_bucket}/cache-{uuid.uuid4().hex[:10]}"
    return url, [f"+store.remote={url}", f"+store.endpoint={s3_server.endpoint}"]
