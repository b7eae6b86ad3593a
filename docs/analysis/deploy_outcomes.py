"""The outcome tables of docs/deploy.md, from published results (never retyped).

    .venv/bin/python docs/analysis/deploy_outcomes.py            # print the tables
    .venv/bin/python docs/analysis/deploy_outcomes.py --write    # rewrite the block in docs/deploy.md
    .venv/bin/python docs/analysis/deploy_outcomes.py --check    # exit 1 when the block is stale
    .venv/bin/python docs/analysis/deploy_outcomes.py --collect fp32=PILOT:EPISODES int8=PILOT:EPISODES [--commit SHA]
        # keep the outcomes of `singer fly --pilot PILOT --out EPISODES` in docs/results/deploy/pilots.json

Reads `docs/results/runtime/` (`singer study runtime --publish docs/results/runtime`: the pipeline
with every flight's networks on torch or on ONNX Runtime, paired on the same starts, with each
member's stage times) and `docs/results/deploy/pilots.json` (exported pilots, fp32 and int8,
flown on the evaluation's seen starts, each start paired with the torch evaluation's outcome).
"""

from __future__ import annotations

import datetime
import hashlib
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "deploy.md"
RUNTIME = ROOT / "docs" / "results" / "runtime"
PILOTS = ROOT / "docs" / "results" / "deploy" / "pilots.json"
BEGIN, END = "<!-- outcomes:begin -->", "<!-- outcomes:end -->"
FLYING = ("dagger", "failures", "eval_")  # the stages whose flights rollout.runtime changes
KEPT = ("policy", "regime", "episode", "branch_id", "query", "outcome", "torch_outcome", "steps")


def _p(value: float) -> str:
    return "< 0.001" if value < 0.001 else f"{value:.3f}"


def _runtime_source(study: Path) -> str:
    p = json.loads((study / "provenance.json").read_text())
    commit = (p.get("commit") or "not in git")[:10] + (" (uncommitted changes)" if p.get("dirty") else "")
    date = ((p.get("stages_ran") or {}).get("last_ended") or "?")[:10]
    return (f"[runtime](results/runtime/report.md): {date}, {commit}, "
            f"{', '.join(p.get('cpu') or {}) or 'unknown CPU'}")


