"""docs/measurements.md, generated from the benchmark results: `python -m bench.measurements`.

Results live per CPU kind, `bench/results/<cpu-slug>/<topic>.json` (the latest run of each
topic on that kind; `python -m bench` writes them and calls this). Files of the older flat
layout, `bench/results/<topic>.json`, are read too and sorted into their kind by their
`_meta.cpu`. Figures measured on one CPU kind need not carry over to another (bf16 training
needs AVX-512 BF16 or AMX; the compiled kernels vectorize for what the CPU has), so the document
has one section per kind and never mixes them in one table.

Goals are declared next to each benchmark, as a literal `GOALS` dict in `bench/bench_<topic>.py`:
`{"dotted.metric.key": (op, value, "what it is")}` with op one of <=, <, >=, >, ==. They are read
from the source with `ast.literal_eval`, not imported, so the document regenerates in a blink
and without torch or numba.
"""

from __future__ import annotations

import argparse
import ast
import datetime
import json
import operator
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from singer.pipeline.host import cpu_kind  # noqa: F401 (the one CPU-kind label; bench.__main__ uses it too)

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results"
DOC = ROOT / "docs" / "measurements.md"
SCRATCH = "scratch"  # results of non-default settings: kept apart, ignored by git and the document

OPS = {"<=": operator.le, "<": operator.lt, ">=": operator.ge, ">": operator.gt, "==": operator.eq}

# ---------------------------------------------------------------------------------------------
# CPU kind


def cpu_slug(kind: str) -> str:
    """A filesystem- and URL-safe name for a CPU kind: "amd-epyc-avx2"."""
    return re.sub(r"[^a-z0-9]+", "-", kind.lower()).strip("-") or "unknown"


def git_commit(root: Path = ROOT) -> str | None:
    """HEAD, with "-dirty" where tracked files differ from it (the benchmarks' own outputs
    aside: a run writes them), or None outside git."""
    from singer.pipeline.provenance import git_commit as work_tree

    state = work_tree(root, exclude=[root / "bench" / "results", root / "docs" / "measurements.md"])
    if state["commit"] is None:
        return None
    return state["commit"] + ("-dirty" if state["dirty"] else "")


def result_path(results_dir: Path, kind: str, topic: str, scratch: bool = False) -> Path:
    base = results_dir / SCRATCH if scratch else results_dir
    return base / cpu_slug(kind) / f"{topic}.json"


# ---------------------------------------------------------------------------------------------
# Reading results and goals


@dataclass
class Result:
    topic: str
    kind: str
    path: Path
    data: dict

    @property
    def meta(self) -> dict:
        return self.data.get("_meta") or {}

    @property
    def when(self) -> datetime.datetime:
        try:
            moment = datetime.datetime.fromisoformat(str(self.meta.get("date")))
        except ValueError:
            return datetime.datetime.min.replace(tzinfo=datetime.timezone.utc)
        return moment if moment.tzinfo else moment.replace(tzinfo=datetime.timezone.utc)


def load_results(results_dir: Path = RESULTS) -> list[Result]:
    """Every readable result: <kind>/<topic>.json and the older flat <topic>.json."""
    found = []
    # scratch/<kind>/<topic>.json lies a level deeper, out of both patterns.
    paths = sorted(results_dir.glob("*.json")) + sorted(results_dir.glob("*/*.json"))
    for path in paths:
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            print(f"measurements: skipping unreadable {path}", file=sys.stderr)
            continue
        if not isinstance(data, dict):
            continue
        meta = data.get("_meta") or {}
        kind = cpu_kind(meta["cpu"]) if isinstance(meta.get("cpu"), dict) else meta.get("cpu_kind") or "unknown CPU"
        found.append(Result(path.stem, kind, path, data))
    return found


def latest(results: list[Result]) -> dict[str, dict[str, Result]]:
    """{kind: {topic: the newest result}}."""
    out: dict[str, dict[str, Result]] = {}
    for result in results:
        held = out.setdefault(result.kind, {}).get(result.topic)
        if held is None or result.when >= held.when:  # a tie: the per-kind file, read last
            out[result.kind][result.topic] = result
    return out


