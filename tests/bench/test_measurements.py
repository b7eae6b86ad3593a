"""docs/measurements.md from bench/results: CPU kinds, the latest run per kind and topic, goals."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from bench import measurements as m
from singer.pipeline.host import cpu_description

ZEN2 = {"model": "AMD EPYC", "flags": ["avx2", "fma"]}
XEON = {"model": "Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz",
        "flags": ["avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile"]}
GOALS = 'GOALS = {"top_steps_per_s": (">=", 870.0, "closed-loop steps/s"), "ok": ("==", True, "bits equal")}\n'


@pytest.mark.parametrize("cpu, kind", [
    (ZEN2, "AMD EPYC (avx2)"),
    ({"model": "AMD EPYC 7B12 64-Core Processor", "flags": ["avx2", "fma"]}, "AMD EPYC (avx2)"),
    (XEON, "Intel Xeon (amx-bf16, avx512-bf16)"),
    ({"model": "AMD EPYC 9B14 96-Core Processor", "flags": ["avx2", "fma", "avx512f", "avx512_bf16"]},
     "AMD EPYC (avx512-bf16)"),
    ({"model": "Intel(R) Xeon(R) CPU @ 2.20GHz", "flags": ["avx2", "fma", "avx512f"]}, "Intel Xeon (avx512f)"),
    ({"model": "12th Gen Intel(R) Core(TM) i7-12700", "flags": ["avx2", "fma"]}, "Intel Core (avx2)"),
    ({"model": "aarch64", "flags": ["asimd", "sve", "bf16"]}, "aarch64 (sve, bf16)"),
    ({"model": "QEMU Virtual CPU version 2.5+", "flags": []}, "QEMU Virtual version 2.5+ (no avx2)"),
    ({"model": "AMD EPYC", "flags": None}, "AMD EPYC (flags unknown)"),
    (None, "unknown CPU"),
])
def test_cpu_kind_labels(cpu, kind):
    assert m.cpu_kind(cpu) == kind


def test_cpu_kind_from_cpuinfo_text():
    text = "processor\t: 0\nmodel name\t: AMD EPYC 7B12 64-Core Processor\nflags\t\t: fpu sse avx2 fma\n"
    assert m.cpu_kind(cpu_description(text)) == "AMD EPYC (avx2)"


def test_slugs_are_filesystem_safe_and_distinct():
    kinds = [m.cpu_kind(ZEN2), m.cpu_kind(XEON), "Odd / name: (x86_64) *"]
    slugs = [m.cpu_slug(k) for k in kinds]
    assert slugs[:2] == ["amd-epyc-avx2", "intel-xeon-amx-bf16-avx512-bf16"]
    assert all(s and set(s) <= set("abcdefghijklmnopqrstuvwxyz0123456789-") for s in slugs)
    assert len(set(slugs)) == len(slugs)


def _write(path: Path, cpu: dict, date: str, commit: str | None, **figures) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"cpu": cpu, "date": date, "commit": commit, "seconds": 12.5, "cpus": 2, "python": "3.11.7"}
    path.write_text(json.dumps({**figures, "_meta": meta}))
    return path


@pytest.fixture
def bench_dir(tmp_path) -> Path:
    folder = tmp_path / "benchmods"
    folder.mkdir()
    (folder / "bench_rollout.py").write_text('"""A stand-in."""\n' + GOALS + "def main():\n    return {}\n")
    (folder / "bench_dynamics.py").write_text("def main():\n    return {}\n")
    return folder


def _sections(doc: str) -> dict[str, str]:
    parts = doc.split("\n## ")[1:]
    return {part.split("\n", 1)[0]: part for part in parts}


def test_one_section_per_kind_with_the_latest_run_and_judged_goals(tmp_path, bench_dir):
    results = tmp_path / "results"
    zen2, xeon = m.cpu_kind(ZEN2), m.cpu_kind(XEON)
    # Zen 2: an older run in the flat layout and a newer one in the per-kind layout.
    _write(results / "rollout.json", ZEN2, "2026-12-18T09:00:00+00:00", "1" * 40, top_steps_per_s=324.5, ok=True)
    _write(m.result_path(results, zen2, "rollout"), ZEN2, "2026-12-21T10:30:00+00:00", "2" * 40 + "-dirty",
           top_steps_per_s=367.25, ok=False, batches={"8": {"steps_per_s": 212.5}, "64": {"steps_per_s": 367.25}})
    _write(m.result_path(results, xeon, "rollout"), XEON, "2026-12-15T08:00:00+00:00", "3" * 40,
           top_steps_per_s=901.75, ok=True)
    _write(m.result_path(results, xeon, "dynamics"), XEON, "2026-12-15T08:05:00+00:00", None, step_per_s=326123)
    doc = m.render(results, bench_dir)
    sections = _sections(doc)
    assert sorted(sections) == [zen2, xeon]
    assert doc.count(f"## {zen2}\n") == 1 and doc.count(f"## {xeon}\n") == 1

    amd = sections[zen2]
    assert "367.2" in amd and "324.5" not in amd  # only the latest Zen 2 run
    assert "`" + "2" * 10 + "-dirty`" in amd and "1" * 10 not in amd
    assert "2026-12-21 10:30 UTC" in amd
    assert ">= 870: **not met**" in amd and "== yes: **not met**" in amd
    assert "Not measured on this kind yet: dynamics." in amd
    assert "`batches`:" in amd and "| `8` | 212.5 |" in amd  # parallel rows as one table
    assert amd.index("| `8` |") < amd.index("| `64` |")  # batch sizes in numeric order

    intel = sections[xeon]
    assert "901.8" in intel and ">= 870: met" in intel and "**not met**" not in intel
    assert "2026-12-15 08:00 UTC" in intel and "`" + "3" * 10 + "`" in intel
    assert "commit unknown" in intel  # the dynamics run outside git
    assert "326,123" in intel
    assert "amx_bf16" in intel.split("\n\n", 2)[1]  # the section names its flags


def test_a_flat_layout_file_alone_is_read(tmp_path, bench_dir):
    results = tmp_path / "results"
    _write(results / "dynamics.json", ZEN2, "2026-12-18T09:00:00", "4" * 40, step_per_s=1234.5)
    doc = m.render(results, bench_dir)
    assert list(_sections(doc)) == ["AMD EPYC (avx2)"] and "1,234" in doc  # naive date taken as UTC


def test_scratch_and_unreadable_results_stay_out(tmp_path, bench_dir):
    results = tmp_path / "results"
    _write(results / m.SCRATCH / "amd-epyc-avx2" / "dynamics.json", ZEN2, "2026-12-22T00:00:00+00:00", None,
           step_per_s=999.5)
    (results / "broken.json").write_text("{not json")
    doc = m.render(results, bench_dir)
    assert "999.5" not in doc and "No results yet" in doc


def test_every_figure_comes_from_the_results(tmp_path, bench_dir):
    results = tmp_path / "results"
    path = _write(m.result_path(results, "AMD EPYC (avx2)", "rollout"), ZEN2, "2026-12-21T10:30:00+00:00",
                  "5" * 40, top_steps_per_s=123.4, ok=True)
    before = m.render(results, bench_dir)
    _write(path, ZEN2, "2026-12-21T10:30:00+00:00", "5" * 40, top_steps_per_s=987.6, ok=True)
    after = m.render(results, bench_dir)
    assert "123.4" in before and "123.4" not in after
    assert "987.6" in after and ">= 870: met" in after and ">= 870: **not met**" in before


def test_the_committed_document_is_the_generated_one():
    assert m.DOC.read_text() == m.render(), "docs/measurements.md is hand-edited or stale: python -m bench.measurements"


def test_flattening_keeps_scalars_and_short_lists():
    flat = m.flatten({"a": {"b": 1, "c": {"d": 2.5}}, "_meta": {"x": 1}, "rows": [{"x": 1}],
                      "sizes": [64, 36], "medians": [1.0, 2.0, 3.0, 4.0, 5.0, 6.0], "name": "room"})
    assert flat == {"a.b": 1, "a.c.d": 2.5, "medians": [1.0, 2.0, 3.0, 4.0, 5.0, 6.0], "name": "room",
                    "sizes": [64, 36]}
    assert m.fmt([64, 36]) == "64, 36" and m.fmt(flat["medians"]) == "6 values, 1 to 6"
    assert m.fmt(326123.4) == "326,123" and m.fmt(0.05991) == "0.05991" and m.fmt(True) == "yes"


def test_verdicts():
    assert m.verdict(3.2, ("<=", 3.3, "")) is True
    assert m.verdict(3.4, ("<=", 3.3, "")) is False
    assert m.verdict(0.25, ("<", 0.25, "")) is False
    assert m.verdict(None, (">=", 870, "")) is None
    assert m.verdict("fast", (">=", 870, "")) is None
    assert m.verdict(True, (">=", 870, "")) is None  # a flag is not a figure
    assert m.verdict(False, ("==", True, "")) is False


def test_goals_are_read_without_importing(tmp_path):
    (tmp_path / "bench_x.py").write_text("import not_a_module\n" + GOALS)
    assert m.declared_goals("x", tmp_path)["top_steps_per_s"] == (">=", 870.0, "closed-loop steps/s")
    assert m.declared_goals("absent", tmp_path) == {}
    (tmp_path / "bench_bad.py").write_text('GOALS = {"x": ("~", 1, "what")}\n')
    with pytest.raises(ValueError):
        m.declared_goals("bad", tmp_path)


def test_the_shipped_goals():
    goals = {p.stem.removeprefix("bench_"): m.declared_goals(p.stem.removeprefix("bench_"))
             for p in m.HERE.glob("bench_*.py")}
    assert goals["stages"]["small.wall_s"][:2] == ("<=", 900)
    assert goals["rollout"]["top_steps_per_s"][:2] == (">=", 870.0)
    assert goals["mpc"]["N=40.sqp_hpipm_gn_tol1e-4_iter3 (default).median_ms"][:2] == ("<=", 3.3)
    assert goals["render"]["results.160x90_threads1.ms_per_frame"][:2] == ("<=", 5.0)
    assert goals["engine"]["sha256_gb_per_s"][:2] == (">=", 1.0)


def _git(repo: Path, *args: str) -> None:
    subprocess.run(["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t", *args], check=True,
                   capture_output=True)


def test_commit_names_head_and_marks_changed_tracked_files(tmp_path):
    assert m.git_commit(tmp_path) is None  # outside git
    _git(tmp_path, "init", "-q")
    (tmp_path / "code.py").write_text("x = 1\n")
    _git(tmp_path, "add", "code.py")
    _git(tmp_path, "commit", "-q", "-m", "first")
    head = subprocess.run(["git", "-C", str(tmp_path), "rev-parse", "HEAD"], capture_output=True,
                          text=True).stdout.strip()
    assert m.git_commit(tmp_path) == head
    (tmp_path / "new.txt").write_text("untracked\n")
    assert m.git_commit(tmp_path) == head
    (tmp_path / "code.py").write_text("x = 2\n")
    assert m.git_commit(tmp_path) == head + "-dirty"
