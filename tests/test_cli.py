"""The `singer` command line: verbs, output formats, JSON shapes, exit codes."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path


def test_run_prints_one_line_per_stage_then_json_when_cached(toy, singer):
    proc = singer(toy, "run", check=0)
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 8
    for line in lines:
        assert re.fullmatch(r"\S+  ran  \d+\.\d\ds", line), line
    rows = json.loads(singer(toy, "run", "--json", check=0).stdout)
    assert [set(r) for r in rows] == [{"stage", "status", "seconds", "key"}] * 8
    assert {r["status"] for r in rows} == {"cached"}
    assert all(len(r["key"]) == 64 for r in rows)


def test_run_targets_only_needed_stages_and_force(toy, singer):
    rows = json.loads(singer(toy, "run", "square", "--json", check=0).stdout)
    assert [r["stage"] for r in rows] == ["make_numbers", "square"]
    rows = json.loads(singer(toy, "run", "square", "--force", "square", "--json", check=0).stdout)
    assert [(r["stage"], r["status"]) for r in rows] == [("make_numbers", "cached"), ("square", "ran")]


def test_dry_run_says_what_would_run_and_why(toy, singer):
    singer(toy, "run", "square", check=0)
    proc = singer(toy, "run", "--dry-run", "square", "square.power=4", check=0)
    assert "make_numbers  cached" in proc.stdout
    assert "square  would-run" in proc.stdout and "square.power changed: 2 -> 4" in proc.stdout
    rows = json.loads(singer(toy, "status", "--json", check=0).stdout)
    assert {r["stage"]: r["state"] for r in rows}["square"] == "fresh"  # nothing ran


def test_status_json_shape_and_reasons(toy, singer):
    rows = json.loads(singer(toy, "status", "--json", check=0).stdout)
    assert [set(r) for r in rows] == [{"stage", "state", "reasons", "warnings"}] * 8
    assert {r["state"] for r in rows} == {"never-run"}
    singer(toy, "run", check=0)
    rows = {r["stage"]: r for r in json.loads(singer(toy, "status", "model.depth=3", "--json", check=0).stdout)}
    assert rows["square"]["state"] == "fresh"
    assert rows["train@small"]["state"] == "stale"
    assert "param model.depth changed: 2 -> 3" in rows["train@small"]["reasons"]
    text = singer(toy, "status", "model.depth=3", check=0).stdout
    assert "param model.depth changed: 2 -> 3" in text


def test_multirun_sweep_shares_cached_stages(toy, singer):
    proc = singer(toy, "run", "-m", "square", "square.power=2,3", "--json", check=0)
    rows = json.loads(proc.stdout)
    assert [(r["stage"], r["status"], r["overrides"]) for r in rows] == [
        ("make_numbers", "ran", ["square.power=2"]),
        ("square", "ran", ["square.power=2"]),
        ("make_numbers", "cached", ["square.power=3"]),
        ("square", "ran", ["square.power=3"]),
    ]


def test_show_parquet_json_and_stage(toy, singer):
    singer(toy, "run", check=0)
    doc = json.loads(singer(toy, "show", "square.table", "--json", check=0).stdout)
    assert doc["target"] == "square.table"
    (out,) = doc["outputs"]
    assert out["name"] == "table" and out["format"] == "parquet"
    assert out["rows"] == 20 and out["columns"] == ["x", "y"]
    assert len(out["hash"]) == 64 and out["size"] > 0
    doc = json.loads(singer(toy, "show", "train@large", "--json", check=0).stdout)
    (out,) = doc["outputs"]
    assert out["format"] == "json" and out["content"]["width"] == 64
    text = singer(toy, "show", "square", check=0).stdout
    assert "rows: 20" in text and "x: int64" in text
    by_hash = json.loads(singer(toy, "show", out["hash"][:12], "--json", check=0).stdout)
    assert by_hash["outputs"][0]["hash"] == out["hash"]


def _run_key(toy, singer, stage, *overrides) -> str:
    """Run `stage` under `overrides`; its key."""
    rows = json.loads(singer(toy, "run", stage, *overrides, "--json", check=0).stdout)
    return next(r["key"] for r in rows if r["stage"] == stage)


def _object(toy, digest) -> bytes:
    from singer.store import Store

    return Store.for_project(toy).object_path(digest).read_bytes()


def test_read_verbs_refuse_overrides_that_run_refuses_and_write_nothing(toy, singer, tmp_path):
    """The same composition and checks as `singer run`, the same message, before anything is read."""
    singer(toy, "run", "square", check=0)
    dest = tmp_path / "out.parquet"
    for bad in ("nosuch.key=1", "profile=nope", "square.power=nan"):
        expected = singer(toy, "run", "--dry-run", "square", bad, check=2).stderr
        for verb in (["show", "square"], ["lineage", "square"], ["export", "square", str(dest)],
                     ["reproduce", "square"]):
            assert singer(toy, *verb, bad, check=2).stderr == expected, (verb, bad)
    assert not dest.exists()


def test_read_verbs_refuse_a_stage_not_computed_for_the_config(toy, singer, tmp_path):
    newest = _run_key(toy, singer, "square")
    dest = tmp_path / "out.parquet"
    for verb in (["show", "square"], ["lineage", "square.table"], ["export", "square", str(dest)],
                 ["reproduce", "square"]):
        err = singer(toy, *verb, "square.power=9", check=2).stderr
        assert "square was not computed for this config (key " in err, verb
        assert "run `singer run square square.power=9` first" in err
        # ...and what --latest would give instead: which run, made how, differing how.
        assert f"pass --latest to use its newest run (key {newest[:12]}" in err
        assert "with: no overrides; differs from this config: param square.power changed: 2 -> 9" in err
        assert "--key KEY" in err
    assert not dest.exists()
    # Never computed under any config; and a key not known yet because upstream is stale too.
    err = singer(toy, "export", "train@small.weights", str(dest), check=2).stderr
    assert "train@small was not computed for this config" in err and "`singer run train@small` first" in err
    assert "no complete run of train@small under any config" in err
    err = singer(toy, "show", "train@small", "numbers.count=5", check=2).stderr
    assert "nor was upstream square, so its key is not known yet" in err
    assert not dest.exists()


def test_latest_and_key_read_another_run_and_name_it(toy, singer, tmp_path):
    first = _run_key(toy, singer, "square")
    newest = _run_key(toy, singer, "square", "square.power=3")
    first_hash = json.loads(singer(toy, "show", "square", "--json", check=0).stdout)["outputs"][0]["hash"]
    newest_hash = json.loads(singer(toy, "show", "square", "square.power=3", "--json", check=0).stdout)["outputs"][0]["hash"]
    dest = tmp_path / "latest.parquet"
    proc = singer(toy, "export", "square", "square.power=9", "--latest", str(dest), check=0)
    assert dest.read_bytes() == _object(toy, newest_hash)
    assert f"--latest picks a run other than this config's: key {newest[:12]}" in proc.stderr
    assert "with: square.power=3; differs from this config: param square.power changed: 3 -> 9" in proc.stderr
    dest = tmp_path / "key.parquet"
    proc = singer(toy, "export", "square.table", str(dest), "--key", first[:8], "square.power=9", check=0)
    assert dest.read_bytes() == _object(toy, first_hash)
    assert f"--key {first[:8]} picks a run other than this config's: key {first[:12]}" in proc.stderr
    assert "param square.power changed: 2 -> 9" in proc.stderr
    doc = json.loads(singer(toy, "show", "square", "--key", first, "square.power=3", "--json", check=0).stdout)
    assert doc["key"] == first and doc["outputs"][0]["hash"] == first_hash
    tree = json.loads(singer(toy, "lineage", "square", "--latest", "--json", check=0).stdout)["lineage"]
    assert tree["key"] == newest and tree["params"] == {"square": {"fail": "none", "power": 3}}
    # --key is the stage's own runs only, and one of them.
    upstream = _run_key(toy, singer, "make_numbers")
    assert "no run record of square has a key starting with" in singer(toy, "show", "square", "--key", upstream[:10], check=2).stderr
    assert "expected a run key" in singer(toy, "show", "square", "--key", "xyz", check=2).stderr
    assert singer(toy, "show", "square", "--key", first, "--latest", check=2).returncode == 2


def test_a_fresh_target_is_its_own_config_s_run_not_the_newest(toy, singer, tmp_path):
    mine = _run_key(toy, singer, "square", "square.power=3")
    _run_key(toy, singer, "square")  # newer, another config
    shown = singer(toy, "show", "square", "square.power=3", "--json", check=0)
    assert shown.stderr == "" and json.loads(shown.stdout)["key"] == mine
    digest = json.loads(shown.stdout)["outputs"][0]["hash"]
    dest = tmp_path / "mine.parquet"
    proc = singer(toy, "export", "square", "square.power=3", str(dest), check=0)
    assert proc.stderr == "" and dest.read_bytes() == _object(toy, digest)
    lineage = singer(toy, "lineage", "square", "square.power=3", "--json", check=0)
    assert lineage.stderr == "" and json.loads(lineage.stdout)["lineage"]["key"] == mine
    # --latest or --key naming the config's own run says nothing more either.
    assert singer(toy, "show", "square", "square.power=3", "--key", mine[:10], check=0).stderr == ""


def test_a_hash_target_takes_no_overrides_or_run_choice(toy, singer):
    singer(toy, "run", "square", check=0)
    digest = json.loads(singer(toy, "show", "square", "--json", check=0).stdout)["outputs"][0]["hash"]
    assert "drop the overrides (square.power=3)" in singer(toy, "show", digest[:12], "square.power=3", check=2).stderr
    assert "names one object or run already" in singer(toy, "export", digest[:12], "x", "--latest", check=2).stderr


def test_a_study_target_is_its_newest_aggregate_of_the_same_settings(toy, singer):
    singer(toy, "study", "seeds", check=0)
    assert singer(toy, "lineage", "study@seeds", check=0).stderr == ""
    err = singer(toy, "show", "study@seeds", "numbers.count=5", check=2).stderr
    assert "study@seeds was not computed for these settings" in err
    assert "overrides (none) -> numbers.count=5" in err and "run `singer study seeds numbers.count=5` first" in err
    assert "unknown key nosuch.key" in singer(toy, "lineage", "study@seeds", "nosuch.key=1", check=2).stderr
    proc = singer(toy, "lineage", "study@seeds", "numbers.count=5", "--latest", "--json", check=0)
    assert json.loads(proc.stdout)["lineage"]["name"] == "study@seeds"
    assert "--latest picks an aggregate of other settings" in proc.stderr
    study = toy / "conf" / "study" / "seeds.yaml"
    study.write_text(study.read_text().replace("title: toy seeds", "title: edited"))
    assert "params changed in the study file" in singer(toy, "show", "study@seeds", check=2).stderr


def test_lineage_text_json_dot(toy, singer):
    singer(toy, "run", check=0)
    text = singer(toy, "lineage", "evaluate@small.score", check=0).stdout
    for fragment in ("evaluate@small", "train@small", "square", "make_numbers", "numbers.count=20", "stages/toy.py"):
        assert fragment in text
    doc = json.loads(singer(toy, "lineage", "compare", "--json", check=0).stdout)
    tree = doc["lineage"]
    assert tree["name"] == "compare"
    producers = {i["dep"]: i["producer"]["name"] for i in tree["inputs"]}
    assert producers == {"evaluate@small.score": "evaluate@small", "evaluate@large.score": "evaluate@large"}
    digest = json.loads(singer(toy, "show", "square.table", "--json", check=0).stdout)["outputs"][0]["hash"]
    by_hash = json.loads(singer(toy, "lineage", digest, "--json", check=0).stdout)["lineage"]
    assert by_hash["name"] == "square" and by_hash["inputs"][0]["producer"]["name"] == "make_numbers"
    dot = singer(toy, "lineage", "square", "--dot", check=0).stdout
    assert dot.startswith("digraph") and "make_numbers" in dot


def test_export_copies_an_artifact(toy, singer, tmp_path):
    singer(toy, "run", "train@small", check=0)
    dest = tmp_path / "w.json"
    singer(toy, "export", "train@small.weights", str(dest), check=0)
    assert json.loads(dest.read_text())["width"] == 8
    folder = tmp_path / "out"
    folder.mkdir()
    singer(toy, "export", "square", str(folder), check=0)
    assert (folder / "squares.parquet").read_bytes()[:4] == b"PAR1"


def test_exit_codes(toy, singer):
    assert "model.widt" in singer(toy, "run", "model.widt=3", check=2).stderr
    assert "profile" in singer(toy, "run", "profile=nope", check=2).stderr
    assert "unknown stage" in singer(toy, "run", "nope", check=2).stderr
    proc = singer(toy, "run", "square", "square.fail=error", check=1)
    assert re.search(r"^square  failed  \d+\.\d\ds$", proc.stdout, re.M)
    assert "square was told to fail" in proc.stderr
    singer(toy, "run", "square", "square.fail=bad_input", check=2)
    singer(toy, "show", "nope", check=2)
    singer(toy, "frobnicate", check=2)


def test_render_writes_a_png_of_the_requested_size(toy, singer, tmp_path):
    import cv2
    import numpy as np

    out = tmp_path / "views" / "room.png"
    # A negative coordinate right after --pose must be taken as its value, not as a flag.
    proc = singer(toy, "render", "--pose", "-0.35,0,1.2,0", "--width", "32", "--height", "18",
                  "--repeat", "1", "--out", str(out), check=0)
    assert f"wrote {out}" in proc.stdout and "32x18" in proc.stdout
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    assert (int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")) == (32, 18)
    image = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert image.shape == (18, 32, 3) and image.dtype == np.uint8
    assert image.std() > 5  # the room's structure, not a flat fill
    assert (image.max(axis=2) > 0).mean() > 0.25  # drawn pixels, not the black background


def test_render_without_its_module_exits_2(tmp_path):
    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'singer.sim.render_cli':\n"
        "            raise ModuleNotFoundError(f'No module named {name!r}', name=name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "from singer.cli import main\n"
        "sys.exit(main(['render', '--out', 'x.png']))\n"
    )
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "singer.sim.render_cli is not installed" in proc.stderr
    assert not (tmp_path / "x.png").exists()


def test_importing_the_cli_imports_no_heavy_library():
    code = (
        "import sys, singer.cli, singer.pipeline.engine, singer.pipeline.targets, singer.pipeline.lineage\n"
        "heavy = [m for m in ('torch', 'numpy', 'ray', 'pyarrow', 'hydra', 'omegaconf', 'numba', 'mcap') if m in sys.modules]\n"
        "print(heavy)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert proc.stdout.strip() == "[]"


def test_flags_and_overrides_mix_in_any_order(toy, singer):
    """`run --dry-run square.power=4 square` parses like `run square square.power=4 --dry-run`."""
    singer(toy, "run", "square", check=0)
    proc = singer(toy, "run", "--dry-run", "square.power=4", "square", check=0)
    assert "square  would-run" in proc.stdout and "square.power changed: 2 -> 4" in proc.stdout
    rows = json.loads(singer(toy, "run", "--force", "square", "square", "--json", check=0).stdout)
    assert [(r["stage"], r["status"]) for r in rows] == [("make_numbers", "cached"), ("square", "ran")]
    rows = json.loads(singer(toy, "status", "--json", "square.power=4", check=0).stdout)
    assert {r["stage"]: r["state"] for r in rows}["square"] == "stale"


def test_a_mistyped_key_is_named_with_the_closest_real_one(toy, singer):
    err = singer(toy, "run", "--dry-run", "square.powr=3", check=2).stderr
    assert "unknown key square.powr (did you mean square.power?)" in err
    assert "+square.powr" not in err  # not Hydra's advice to append it, which the schema would refuse


def test_a_non_finite_override_exits_2_naming_it(toy, singer):
    for value in ("nan", "inf", "-inf"):
        err = singer(toy, "run", "--dry-run", f"square.power={value}", check=2).stderr
        assert f"square.power = {value}: expected a finite number" in err and "Traceback" not in err


def test_a_sweep_checks_every_member_before_running_any(toy, singer):
    proc = singer(toy, "run", "-m", "square", "square.power=3,nan", check=2)
    assert "square.power" in proc.stderr
    assert "ran" not in proc.stdout  # the good member did not run first
    assert json.loads(singer(toy, "status", "--json", check=0).stdout)[0]["state"] == "never-run"


def test_a_run_target_without_its_function_fails_before_any_stage(toy, singer):
    spec = toy / "pipeline.yaml"
    spec.write_text(spec.read_text().replace("run: stages.toy:square", "run: stages.toy:no_such_stage"))
    proc = singer(toy, "run", check=2)
    assert "module has no function 'no_such_stage'" in proc.stderr
    assert proc.stdout.strip() == ""  # make_numbers, upstream of it, did not run either


def test_a_renamed_run_function_still_lets_status_and_show_inspect_the_store(toy, singer):
    """Only commands that would run stages check the run target; inspection keeps working."""
    singer(toy, "run", check=0)
    spec = toy / "pipeline.yaml"
    spec.write_text(spec.read_text().replace("run: stages.toy:square", "run: stages.toy:square_renamed"))
    assert "run target changed" in singer(toy, "status", check=0).stdout
    # The rename re-keys the stage, so its run is another config's now: asked for, it is shown.
    assert "run target changed" in singer(toy, "show", "square", check=2).stderr
    assert singer(toy, "show", "square", "--latest", check=0).stdout.strip()
    assert "no function 'square_renamed'" in singer(toy, "run", "--dry-run", check=2).stderr