def declared_goals(topic: str, bench_dir: Path = HERE) -> dict[str, tuple]:
    """The literal `GOALS` of bench/bench_<topic>.py ({} if it declares none or is gone)."""
    path = bench_dir / f"bench_{topic}.py"
    if not path.exists():
        return {}
    goals: dict = {}
    for node in ast.parse(path.read_text(), str(path)).body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1:
            target = node.targets[0]
        elif isinstance(node, ast.AnnAssign) and node.value is not None:
            target = node.target
        else:
            continue
        if isinstance(target, ast.Name) and target.id == "GOALS":
            goals = ast.literal_eval(node.value)
    for key, goal in goals.items():
        if not (isinstance(goal, tuple) and len(goal) == 3 and goal[0] in OPS and isinstance(goal[2], str)
                and isinstance(goal[1], (int, float, bool))):
            raise ValueError(f"{path}: GOALS[{key!r}] must be (op, number, description), op in {list(OPS)}: {goal!r}")
    return goals


def verdict(value, goal: tuple) -> bool | None:
    """Whether `value` meets `goal`; None where there is no figure to judge."""
    op, target, _ = goal
    if value is None or isinstance(value, str) or (isinstance(value, bool) != isinstance(target, bool)):
        return None
    return bool(OPS[op](value, target))


# ---------------------------------------------------------------------------------------------
# Flattening a result into tables


def _natural(key: str):
    """Numbers in keys by value: batch sizes 1, 8, 32, 64; densities 0.25, 0.5."""
    try:
        return [(0, float(key), "")]
    except ValueError:
        return [(0, int(part), "") if part.isdigit() else (1, 0, part) for part in re.split(r"(\d+)", str(key))]


def _scalar(value) -> bool:
    return value is None or isinstance(value, (bool, int, float, str))


def _shown(value) -> bool:
    """Scalars and lists of numbers go in tables; lists of anything else are left out."""
    return _scalar(value) or (isinstance(value, list)
                              and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value))


def flatten(value: dict, prefix: str = "") -> dict:
    """{"a.b.c": leaf} of every shown leaf (keys starting with "_" are metadata, left out)."""
    out = {}
    for key in sorted(value, key=_natural):
        if str(key).startswith("_"):
            continue
        item, name = value[key], f"{prefix}{key}"
        if isinstance(item, dict):
            out.update(flatten(item, name + "."))
        elif _shown(item):
            out[name] = item
    return out


