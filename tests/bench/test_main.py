"""`python -m bench TOPIC`: one topic's result under its CPU kind, then the document refreshed."""

from __future__ import annotations

import json
import sys
import types

import bench.__main__ as runner
from bench import measurements


def _fake(monkeypatch, result: dict) -> None:
    module = types.ModuleType("bench.bench_fake")
    module.main = lambda: result
    monkeypatch.setitem(sys.modules, "bench.bench_fake", module)
    monkeypatch.setattr(runner, "topics", lambda: ["fake", "other"])
    monkeypatch.setattr(measurements, "git_commit", lambda root=None: "a" * 40 + "-dirty")


def test_one_topic_writes_its_result_and_the_document(tmp_path, monkeypatch):
    _fake(monkeypatch, {"speed_per_s": 4321.5, "nested": {"ms": 1.25}})
    results, doc = tmp_path / "results", tmp_path / "docs" / "measurements.md"
    assert runner.main(["fake"], results, doc) == 0
    written = sorted(p.relative_to(results).as_posix() for p in results.rglob("*.json"))
    kind = measurements.cpu_kind(runner.cpu_description())
    assert written == [f"{measurements.cpu_slug(kind)}/fake.json"]
    meta = json.loads((results / written[0]).read_text())["_meta"]
    assert meta["cpu_kind"] == kind and meta["commit"] == "a" * 40 + "-dirty"
    assert meta["cpu"]["model"] and meta["date"]
    text = doc.read_text()
    assert f"## {kind}" in text and "4,322" in text and "`nested.ms` | 1.25" in text


def test_a_scratch_result_is_kept_apart(tmp_path, monkeypatch):
    _fake(monkeypatch, {"speed_per_s": 77.5, "_scratch": "profiles tiny only"})
    results, doc = tmp_path / "results", tmp_path / "measurements.md"
    assert runner.main(["fake"], results, doc) == 0
    assert [p.relative_to(results).parts[0] for p in results.rglob("*.json")] == [measurements.SCRATCH]
    assert "77.5" not in doc.read_text()


def test_an_unknown_topic_writes_nothing(tmp_path, monkeypatch):
    _fake(monkeypatch, {})
    assert runner.main(["nope"], tmp_path / "results", tmp_path / "m.md") == 2
    assert not (tmp_path / "results").exists() and not (tmp_path / "m.md").exists()
