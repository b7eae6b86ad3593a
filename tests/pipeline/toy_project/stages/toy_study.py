"""The toy study's aggregate: one row per member from its comparison table."""

from __future__ import annotations

import json

from stages.toy import _note_call


def aggregate(ctx):
    _note_call(f"study:{ctx.name}")
    rows = []
    for member in ctx.members:
        scores = json.loads(ctx.input(member, "compare.table").read_text())
        rows.append({"member": member, "overrides": ctx.overrides[member], **scores})
    ctx.output("members.json").write_text(json.dumps(rows, sort_keys=True))
    ctx.output("report.md").write_text(f"# {ctx.params['title']}\n\n{len(rows)} members\n")
    ctx.summary["members"] = len(rows)
    ctx.summary["verdicts"] = [f"{len(rows)} members aggregated"]