def fmt(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        if value != value or value in (float("inf"), float("-inf")):
            return str(value)
        return f"{value:,.0f}" if abs(value) >= 1000 else f"{value:.4g}"
    if isinstance(value, list):
        if len(value) <= 4:
            return ", ".join(fmt(v) for v in value)
        return f"{len(value)} values, {fmt(min(value))} to {fmt(max(value))}"
    return str(value).replace("|", "\\|").replace("\n", " ")


LONG_TEXT = 60  # longer strings (notes) go below the table, not in a cell


def _pivot(group: dict) -> tuple[str, list[str]] | None:
    """How a dict of parallel rows ({"1": {...}, "8": {...}}) reads best as one table: ("rows",
    columns) with an entry per row, ("columns", rows) with an entry per column when there are
    few entries of many metrics, or None (flatten it)."""
    entries = [v for k, v in group.items() if not str(k).startswith("_")]
    if len(entries) < 2 or not all(isinstance(e, dict) for e in entries):
        return None
    # Entries that hold only dicts are tables of tables: pivot a level further down instead.
    if not any(_scalar(v) for e in entries for v in e.values()):
        return None
    keys = [set(flatten(e)) for e in entries]
    union = set().union(*keys)
    if not union or len(set.intersection(*keys)) * 2 < len(union):
        return None
    if any(isinstance(v, str) and len(v) > LONG_TEXT for e in entries for v in flatten(e).values()):
        return None
    metrics = sorted(union, key=_natural)
    if len(metrics) <= 12:
        return "rows", metrics
    if len(entries) <= 4:
        return "columns", metrics
    return None


@dataclass
class Block:
    """A flat table (title None: metric | value | goal) or a pivot of parallel rows."""
    title: str | None
    rows: list[str]  # row labels
    columns: list[str]  # column labels (flat: ["value"])
    cells: list[list[str]]


def _cell(key: str, value, goals: dict) -> tuple[str, str]:
    """(figure, goal text) of one metric."""
    goal = goals.get(key)
    if goal is None:
        return fmt(value), ""
    met = verdict(value, goal)
    judged = "no figure" if met is None else ("met" if met else "**not met**")
    return fmt(value), f"{goal[0]} {fmt(goal[1])}: {judged}"


def blocks(result: dict, goals: dict) -> tuple[list[Block], list[tuple[str, str]]]:
    """The tables of one result, and its long texts as (key, text) notes."""
    flat_rows: list[tuple[str, object]] = []
    pivots: list[Block] = []
    notes: list[tuple[str, str]] = []

    def walk(node: dict, prefix: str) -> None:
        shape = _pivot(node)
        if shape:
            pivots.append(_pivot_block(prefix.rstrip("."), node, shape, goals))
            return
        for key in sorted(node, key=_natural):
            if str(key).startswith("_"):
                continue
            item, name = node[key], f"{prefix}{key}"
            if isinstance(item, dict):
                walk(item, name + ".")
            elif isinstance(item, str) and len(item) > LONG_TEXT:
                notes.append((name, item))
            elif _shown(item):
                flat_rows.append((name, item))

    walk(result, "")
    out = []
    if flat_rows:
        cells = [list(_cell(k, v, goals)) for k, v in flat_rows]
        with_goals = any(c[1] for c in cells)
        out.append(Block(None, [k for k, _ in flat_rows], ["value", "goal"] if with_goals else ["value"],
                         [c if with_goals else c[:1] for c in cells]))
    return out + pivots, notes


def _pivot_block(title: str, group: dict, shape: tuple[str, list[str]], goals: dict) -> Block:
    orientation, metrics = shape
    entries = sorted((k for k in group if not str(k).startswith("_")), key=_natural)
    flats = {e: flatten(group[e]) for e in entries}

    def cell(entry, metric):
        if metric not in flats[entry]:
            return ""
        key = f"{title}.{entry}.{metric}" if title else f"{entry}.{metric}"
        figure, goal = _cell(key, flats[entry][metric], goals)
        return f"{figure} (goal {goal})" if goal else figure

    if orientation == "rows":
        return Block(title, [str(e) for e in entries], metrics, [[cell(e, m) for m in metrics] for e in entries])
    return Block(title, metrics, [str(e) for e in entries], [[cell(e, m) for e in entries] for m in metrics])


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines


# ---------------------------------------------------------------------------------------------
# The document


def _when(result: Result) -> str:
    if result.when.year == 1:
        return "date unknown"
    return result.when.astimezone(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


def _commit(result: Result) -> str:
    commit = result.meta.get("commit")
    if not commit:
        return "commit unknown"
    commit = str(commit)
    head = commit.removesuffix("-dirty")
    return f"commit `{head[:10]}{commit[len(head):]}`"


def _flags(results: list[Result]) -> str:
    seen = []
    for result in results:
        flags = (result.meta.get("cpu") or {}).get("flags")
        text = "unknown" if flags is None else (", ".join(flags) or "none of those tracked")
        if text not in seen:
            seen.append(text)
    return "; ".join(seen)


def _models(results: list[Result]) -> list[str]:
    return sorted({str((r.meta.get("cpu") or {}).get("model") or "unknown") for r in results})


def _goal_rows(topic: str, result: Result | None, goals: dict) -> list[list[str]]:
    flat = flatten(result.data) if result else {}
    rows = []
    for key in sorted(goals, key=_natural):
        op, target, what = goals[key]
        value = flat.get(key)
        met = verdict(value, goals[key])
        judged = "no figure" if met is None else ("met" if met else "**not met**")
        rows.append([fmt(what), topic, f"`{key}`", fmt(value) if key in flat else "-", f"{op} {fmt(target)}", judged])
    return rows


def render(results_dir: Path = RESULTS, bench_dir: Path = HERE) -> str:
    by_kind = latest(load_results(results_dir))
    topics = sorted({p.stem.removeprefix("bench_") for p in bench_dir.glob("bench_*.py")})
    goals = {t: declared_goals(t, bench_dir) for t in sorted(set(topics).union(*map(set, by_kind.values())))}
    lines = [
        "# Measurements",
        "",
        "<!-- Generated by `python -m bench.measurements` from bench/results/; do not edit by hand. -->",
        "",
        "Generated from the benchmark results in `bench/results/<cpu-kind>/<topic>.json`: do not edit",
        "it by hand. `make bench` runs every benchmark and refreshes it; `python -m bench TOPIC` reruns",
        "one topic and refreshes it too; `python -m bench.measurements` rebuilds it from the stored",
        "results alone.",
        "",
        f"Topics: {', '.join(topics)}.",
        "",
        "Each CPU kind has its own section, with the latest run of each topic on it. Compare figures",
        "only within one kind: bf16 training needs AVX-512 BF16 or AMX, and the compiled kernels",
        "vectorize for what the CPU has. A kind is the CPU family and the extensions that set it apart",
        "(`singer.pipeline.host.cpu_kind`). Goals are declared beside each benchmark (`GOALS` in",
        "`bench/bench_<topic>.py`) and judged here against its latest figure.",
        "",
    ]
    if not by_kind:
        lines += ["No results yet: run `make bench`.", ""]
    for kind in sorted(by_kind):
        runs = by_kind[kind]
        models = _models(list(runs.values()))
        lines += [f"## {kind}", "", f"CPU model: {', '.join(models)}; flags: {_flags(list(runs.values()))}.", ""]
        missing = [t for t in topics if t not in runs]
        if missing:
            lines += [f"Not measured on this kind yet: {', '.join(missing)}.", ""]
        goal_rows = [row for topic in sorted(goals) if goals[topic]
                     for row in _goal_rows(topic, runs.get(topic), goals[topic])]
        if goal_rows:
            header = ["goal", "topic", "metric", "latest", "wanted", "verdict"]
            lines += ["Goals:", ""] + _table(header, goal_rows) + [""]
        for topic in sorted(runs, key=_natural):
            result = runs[topic]
            meta = result.meta
            where = [f"{meta.get('seconds', '?')} s" if meta.get("seconds") is not None else None,
                     f"{meta['cpus']} CPUs" if meta.get("cpus") else None,
                     f"Python {meta['python']}" if meta.get("python") else None]
            if len(models) > 1:
                where.append(str((meta.get("cpu") or {}).get("model") or "unknown model"))
            lines += [f"### {topic}", "",
                      f"`python -m bench {topic}`: {_when(result)}, {_commit(result)}; "
                      + ", ".join(w for w in where if w) + ".", ""]
            tables, notes = blocks(result.data, goals.get(topic, {}))
            for block in tables:
                rows = [[f"`{r}`", *c] for r, c in zip(block.rows, block.cells)]
                if block.title is None:
                    lines += _table(["metric", *block.columns], rows)
                else:
                    lines += [f"`{block.title}`:", ""] if block.title else []
                    lines += _table(["", *block.columns], rows)
                lines.append("")
            for key, text in notes:
                lines += [f"*{key}*: {fmt(text)}", ""]
    return "\n".join(lines).rstrip("\n") + "\n"


def write(results_dir: Path = RESULTS, doc: Path = DOC, bench_dir: Path = HERE) -> Path:
    text = render(results_dir, bench_dir)
    doc.parent.mkdir(parents=True, exist_ok=True)
    if not doc.exists() or doc.read_text() != text:
        doc.write_text(text)
    return doc


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.measurements", description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=RESULTS, help="results folder (default: bench/results)")
    parser.add_argument("--out", type=Path, default=DOC, help="document to write (default: docs/measurements.md)")
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 if the document is out of date")
    args = parser.parse_args(argv)
    if args.check:
        current = args.out.read_text() if args.out.exists() else None
        if current != render(args.results):
            print(f"{args.out} is out of date: run python -m bench.measurements", file=sys.stderr)
            return 1
        return 0
    print(write(args.results, args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
