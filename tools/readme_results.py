"""Copy the published default study's claims table into README.md, so the README's results
are the study's own numbers and never retyped.

    python tools/readme_results.py            # rewrite the block between the results markers
    python tools/readme_results.py --check    # exit 1 when the README's block is not the study's

`make readme` runs the first; tests/test_readme.py runs the check. The block is made from
`docs/results/default/claims.json` and `provenance.json`, which `singer study default
--publish docs/results/default` writes.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
STUDY = ROOT / "docs" / "results" / "default"
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"


def block(study: Path = STUDY) -> str:
    sys.path.insert(0, str(ROOT))
    from singer.report.study import claims_markdown

    claims_file, provenance_file = study / "claims.json", study / "provenance.json"
    if not claims_file.is_file() or not provenance_file.is_file():
        return ("No published default study yet: `singer study default --publish docs/results/default`, "
                "then `make readme`.")
    claims = json.loads(claims_file.read_text())
    p = json.loads(provenance_file.read_text())
    commit = (p.get("commit") or "not in git")[:10] + (" with uncommitted changes" if p.get("dirty") else "")
    date = ((p.get("stages_ran") or {}).get("last_ended") or p.get("published") or "?")[:10]
    lock = f", `{p['lock']['file']}` {p['lock']['sha256'][:12]}" if p.get("lock") else ""
    lines = [f"Data of {date}, commit {commit}, {', '.join(p.get('cpu') or {}) or 'unknown CPU'}, training "
             f"{', '.join(p.get('precision') or {}) or 'precision not recorded'}{lock}.", ""]
    return "\n".join(lines + claims_markdown(claims))


def render(text: str, study: Path = STUDY) -> str:
    if BEGIN not in text or END not in text:
        raise SystemExit(f"README.md has no {BEGIN} ... {END} block")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n{block(study)}\n{END}{tail}"


def main(argv: list[str]) -> int:
    text = README.read_text(encoding="utf-8")
    wanted = render(text)
    if "--check" in argv:
        if text != wanted:
            print("README.md's results block is not the published default study's: run `make readme`", file=sys.stderr)
            return 1
        return 0
    README.write_text(wanted, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
