"""Traced code closures, the runtime check, file-valued params and in-process sweeps."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest

from singer.pipeline.closure import ImportCache, Resolver, imported_names, trace
from singer.pipeline.engine import Project, Runner, assess, exit_code
from singer.pipeline.errors import PipelineError


# ---- the AST walk on its own -------------------------------------------------------------
def test_imported_names_sees_nested_relative_and_literal_imports():
    source = textwrap.dedent("""
        import os
        import pkg.sub.leaf as leaf
        from . import sibling
        from .inner import thing
        from ..up import other
        def later():
            from pkg.late import fn
            import importlib
            importlib.import_module("pkg.dynamic_literal")
        class K:
            def m(self):
                import numpy
    """).encode()
    names = imported_names(source, "top.mid.mod", is_package=False)
    for expected in ("os", "pkg", "pkg.sub", "pkg.sub.leaf", "top.mid.sibling", "top.mid.inner",
                     "top.mid.inner.thing", "top.up", "top.up.other", "pkg.late", "pkg.late.fn",
                     "pkg.dynamic_literal", "numpy"):
        assert expected in names, expected
    # In a package's __init__, `from . import x` is relative to the package itself.
    assert "top.mid.x" in imported_names(b"from . import x\n", "top.mid", is_package=True)


def test_top_level_bindings_name_what_a_run_target_can_call():
    import ast

    from singer.pipeline.closure import top_level_bindings

    source = "import os.path\nfrom x import y as z\ndef run(ctx): pass\nclass K: pass\nA = B = 1\nc: int = 2\n"
    assert top_level_bindings(ast.parse(source)) == ["A", "B", "K", "c", "os", "run", "z"]
    # A star import or a module __getattr__ may bind anything: "*" keeps the check from failing.
    assert "*" in top_level_bindings(ast.parse("from m import *\n"))
    assert "*" in top_level_bindings(ast.parse("def __getattr__(name): pass\n"))
    # Definitions in any branch of a compound statement count, without giving up on the module.
    branches = ("try:\n    def a(): pass\nexcept ImportError:\n    def b(): pass\n"
                "if X:\n    c = 1\nelse:\n    from m import d\n"
                "match X:\n    case 1:\n        def e(): pass\n"
                "for f in []:\n    pass\nwith open('x') as g:\n    pass\n(h := 1)\n")
    found = top_level_bindings(ast.parse(branches))
    assert {"a", "b", "c", "d", "e", "f", "g", "h"} <= set(found) and "*" not in found
    # Names bound where no statement shows them.
    for dynamic in ("def f():\n    global run\n", "globals()['run'] = 1\n", "exec('def run(): pass')\n",
                    "import sys\nsetattr(sys.modules[__name__], 'run', 1)\n"):
        assert "*" in top_level_bindings(ast.parse(dynamic)), dynamic


def test_imported_names_reports_a_syntax_error_as_bad_input():
    with pytest.raises(PipelineError, match="cannot parse"):
        imported_names(b"def broken(:\n", "m", False, "m.py")


def _write(root: Path, rel: str, text: str) -> Path:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(text))
    return path


def test_trace_follows_project_files_and_stops_at_third_party(tmp_path):
    _write(tmp_path, "stages/__init__.py", "")
    _write(tmp_path, "stages/a.py", """
        import numpy as np
        def run(ctx):
            from lib.helpers import helper
            return helper()
    """)
    _write(tmp_path, "lib/__init__.py", "")
    _write(tmp_path, "lib/helpers.py", "from .deep import value\nimport json\ndef helper():\n    return value\n")
    _write(tmp_path, "lib/deep.py", "value = 1\n")
    _write(tmp_path, "lib/unused.py", "value = 2\n")
    closure = trace(Resolver(tmp_path), ImportCache(None), ["stages.a"])
    assert closure.files == ("lib/__init__.py", "lib/deep.py", "lib/helpers.py", "stages/__init__.py", "stages/a.py")
    assert closure.third_party == ("numpy",)


def test_import_cache_is_reused_and_invalidated_by_edits(tmp_path):
    path = _write(tmp_path, "m.py", "import a\n")
    cache_file = tmp_path / "imports.json"
    cache = ImportCache(cache_file)
    assert cache.imports(path, "m", False) == ["a"]
    cache.save()
    again = ImportCache(cache_file)
    assert again.imports(path, "m", False) == ["a"]
    path.write_text("import b\n")
    assert again.imports(path, "m", False) == ["b"]


def test_an_import_cache_of_another_version_is_not_trusted(tmp_path):
    """The file says its format version; entries of another (or a corrupt file) are parsed anew."""
    import json
    import os

    from singer.pipeline.closure import IMPORT_CACHE_VERSION

    path = _write(tmp_path, "m.py", "import a\n")
    os.utime(path, (1_000_000, 1_000_000))  # old enough for the cache to keep it
    cache_file = tmp_path / "imports.json"
    cache = ImportCache(cache_file)
    cache.imports(path, "m", False)
    cache.save()
    data = json.loads(cache_file.read_text())
    assert data["v"] == IMPORT_CACHE_VERSION and str(path) in data["files"]
    entry = data["files"][str(path)]
    entry[-1] = [["forged"], []]
    cache_file.write_text(json.dumps(data))
    assert ImportCache(cache_file).imports(path, "m", False) == ["forged"]  # same version: trusted
    cache_file.write_text(json.dumps({**data, "v": IMPORT_CACHE_VERSION - 1}))
    assert ImportCache(cache_file).imports(path, "m", False) == ["a"]
    cache_file.write_text("{not json")
    assert ImportCache(cache_file).imports(path, "m", False) == ["a"]


# ---- a small project exercising the engine -----------------------------------------------
PIPELINE = """
stages:
  first:
    run: stages.first:run
    params: [first]
    outs: {out: out.json}
  second:
    run: stages.second:run
    params: [second]
    files: [second.data]
    deps: [first.out]
    outs: {out: out.json}
