"""The front door: a short README that opens with the set-up commands, carries the published
study's numbers (not retyped ones), links only to files that exist, and keeps no diary."""

import importlib.util
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
# Prose that dates a number by the work period it came from, not by its date, commit and CPU kind.
DIARY = re.compile(r"\b(this|that|the|last|next|earlier|later|previous|an|a|every|each|one|same)\s+"
                   r"(stop|session)s?('s)?\b", re.IGNORECASE)


def _readme_tool():
    spec = importlib.util.spec_from_file_location("readme_results", ROOT / "tools" / "readme_results.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_readme_is_short():
    text = README.read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 250
    assert len(text.encode("utf-8")) <= 15 * 1024


def test_readme_opens_with_the_two_setup_commands():
    text = README.read_text(encoding="utf-8")
    first_block = text.split("```", 2)[1]
    lines = [line.split("#")[0].strip() for line in first_block.strip().splitlines()]
    assert lines == ["make install && make run", "make test"]
    assert text.index("```") < text.index("\n## ")  # before anything else but the title


def test_ci_runs_exactly_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    commands = [line.strip() for line in ci.splitlines() if line.strip().startswith("make ")]
    assert commands == ["make install", "make test"]


def test_readme_results_are_the_published_studys():
    tool = _readme_tool()
    text = README.read_text(encoding="utf-8")
    assert text == tool.render(text), "README.md's results block differs from docs/results/default: run `make readme`"


def test_the_readme_tool_notices_a_retyped_number(tmp_path):
    tool = _readme_tool()
    text = README.read_text(encoding="utf-8")
    begin = text.index(tool.BEGIN) + len(tool.BEGIN)
    tampered = text[:begin] + "\n| a claim | seen | 99.9 |" + text[begin:]
    assert tool.render(tampered) != tampered


def test_readme_links_point_at_files_that_exist():
    text = README.read_text(encoding="utf-8")
    links = re.findall(r"\]\(([^)#\s]+)", text)
    assert links
    missing = [link for link in links if "://" not in link and not (ROOT / link).exists()]
    assert not missing


def test_no_diary_in_the_front_door_docs_and_config():
    files = [README, ROOT / "CONTRIBUTING.md", *sorted((ROOT / "docs").rglob("*.md")),
             *sorted((ROOT / "conf").rglob("*.yaml")), ROOT / "pipeline.yaml"]
    hits = []
    for path in files:
        if not path.is_file():
            continue
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if DIARY.search(line):
                hits.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()[:100]}")
    assert not hits
    assert not re.search(r"\b(stops?|sessions?)\b", README.read_text(encoding="utf-8"), re.IGNORECASE)
