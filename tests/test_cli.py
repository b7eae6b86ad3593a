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


def test_show_falls_back_to_the_newest_run_when_config_differs(toy, singer):
    singer(toy, "run", "square", check=0)
    proc = singer(toy, "show", "square", "square.power=9", check=0)
    assert "not fresh for the current config" in proc.stderr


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
    assert singer(toy, "show", "square", check=0).stdout.strip()
    assert "no function 'square_renamed'" in singer(toy, "run", "--dry-run", check=2).stderr
