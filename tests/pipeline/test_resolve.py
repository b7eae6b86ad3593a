"""pipeline.yaml's `resolve:`: settings a machine decides are resolved before any key is built,
so a key names the computation the machine actually does (a shared cache never serves bf16
weights as the fp32 computation)."""

from __future__ import annotations

import pytest

from singer.machine import precision
from singer.pipeline.engine import Project
from singer.pipeline.errors import PipelineError


def _resolving(toy, target: str = "stages.toy_machine:width") -> None:
    (toy / "stages" / "toy_machine.py").write_text(
        "import os\n\ndef width(value):\n"
        "    if value == 'auto':\n        return int(os.environ.get('TOY_MACHINE_WIDTH', '16'))\n"
        "    if not isinstance(value, int):\n        raise ValueError('expected auto or a width')\n"
        "    return value\n")
    text = (toy / "pipeline.yaml").read_text()
    (toy / "pipeline.yaml").write_text(f"resolve:\n  model.width: {target}\n" + text)


def test_a_resolved_setting_enters_the_key_as_this_machine_resolves_it(toy, monkeypatch):
    _resolving(toy)
    stage = lambda p: p.spec.stages["make_numbers"]  # noqa: E731
    here = Project(toy, ["model.width=auto"])
    train = here.spec.stages["train@small"]  # its foreach sets 8: resolved as written
    assert here.params(train)["model"]["width"] == 8
    assert here.config["model"]["width"] == 16
    monkeypatch.setenv("TOY_MACHINE_WIDTH", "32")
    other = Project(toy, ["model.width=auto"])
    assert other.config["model"]["width"] == 32
    assert here.material(stage(here), {}) == other.material(stage(other), {})  # it does not read model
    with pytest.raises(PipelineError, match=r"model.width = 'wide': stages.toy_machine:width: ValueError"):
        Project(toy, ["model.width=wide"])


def test_a_malformed_resolve_section_is_bad_input(toy):
    _resolving(toy, target="not a function")
    with pytest.raises(PipelineError, match="`resolve` must map config paths to 'module:function'"):
        Project(toy)


def test_auto_precision_is_bf16_only_where_the_cpu_flags_say_so(monkeypatch):
    import singer.machine as machine

    monkeypatch.setattr(machine, "cpu_has_bf16", lambda: False)
    assert [precision(v) for v in ("auto", "fp32", "bf16")] == ["fp32", "fp32", "bf16"]
    monkeypatch.setattr(machine, "cpu_has_bf16", lambda: True)
    assert precision("auto") == "bf16"
    with pytest.raises(ValueError, match="expected one of auto, fp32, bf16"):
        precision("fp16")


def test_the_shipped_pipeline_keys_the_resolved_precision():
    from pathlib import Path

    repo = Path(__file__).resolve().parents[2]
    project = Project(repo, ["bc.precision=auto"])
    resolved = project.params(project.spec.stages["bc@plain"])["bc"]["precision"]
    assert resolved == precision("auto") and resolved in ("fp32", "bf16")
