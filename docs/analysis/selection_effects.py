"""The tables of docs/analysis/protocols.md, from the published studies (never retyped).

    .venv/bin/python docs/analysis/selection_effects.py            # print the tables
    .venv/bin/python docs/analysis/selection_effects.py --write    # rewrite the block in protocols.md
    .venv/bin/python docs/analysis/selection_effects.py --check    # exit 1 when the block is stale

Reads `docs/results/selection/` (`singer study selection --publish docs/results/selection`: each
of the reference code's choices against singer's, paired on the same starts, under both
protocols), `docs/results/default/` (the IQL comparisons on the selection starts and on
held-out starts of the same branches) and `docs/results/scale/` (`singer study scale`: the
success of the Table-1 policies at 12, 36 and 110 branches per object under both protocols).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOC = Path(__file__).resolve().with_name("protocols.md")
SELECTION, DEFAULT = ROOT / "docs" / "results" / "selection", ROOT / "docs" / "results" / "default"
SCALE = ROOT / "docs" / "results" / "scale"  # `singer study scale` judged under both protocols
BEGIN, END = "<!-- tables:begin -->", "<!-- tables:end -->"
ARMS = {"rollback_on_test": "DAgger's rollback on the evaluation's own first seen starts",
        "exact_starts": "seen flights from each branch's exact first state",
        "reference_dagger": "the reference's DAgger schedule (beta 0.8 x0.92, deviation filter, lr 2e-5, 12 rounds)",
        "reference_throughout": "the reference protocol in DAgger's validation and the failure collection"}


def _p(value: float) -> str:
    return "< 0.001" if value < 0.001 else f"{value:.3f}"


def _source(study: Path) -> str:
    p = json.loads((study / "provenance.json").read_text())
    commit = (p.get("commit") or "not in git")[:10] + (" (uncommitted changes)" if p.get("dirty") else "")
    date = ((p.get("stages_ran") or {}).get("last_ended") or "?")[:10]
    return f"[{study.name}](../{study.relative_to(DOC.parent.parent).as_posix()}/report.md): {date}, {commit}, " \
           f"{', '.join(p.get('cpu') or {}) or 'unknown CPU'}"


def switches_table(study: Path = SELECTION) -> list[str]:
    rows = [r for r in json.loads((study / "comparisons.json").read_text()) if r.get("kind") == "trend"]
    lines = [f"Source: {_source(study)}. Each row: one policy with the switch against the same policy without it "
             "(`ours`), McNemar on the starts both flew, pairs within a seed.", "",
             "| switch | policy | regime | protocol | pairs | switch-only | ours-only | paired difference (pts) | p | "
             "seeds ahead / behind |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (list(ARMS).index(r["x_text"]) if r["x_text"] in ARMS else 9, r["a"],
                                         r["regime"], r.get("protocol", ""))):
        lines.append(f"| {r['x_text']} | {r['a']} | {r['regime']} | {r.get('protocol', '')} | {r['pairs']} | "
                     f"{r['a_only']} | {r['b_only']} | {100 * r['difference']:+.1f} | {_p(r['p_value'])} | "
                     f"{r['seeds_ahead']} / {r['seeds_behind']} of {r['seeds']} |")
    return lines


def within_arms_table(study: Path = SELECTION) -> list[str]:
    rows = [r for r in json.loads((study / "comparisons.json").read_text()) if r.get("kind") == "variants"]
    order = ["ours", *ARMS]
    lines = [f"Source: {_source(study)}. Each row: two policies of one arm on the starts both flew.", "",
             "| arm | A | B | regime | protocol | pairs | A-only | B-only | paired difference (pts) | p | "
             "seeds ahead / behind |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["a"], r["regime"], order.index(r["x_text"]) if r["x_text"] in order else 9,
                                         r.get("protocol", ""))):
        lines.append(f"| {r['x_text']} | {r['a']} | {r['b']} | {r['regime']} | {r.get('protocol', '')} | {r['pairs']} | "
                     f"{r['a_only']} | {r['b_only']} | {100 * r['difference']:+.1f} | {_p(r['p_value'])} | "
                     f"{r['seeds_ahead']} / {r['seeds_behind']} of {r['seeds']} |")
    return lines


def iql_table(study: Path = DEFAULT) -> list[str]:
    rows = [r for r in json.loads((study / "comparisons.json").read_text())
            if r["a"].startswith("iql@") and r["regime"] in ("hard", "hard_heldout")]
    lines = [f"Source: {_source(study)}.", "",
             "| IQL policy | against | starts | protocol | pairs | IQL-only | DAgger-only | paired difference (pts) | p | "
             "seeds ahead / behind |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["a"], r["regime"], r.get("protocol", ""))):
        lines.append(f"| {r['a']} | {r['b']} | {r['regime']} | {r.get('protocol', '')} | {r['pairs']} | {r['a_only']} | "
                     f"{r['b_only']} | {100 * r['difference']:+.1f} | {_p(r['p_value'])} | "
                     f"{r['seeds_ahead']} / {r['seeds_behind']} of {r['seeds']} |")
    return lines


def scale_table(study: Path = SCALE) -> list[str]:
    """At the scale study's largest point (the paper's 110 branches per object): each Table-1
    policy's seen success under each protocol beside the paper's, the gap with the pooled Wilson
    interval shifted by the paper's value, and which protocol lies closer."""
    sys.path.insert(0, str(ROOT))
    from singer.report.tables import PAPER_TABLE1

    rows = [r for r in json.loads((study / "curve.json").read_text()) if r["regime"] == "seen" and r.get("protocol")]
    if not rows:
        return ["The published scale study was not judged under the protocols (no `protocol` in its curve)."]
    top = max(r["x"] for r in rows)
    lines = [f"Source: {_source(study)}; its largest point, {top:g} branches per object. Gap: singer's pooled seen "
             "success minus the paper's, with the pooled Wilson 95 % interval moved by the same value.", "",
             "| policy | protocol | flights | success % [95 % CI] | paper % | gap (pts) [95 % CI] |",
             "|---|---|---|---|---|---|"]
    closer = []
    for policy in sorted({r["policy"] for r in rows if r["x"] == top and r["policy"] in PAPER_TABLE1}):
        paper = PAPER_TABLE1[policy]["success"].value
        gaps, inside = {}, {}
        for r in sorted((r for r in rows if r["x"] == top and r["policy"] == policy), key=lambda r: r["protocol"]):
            low, high = r["success_ci"]
            gaps[r["protocol"]] = r["success"] - paper
            inside[r["protocol"]] = low <= paper <= high
            lines.append(f"| {policy} | {r['protocol']} | {r['flights']} | {100 * r['success']:.1f} "
                         f"[{100 * low:.1f}, {100 * high:.1f}] | {100 * paper:.1f} | {100 * (r['success'] - paper):+.1f} "
                         f"[{100 * (low - paper):+.1f}, {100 * (high - paper):+.1f}] |")
        if len(gaps) >= 2:
            best = min(gaps, key=lambda k: abs(gaps[k]))
            other = max(gaps, key=lambda k: abs(gaps[k]))
            closer.append(f"- {policy}: `{best}` lies closer to the paper's {100 * paper:.1f} %, by "
                          f"{100 * (abs(gaps[other]) - abs(gaps[best])):.1f} points of gap "
                          f"({100 * gaps[best]:+.1f} against {100 * gaps[other]:+.1f} under `{other}`); the paper's "
                          f"value is {'inside' if inside[best] else 'outside'} its 95 % interval.")
    return lines + ([""] + closer if closer else [])