"""


@pytest.fixture
def mini(tmp_path, monkeypatch) -> Path:
    root = tmp_path / "mini"
    monkeypatch.delenv("SINGER_STORE", raising=False)
    _write(root, "pipeline.yaml", PIPELINE)
    _write(root, "conf/config.yaml", f"""
        seed: 0
        executor: {{kind: local, workers: 1}}
        first: {{value: 1, hidden: null}}
        second: {{data: {root / 'data.txt'}}}
    """)
    _write(root, "data.txt", "hello\n")
    _write(root, "stages/__init__.py", "")
    _write(root, "stages/first.py", """
        import json
        def run(ctx):
            from lib.values import VALUE
            if ctx.cfg.first.hidden:
                import importlib
                importlib.import_module("lib." + ctx.cfg.first.hidden)
            ctx.output("out").write_text(json.dumps({"value": VALUE + ctx.cfg.first.value}))
    """)
    _write(root, "stages/second.py", """
        import json
        from pathlib import Path
        def run(ctx):
            data = Path(ctx.cfg.second.data).read_text()
            first = json.loads(ctx.input("first.out").read_text())
            ctx.output("out").write_text(json.dumps({"first": first, "data_len": len(data)}))
    """)
    _write(root, "lib/__init__.py", "")
    _write(root, "lib/values.py", "import numpy  # a third-party import the closure records\nVALUE = 10\n")
    _write(root, "lib/hidden_module.py", "SECRET = 1\n")
    _write(root, "lib/unrelated.py", "# used by no stage\nX = 1\n")
    return root


def _run(root: Path, *overrides: str, targets=None) -> dict[str, str]:
    results = Runner(Project(root, list(overrides)), echo=lambda line: None, err=lambda line: None).run(targets)
    return {r.stage: r.status for r in results}


def _state(root: Path, *overrides: str) -> dict:
    return {a.stage: a for a in assess(Project(root, list(overrides)))}


def test_an_edit_inside_a_lazily_imported_helper_makes_its_stage_stale(mini):
    assert _run(mini) == {"first": "ran", "second": "ran"}
    values = mini / "lib" / "values.py"
    values.write_text(values.read_text() + "# same behaviour, new bytes\n")
    rows = _state(mini)
    assert rows["first"].state == "stale"
    assert "code lib/values.py changed" in rows["first"].reasons
    # second's closure does not hold lib/values.py; it waits for first, and early cutoff
    # keeps it cached because first's output bytes do not change.
    assert "code lib/values.py changed" not in " ".join(rows["second"].reasons)
    assert _run(mini) == {"first": "ran", "second": "cached"}


def test_an_edit_outside_every_closure_makes_nothing_stale(mini):
    _run(mini)
    unrelated = mini / "lib" / "unrelated.py"
    unrelated.write_text(unrelated.read_text() + "# a comment\n")
    assert {name: row.state for name, row in _state(mini).items()} == {"first": "fresh", "second": "fresh"}


def test_a_module_loaded_by_computed_name_fails_the_stage_naming_it(mini):
    results = Runner(Project(mini, ["first.hidden=hidden_module"]), echo=lambda line: None,
                     err=lambda line: None).run(["first"])
    assert results[0].status == "failed"
    assert "lib.hidden_module (lib/hidden_module.py)" in results[0].error
    assert "outside its traced code closure" in results[0].error
    assert exit_code(results) == 2
    project = Project(mini, ["first.hidden=hidden_module"])
    record = project.store.read_record(results[0].key)
    assert record["status"] == "failed" and record["outputs"] == {}


def test_listing_the_file_in_code_makes_the_computed_import_legal(mini):
    spec = (mini / "pipeline.yaml").read_text().replace("run: stages.first:run\n",
                                                         "run: stages.first:run\n    code: [lib/hidden_module.py]\n")
    (mini / "pipeline.yaml").write_text(spec)
    assert _run(mini, "first.hidden=hidden_module", targets=["first"]) == {"first": "ran"}


WORKER_STAGE = """
    import json
    def load(name):
        import importlib
        return importlib.import_module(name).SECRET
    def run(ctx):
        values = ctx.map(load, ["lib.hidden_module"] * 2)
        ctx.output("out").write_text(json.dumps(values))