def runtime_outcomes(study: Path = RUNTIME) -> list[str]:
    rows = [r for r in json.loads((study / "comparisons.json").read_text()) if r.get("kind") == "trend"]
    lines = [f"Source: {_runtime_source(study)}. Each row: a policy flown with `rollout.runtime=onnx` against the "
             "same policy with `torch`, on the same starts (exact McNemar on success). The BC policies fly the same "
             "weights in both arms; DAgger and IQL were also trained on flights of their arm's runtime.", "",
             "| policy | regime | protocol | pairs | same success | onnx-only | torch-only | paired difference (pts) | p |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["a"], r["regime"], r.get("protocol", ""))):
        same = r["pairs"] - r["a_only"] - r["b_only"]
        lines.append(f"| {r['a']} | {r['regime']} | {r.get('protocol', '')} | {r['pairs']} | "
                     f"{same} ({100 * same / r['pairs']:.1f} %) | {r['a_only']} | {r['b_only']} | "
                     f"{100 * r['difference']:+.1f} | {_p(r['p_value'])} |")
    return lines


def runtime_stage_times(study: Path = RUNTIME) -> list[str]:
    p = json.loads((study / "provenance.json").read_text())
    stages = p.get("member_stages") or {}
    torch_runs, onnx_runs = stages.get("torch_s0") or {}, stages.get("onnx_s0") or {}
    flying = [s for s in torch_runs if s.startswith(FLYING) and s in onnx_runs
              and torch_runs[s]["key"] != onnx_runs[s]["key"]]
    lines = [f"Source: {_runtime_source(study)}, the wall times of the stages that fly policies, in each member "
             "(the other stages are one run both members share, or, for IQL, training on the flights' data).", "",
             "| stage | torch (s) | onnx (s) | onnx / torch |", "|---|---:|---:|---:|"]
    for s in flying:
        t, o = torch_runs[s]["wall_s"], onnx_runs[s]["wall_s"]
        lines.append(f"| {s} | {t:.1f} | {o:.1f} | {o / t:.2f} |")
    t, o = sum(torch_runs[s]["wall_s"] for s in flying), sum(onnx_runs[s]["wall_s"] for s in flying)
    lines.append(f"| **all of them** | {t:.1f} | {o:.1f} | {o / t:.2f} |")
    return lines


def pilot_outcomes(path: Path = PILOTS) -> list[str]:
    sys.path.insert(0, str(ROOT))
    from singer.report.stats import mcnemar_exact

    data = json.loads(path.read_text())
    prov = data["provenance"]
    pilots = data["pilots"]
    lines = [f"Source: `{path.relative_to(ROOT).as_posix()}`: {prov['date']}, {prov['commit'][:10]}, {prov['cpu']}; "
             f"{pilots['fp32']['stage']} (run {pilots['fp32']['key'][:12]}) exported twice and flown on the "
             "evaluation's seen starts with `singer fly --pilot`. Each row: A against B on the same starts "
             "(exact McNemar on success).", "",
             "| A | B | pairs | A successes | B successes | same outcome | A-only | B-only | p |",
             "|---|---|---|---|---|---|---|---|---|"]

    def outcomes(name: str, column: str) -> dict:
        return {(r["regime"], r["episode"], r["branch_id"], r["query"]): r[column] for r in pilots[name]["rows"]}

    sides = {"fp32 pilot (ONNX Runtime)": outcomes("fp32", "outcome"), "int8 pilot": outcomes("int8", "outcome"),
             "torch evaluation": outcomes("fp32", "torch_outcome")}
    for a, b in (("fp32 pilot (ONNX Runtime)", "torch evaluation"), ("int8 pilot", "fp32 pilot (ONNX Runtime)"),
                 ("int8 pilot", "torch evaluation")):
        keys = [k for k in sides[a] if k in sides[b] and sides[a][k] is not None and sides[b][k] is not None]
        xa, xb = [sides[a][k] == "success" for k in keys], [sides[b][k] == "success" for k in keys]
        test = mcnemar_exact(xa, xb)
        same = sum(sides[a][k] == sides[b][k] for k in keys)
        lines.append(f"| {a} | {b} | {len(keys)} | {sum(xa)} | {sum(xb)} | {same} ({100 * same / len(keys):.1f} %) | "
                     f"{test.a_only} | {test.b_only} | {_p(test.p_value)} |")
    return lines


def block() -> str:
    parts = [BEGIN, "", "### ONNX Runtime in the loop: outcomes", ""]
    parts += runtime_outcomes() if (RUNTIME / "comparisons.json").is_file() else ["(not published yet)"]
    parts += ["", "### ONNX Runtime in the loop: stage times", ""]
    parts += runtime_stage_times() if (RUNTIME / "provenance.json").is_file() else ["(not published yet)"]
    parts += ["", "### Exported pilots, fp32 and int8: outcomes", ""]
    parts += pilot_outcomes() if PILOTS.is_file() else ["(not collected yet)"]
    return "\n".join([*parts, "", END])


def collect(pairs: list[str]) -> None:
    """pilots.json from `NAME=PILOT_DIR:EPISODES_PARQUET` (names fp32 and int8) and, optionally,
    `--commit SHA`: the commit of the code that flew them (default: this checkout's HEAD)."""
    commit = None
    if "--commit" in pairs:
        at = pairs.index("--commit")
        commit = pairs[at + 1]
        pairs = pairs[:at] + pairs[at + 2:]
    import pyarrow.parquet as pq

    sys.path.insert(0, str(ROOT))
    from singer.pipeline.host import cpu_description, cpu_kind

    pilots = {}
    for item in pairs:
        name, _, rest = item.partition("=")
        folder, _, episodes = rest.partition(":")
        manifest = json.loads((Path(folder) / "manifest.json").read_text())
        rows = pq.read_table(episodes, columns=list(KEPT)).to_pylist()
        pilots[name] = {"stage": manifest["source"].get("stage"), "key": manifest["source"].get("key"),
                        "manifest_sha256": hashlib.sha256((Path(folder) / "manifest.json").read_bytes()).hexdigest(),
                        "quantization": manifest.get("quantization"), "rows": rows}
    if set(pilots) != {"fp32", "int8"}:
        raise SystemExit("--collect needs fp32=... and int8=...")
    commit = commit or subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True,
                                      text=True).stdout.strip()
    prov = {"date": datetime.date.today().isoformat(), "commit": commit, "cpu": cpu_kind(cpu_description()),
            "command": "singer fly --pilot DIR --out EPISODES, for each pilot"}
    PILOTS.parent.mkdir(parents=True, exist_ok=True)
    PILOTS.write_text(json.dumps({"provenance": prov, "pilots": pilots}, indent=1, sort_keys=True) + "\n")


def main(argv: list[str]) -> int:
    if argv[:1] == ["--collect"]:
        collect(argv[1:])
        return 0
    text = DOC.read_text()
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{DOC} has no {BEGIN} ... {END} block")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    new = head + block() + tail
    if "--check" in argv:
        if new != text:
            print(f"{DOC.relative_to(ROOT)}: the outcome tables are stale; run {Path(__file__).relative_to(ROOT)} --write")
            return 1
        return 0
    if "--write" in argv:
        DOC.write_text(new)
    else:
        print(block())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