def block() -> str:
    parts = ["### What each choice of the reference code is worth", ""]
    parts += switches_table() if (SELECTION / "comparisons.json").is_file() else [
        "Not published yet: `singer study selection --publish docs/results/selection`."]
    if (SELECTION / "comparisons.json").is_file():
        parts += ["", "### The paper's comparisons within each arm", ""] + within_arms_table()
    parts += ["", "### Which protocol lies closer to Table 1 at the paper's data scale", ""]
    parts += scale_table() if (SCALE / "curve.json").is_file() else [
        "Not published yet: `singer study scale --publish docs/results/scale` (conf/study/scale.yaml judges every "
        "member under both protocols)."]
    parts += ["", "### IQL on its own training starts against held-out starts of the same branches", ""]
    parts += iql_table() if (DEFAULT / "comparisons.json").is_file() else ["The default study is not published."]
    return "\n".join(parts)


def render(text: str) -> str:
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{DOC} has no {BEGIN} ... {END} block")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n{block()}\n{END}{tail}"


def main(argv: list[str]) -> int:
    if "--write" in argv:
        DOC.write_text(render(DOC.read_text()))
        return 0
    if "--check" in argv:
        if render(DOC.read_text()) != DOC.read_text():
            print(f"{DOC}: the tables are not the published studies' (run {Path(__file__).name} --write)")
            return 1
        return 0
    print(block())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