"""


def test_a_module_loaded_by_computed_name_in_a_pool_worker_fails_the_stage(mini):
    _write(mini, "stages/first.py", WORKER_STAGE)
    results = Runner(Project(mini, ["executor.workers=2"]), echo=lambda line: None,
                     err=lambda line: None).run(["first"])
    assert results[0].status == "failed"
    assert "lib.hidden_module" in results[0].error


def test_a_file_param_edited_in_place_makes_its_stage_stale(mini):
    _run(mini)
    data = mini / "data.txt"
    data.write_text("HELLO\n")  # same size, same path, other bytes
    rows = _state(mini)
    assert rows["first"].state == "fresh"
    assert rows["second"].state == "stale"
    assert "second.data: content changed" in rows["second"].reasons
    assert _run(mini) == {"first": "cached", "second": "ran"}
    project = Project(mini)
    store = project.store
    record = store.read_record(store.read_ref("second")["key"])
    assert record["file_params"]["second.data"]["path"] == str(data)
    assert len(record["file_params"]["second.data"]["hash"]) == 64


def test_a_missing_file_param_is_bad_input(mini):
    with pytest.raises(PipelineError, match=r"second.data = .*no such file"):
        _state(mini, f"second.data={mini / 'nope.txt'}")


def test_a_folder_param_hashes_its_tree(mini):
    folder = mini / "weights"
    (folder / "sub").mkdir(parents=True)
    (folder / "sub" / "w.bin").write_bytes(b"\x00\x01")
    assert _run(mini, f"second.data={folder / 'sub' / 'w.bin'}")["second"] == "ran"
    project = Project(mini, [f"second.data={folder}"])
    first_hash = project.file_params(project.spec.stages["second"])["second.data"]["hash"]
    (folder / "sub" / "w.bin").write_bytes(b"\x00\x02")
    project = Project(mini, [f"second.data={folder}"])
    assert project.file_params(project.spec.stages["second"])["second.data"]["hash"] != first_hash


def test_files_entries_must_lie_inside_params(mini):
    (mini / "pipeline.yaml").write_text(PIPELINE.replace("files: [second.data]", "files: [first.value]"))
    with pytest.raises(PipelineError, match="outside the stage's params"):
        Project(mini)


def test_a_sweep_member_runs_the_code_as_it_is_on_disk(mini, monkeypatch, capsys):
    """`singer run -m`: the test edits a module between the members; the second sees it."""
    from singer import cli
    from singer.pipeline import engine

    original = engine.Runner.run
    members: list[int] = []

    def run_then_edit(self, *args, **kwargs):
        results = original(self, *args, **kwargs)
        members.append(1)
        if len(members) == 1:
            (mini / "lib" / "values.py").write_text("VALUE = 1000\n")  # the user's edit
        return results

    monkeypatch.setattr(engine.Runner, "run", run_then_edit)
    assert cli.main(["--project", str(mini), "run", "-m", "first.value=1,2", "first"]) == 0
    project = Project(mini, ["first.value=2"])
    record = project.store.read_record(project.store.read_ref("first")["key"])
    out = json.loads(project.store.object_path(record["outputs"]["out"]["hash"]).read_text())
    assert out == {"value": 1002}


def test_lineage_lists_file_params_with_their_hashes(mini):
    from singer.pipeline.lineage import format_tree, lineage_tree

    _run(mini)
    project = Project(mini)
    record = project.store.read_record(project.store.read_ref("second")["key"])
    text = "\n".join(format_tree(lineage_tree(project.store, record)))
    digest = record["file_params"]["second.data"]["hash"]
    assert f"file    second.data  {mini / 'data.txt'}  {digest[:12]}" in text


def test_status_warns_when_an_imported_package_version_drifted(mini):
    _run(mini)
    project = Project(mini)
    store = project.store
    key = store.read_ref("first")["key"]
    record = store.read_record(key)
    assert "numpy" in record["packages_used"]  # lib/values.py imports it
    record["packages_used"]["numpy"] = "0.0.1"
    store.write_record(key, record)
    rows = _state(mini)
    assert rows["first"].state == "fresh"  # versions are not in the key by default
    assert any(w.startswith("built with numpy 0.0.1, now ") for w in rows["first"].warnings)


def test_strict_env_puts_package_versions_in_the_key(mini):
    plain = Project(mini)
    strict = Project(mini, ["+engine.strict_env=true"])
    stage = plain.spec.stages["first"]
    assert "env" not in plain.material(stage, {})
    assert "numpy" in strict.material(stage, {})["env"]


def test_a_sweep_member_sees_an_edit_reached_through_a_package_attribute(mini, monkeypatch):
    """`from lib import values` reads the package's attribute: the purge must drop it too."""
    from singer import cli
    from singer.pipeline import engine

    _write(mini, "stages/first.py", """
        import json
        def run(ctx):
            from lib import values
            ctx.output("out").write_text(json.dumps({"value": values.VALUE + ctx.cfg.first.value}))
    """)
    original = engine.Runner.run
    calls: list[int] = []

    def run_then_edit(self, *args, **kwargs):
        results = original(self, *args, **kwargs)
        calls.append(1)
        if len(calls) == 1:
            (mini / "lib" / "values.py").write_text("VALUE = 500\n")
        return results

    monkeypatch.setattr(engine.Runner, "run", run_then_edit)
    assert cli.main(["--project", str(mini), "run", "-m", "first.value=1,2", "first"]) == 0
    project = Project(mini, ["first.value=2"])
    record = project.store.read_record(project.store.read_ref("first")["key"])
    assert json.loads(project.store.object_path(record["outputs"]["out"]["hash"]).read_text()) == {"value": 502}


def test_a_project_module_run_from_another_copy_fails_the_stage(mini, singer):
    """The project has its own singer/ copy, but the engine's singer package is the one
    imported: the stage would run code the key never hashed. (In a subprocess: the run
    forgets the project's singer.* modules, which must not happen to this test process.)"""
    import singer.sim.frames as engine_copy

    source = Path(engine_copy.__file__).read_text()
    _write(mini, "singer/__init__.py", "")
    _write(mini, "singer/sim/__init__.py", "")
    (mini / "singer" / "sim" / "frames.py").write_text(source)
    _write(mini, "stages/first.py", """
        import json
        def run(ctx):
            import singer.sim.frames
            ctx.output("out").write_text(json.dumps({"dim": singer.sim.frames.STATE_DIM}))
    """)
    proc = singer(mini, "run", "first", check=2)
    assert "from outside the project" in proc.stderr and "singer.sim.frames" in proc.stderr


def test_an_optional_file_param_is_left_out_where_the_config_lacks_it(mini):
    """`files: [key?]`: a config without the key leaves it out of the stage's material (so adding
    an optional file to a stage keeps the keys of configs without it); one with it hashes it."""
    before = Project(mini)
    plain = before.file_params(before.spec.stages["second"])
    (mini / "pipeline.yaml").write_text(PIPELINE.replace("files: [second.data]", "files: [second.data, second.extra?]"))
    project = Project(mini)
    assert project.file_params(project.spec.stages["second"]) == plain
    extra = mini / "extra.npy"
    extra.write_bytes(b"\x01")
    project = Project(mini, [f"+second.extra={extra}"])
    params = project.file_params(project.spec.stages["second"])
    assert set(params) == {"second.data", "second.extra"} and len(params["second.extra"]["hash"]) == 64
    (mini / "pipeline.yaml").write_text(PIPELINE.replace("files: [second.data]", "files: [second.data, second.extra]"))
    project = Project(mini)
    with pytest.raises(PipelineError, match=r"lists second.extra in `files:`, but the config has no such key"):
        project.file_params(project.spec.stages["second"])
