"""The study aggregate: every member's evaluation episodes, turned into per-seed rates, pooled
and seed-stratified intervals, and paired tests between variants.

Called by `singer study` (`singer.pipeline.study`) as `aggregate(ctx)`, with one
`evaluate.episodes` table per member (a member is one seed, or any other override list). A
start is identified within a member by (regime, branch, occurrence): the evaluate stage flies
every variant on the same job list, so the k-th flight of branch b in a regime is the same
start for every policy. Pairs never cross members.

Outputs: report.md (tables and the sentences the tests allow), variants.json,
comparisons.json, success_by_seed.png.
"""

from __future__ import annotations

import json

import numpy as np

from singer.report.stats import compare, format_p, summarize_seeds

REGIMES = ("seen", "unseen", "hard", "hard_heldout", "search", "distractor", "absent")


def load_outcomes(path, perception: str, column: str = "success") -> dict:
    """{(policy, regime): {start: outcome}} of one member's episodes table, for one perception;
    the outcome is the boolean `column` (success, collision, declared_at_target, ...)."""
    import pyarrow.parquet as pq

    table = pq.read_table(str(path), columns=["policy", "regime", "perception", "branch_id", column]).to_pydict()
    out: dict = {}
    seen: dict = {}
    for policy, regime, kind, branch, success in zip(table["policy"], table["regime"], table["perception"],
                                                     table["branch_id"], table[column]):
        if kind != perception:
            continue
        count_key = (policy, regime, int(branch))
        k = seen.get(count_key, 0)
        seen[count_key] = k + 1
        out.setdefault((policy, regime), {})[(regime, int(branch), k)] = bool(success)
    return out


def _pct(x: float) -> str:
    return f"{100.0 * x:.1f}"


def verdict_line(c: dict) -> str:
    """One line per comparison row (as in comparisons.json), for the index of published studies:
    "A beats B" only where the row is significant, as in the report's sentences. A trend row (a
    scale study's point against its smallest) compares a policy with itself at two points."""
    p = format_p(c["p_value"])
    p_text = f"p {p}" if p.startswith("<") else f"p = {p}"
    x_text = c.get("x_text") or (f"{c['x']:g}" if isinstance(c.get("x"), (int, float)) else None)
    if c.get("kind") == "trend":
        subject, a, b, where = f"{c['a']}: ", x_text, c.get("x_base_text") or f"{c['x_base']:g}", c["regime"]
    else:
        subject, a, b = "", c["a"], c["b"]
        where = c["regime"] + (f" at {x_text}" if x_text else "")
    if not c["significant"]:
        return (f"{subject}{a} vs {b} ({where}): no significant difference "
                f"({c['a_only']} vs {c['b_only']} of {c['pairs']}, {p_text})")
    a_wins = c["a_only"] > c["b_only"]
    winner, loser = (a, b) if a_wins else (b, a)
    ahead = c["seeds_ahead"] if a_wins else c["seeds_behind"]
    return (f"{subject}{winner} beats {loser} ({where}: {100 * abs(c['difference']):.1f} pts, "
            f"{max(c['a_only'], c['b_only'])} vs {min(c['a_only'], c['b_only'])} of {c['pairs']}, {p_text}, "
            f"ahead in {ahead} of {c['seeds']} seeds)")


def aggregate(ctx) -> None:
    params = ctx.params
    perception = str(params.get("perception", "learned"))
    # `protocols`: judge every flight under each (the evaluate stage's `success@NAME` columns);
    # none: the flights' own `success`, as before the protocols existed.
    protocols = [str(p) for p in params.get("protocols") or []]
    judged = []
    for protocol in protocols or [None]:
        column = "success" if protocol is None else f"success@{protocol}"
        by_member = {m: _member_outcomes(ctx, m, perception, column) for m in ctx.members}
        judged.append(_judge(ctx, params, by_member, protocol))
    rows = [r for j in judged for r in j["rows"]]
    comparisons = [c for j in judged for c in j["comparisons"]]
    claims = [c for j in judged for c in j["claims"]]
    ctx.output("variants.json").write_text(json.dumps(rows, indent=1, sort_keys=True))
    ctx.output("comparisons.json").write_text(json.dumps(comparisons, indent=1, sort_keys=True))
    if claims:
        ctx.output("claims.json").write_text(json.dumps(claims, indent=1, sort_keys=True))
    for j in judged:
        j["figure"] = _figure_name(j["protocol"], first=j is judged[0])
        _figure(ctx.output(j["figure"]), j["rows"], ctx.members)
    ctx.output("report.md").write_text(_markdown(ctx, judged, perception))
    multiple = len(judged) > 1
    ctx.summary.update(members=len(ctx.members), variants=len(rows), comparisons=len(comparisons),
                       significant=sum(c["significant"] for c in comparisons),
                       verdicts=[(f"[{c['protocol']}] " if multiple else "") + verdict_line(c) for c in comparisons])
    if protocols:
        ctx.summary["protocols"] = protocols


def _member_outcomes(ctx, member: str, perception: str, column: str) -> dict:
    import pyarrow.parquet as pq

    path = ctx.input(member, "evaluate.episodes")
    names = pq.read_schema(str(path)).names
    if column not in names:
        judged = sorted(n.split("@", 1)[1] for n in names if n.startswith("success@"))
        raise ValueError(f"study params.protocols: member '{member}''s episodes have no column {column} (judged "
                         f"under: {', '.join(judged) or 'no protocol'}); add the protocol to evaluate.protocol")
    return load_outcomes(path, perception, column)


def _figure_name(protocol: str | None, first: bool) -> str:
    return "success_by_seed.png" if first or protocol is None else f"success_by_seed_{protocol}.png"


def _judge(ctx, params, by_member: dict, protocol: str | None) -> dict:
    """Rates, paired comparisons and claims for one outcome column (one protocol)."""
    tag = {} if protocol is None else {"protocol": protocol}
    variants = sorted({v for outcomes in by_member.values() for v in outcomes},
                      key=lambda v: (REGIMES.index(v[1]) if v[1] in REGIMES else 9, v[0]))
    rows = []
    for policy, regime in variants:
        per_member = {m: list(by_member[m][(policy, regime)].values()) for m in ctx.members
                      if by_member[m].get((policy, regime))}
        if not per_member:
            continue
        s = summarize_seeds(per_member, seed=int(params.get("bootstrap_seed", 0)),
                            resamples=int(params.get("bootstrap_resamples", 2000)))
        rows.append({"policy": policy, "regime": regime, "per_member": {m: list(v) for m, v in s.per_seed.items()},
                     "pooled": s.pooled, "pooled_ci": [s.pooled_low, s.pooled_high],
                     "mean": s.mean, "mean_ci": [s.mean_low, s.mean_high], **tag})
    comparisons = []
    for a, b, regime in params.get("comparisons", []):
        oa = {m: by_member[m].get((a, regime), {}) for m in ctx.members}
        ob = {m: by_member[m].get((b, regime), {}) for m in ctx.members}
        if not any(oa.values()) or not any(ob.values()):
            ctx.log.warning("comparison %s vs %s on %s: a variant has no flights; skipped", a, b, regime)
            continue
        verdict = compare(a, b, {m: v for m, v in oa.items() if v}, {m: v for m, v in ob.items() if v})
        t = verdict.test
        comparisons.append({"a": a, "b": b, "regime": regime, "pairs": t.pairs, "a_only": t.a_only,
                            "b_only": t.b_only, "p_value": t.p_value, "difference": t.difference,
                            "seeds_ahead": verdict.seeds_ahead, "seeds_behind": verdict.seeds_behind,
                            "seeds": verdict.seeds, "significant": verdict.significant,
                            "sentence": verdict.sentence(), **tag})
    claims = [{**c, **tag} for c in claim_rows(params.get("claims", []), rows, comparisons)]
    return {"protocol": protocol, "rows": rows, "comparisons": comparisons, "claims": claims}


def paper_success(policy: str, regime: str):
    """The paper's success rate for a policy in a regime (a PaperValue), where it reports one."""
    from singer.report import tables as T

    table = {"seen": T.PAPER_TABLE1, "hard": T.PAPER_TABLE3_HARD, "unseen": T.PAPER_UNSEEN}.get(regime, {})
    return table.get(policy, {}).get("success")


def claim_rows(claims, rows: list[dict], comparisons: list[dict]) -> list[dict]:
    """Each of the paper's claims ({claim, a, b, regime}: "a beats b"), judged by the paired
    comparison of the same name: reproduced where A is significantly ahead, reversed where B is,
    otherwise not reproduced; with both pooled rates and the paper's, where it gives them. The
    hard-branch claims compare on `hard` (the paper's selection starts) and `hard_heldout`."""
    rates = {(r["policy"], r["regime"]): r for r in rows}
    tests = {(c["a"], c["b"], c["regime"]): c for c in comparisons}
    out = []
    for claim in claims:
        a, b, regime = claim["a"], claim["b"], claim["regime"]
        c = tests.get((a, b, regime))
        if c is None:
            raise ValueError(f"claim {claim['claim']!r}: no comparison [{a}, {b}, {regime}] in the study's params")
        if not c["significant"]:
            verdict = "not reproduced: no significant difference"
        elif c["a_only"] > c["b_only"]:
            verdict = f"reproduced ({c['seeds_ahead']} of {c['seeds']} seeds ahead)"
        else:
            verdict = f"reversed: {b} is ahead ({c['seeds_behind']} of {c['seeds']} seeds)"
        paper_regime = "hard" if regime == "hard_heldout" else regime
        paper = {side: paper_success(policy, paper_regime) for side, policy in (("a", a), ("b", b))}
        out.append({"claim": claim["claim"], "a": a, "b": b, "regime": regime, "verdict": verdict,
                    "reproduced": bool(c["significant"] and c["a_only"] > c["b_only"]),
                    "rate_a": _rate(rates.get((a, regime))), "rate_b": _rate(rates.get((b, regime))),
                    "paper_a": None if paper["a"] is None else paper["a"].value,
                    "paper_b": None if paper["b"] is None else paper["b"].value,
                    "difference": c["difference"], "a_only": c["a_only"], "b_only": c["b_only"], "pairs": c["pairs"],
                    "p_value": c["p_value"]})
    return out


def _rate(row: dict | None) -> dict | None:
    if row is None:
        return None
    return {"pooled": row["pooled"], "ci": row["pooled_ci"],
            "successes": sum(k[0] for k in row["per_member"].values()),
            "flights": sum(k[1] for k in row["per_member"].values())}


def claims_markdown(claims: list[dict]) -> list[str]:
    """The claims table (the README's results table is this one, copied from the published study)."""
    def rate(r):
        return "-" if r is None else f"{_pct(r['pooled'])} [{_pct(r['ci'][0])}, {_pct(r['ci'][1])}]"

    def paper(x):
        return "-" if x is None else _pct(x)

    by_protocol = any("protocol" in c for c in claims)
    first = "| protocol " if by_protocol else ""
    lines = [f"{first}| paper claim (A beats B) | regime | A here % [95 % CI] | B here % [95 % CI] | paper A / B % | "
             "paired difference | discordant A / B of pairs | p | verdict |",
             "|---" * (10 if by_protocol else 9) + "|"]
    # Each claim under every protocol side by side: the claims come protocol by protocol.
    protocols = list(dict.fromkeys(c.get("protocol") for c in claims))
    counts: dict = {}
    order = []
    for position, c in enumerate(claims):
        within = counts.get(c.get("protocol"), 0)
        counts[c.get("protocol")] = within + 1
        order.append((within, protocols.index(c.get("protocol")), position))
    for *_, position in sorted(order):
        c = claims[position]
        cell = f"| {c.get('protocol', '-')} " if by_protocol else ""
        lines.append(f"{cell}| {c['claim']} | {c['regime']} | {rate(c['rate_a'])} | {rate(c['rate_b'])} | "
                     f"{paper(c['paper_a'])} / {paper(c['paper_b'])} | {100 * c['difference']:+.1f} pts | "
                     f"{c['a_only']} / {c['b_only']} of {c['pairs']} | {format_p(c['p_value'])} | {c['verdict']} |")
    return lines


def _markdown(ctx, judged: list[dict], perception: str) -> str:
    lines = [f"# Study `{ctx.name}`", ""]
    lines.append(f"{len(ctx.members)} members, one store; heatmaps: {perception}. Each member is one run of the pipeline:")
    lines.append("")
    for m in ctx.members:
        lines.append(f"- `{m}`: `{' '.join(ctx.overrides[m]) or '(defaults)'}`")
    multiple = len(judged) > 1
    if multiple:
        lines += ["", "Every flight is judged under each protocol (`docs/evaluation.md`): "
                  + ", ".join(f"`{j['protocol']}`" for j in judged) + ". The flights are the same; only the rule "
                  "that judges them differs, so a protocol's numbers are paired with another's start for start."]
    for j in judged:
        level = "##"
        if multiple:
            lines += ["", f"## Protocol `{j['protocol']}`"]
            level = "###"
        lines += _protocol_markdown(ctx, j, level)
    return "\n".join(lines)


def _protocol_markdown(ctx, judged: dict, level: str) -> list[str]:
    rows, comparisons, claims = judged["rows"], judged["comparisons"], judged["claims"]
    lines = ["", f"{level} Success per variant", "",
             "Per member: successes / flights. Pooled: all flights with a Wilson 95 % interval. Mean over members: "
             "a bootstrap 95 % interval that resamples flights within each member.", ""]
    header = ["policy", "regime", *ctx.members, "pooled % [95 % CI]", "mean over members % [95 % CI]"]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "---|" * len(header))
    for r in rows:
        cells = [r["policy"], r["regime"]]
        for m in ctx.members:
            k = r["per_member"].get(m)
            cells.append(f"{k[0]}/{k[1]}" if k else "-")
        cells.append(f"{_pct(r['pooled'])} [{_pct(r['pooled_ci'][0])}, {_pct(r['pooled_ci'][1])}]")
        cells.append(f"{_pct(r['mean'])} [{_pct(r['mean_ci'][0])}, {_pct(r['mean_ci'][1])}]")
        lines.append("| " + " | ".join(cells) + " |")
    if claims:
        lines += ["", f"{level} The paper's claims", "",
                  "Each claim is a paired comparison below; it is reproduced only where A is ahead with p < 0.05 "
                  "and in a majority of members. Pooled rates with Wilson 95 % intervals; the paper's rates where "
                  "it reports them (Tables 1 and 3; for `hard_heldout` the paper's hard-branch figure, flown there "
                  "on the selection starts).", ""]
        lines += claims_markdown(claims)
    lines += ["", f"{level} Paired comparisons", "",
              "Exact McNemar test on the starts both variants flew (pairs within a member). A-only / B-only are the "
              "discordant pairs. A claim is made only when p < 0.05 and A leads in a majority of members.", "",
              "| A | B | regime | pairs | A-only | B-only | paired difference (pts) | p | members ahead / behind |",
              "|---|---|---|---|---|---|---|---|---|"]
    for c in comparisons:
        lines.append(f"| {c['a']} | {c['b']} | {c['regime']} | {c['pairs']} | {c['a_only']} | {c['b_only']} | "
                     f"{100 * c['difference']:+.1f} | {format_p(c['p_value'])} | "
                     f"{c['seeds_ahead']} / {c['seeds_behind']} of {c['seeds']} |")
    lines += ["", f"{level} What the tests allow us to say", ""]
    lines += [f"- {c['sentence']}" for c in comparisons] or ["- (no comparisons configured)"]
    lines += ["", f"![success by member]({judged['figure']})", ""]
    return lines


def _figure(path, rows, members) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(rows) + 2.0), 3.6), dpi=110)
    x = np.arange(len(rows))
    for i, r in enumerate(rows):
        low, high = r["pooled_ci"]
        ax.bar(i, 100 * r["pooled"], color="#9ecae1", width=0.7)
        ax.errorbar(i, 100 * r["pooled"], yerr=[[100 * (r["pooled"] - low)], [100 * (high - r["pooled"])]],
                    color="#08519c", capsize=3, lw=1)
        for j, m in enumerate(members):
            k = r["per_member"].get(m)
            if k and k[1]:
                ax.plot(i - 0.2 + 0.4 * j / max(1, len(members) - 1), 100 * k[0] / k[1], "o", ms=3.5,
                        color=plt.cm.tab10(j % 10), label=m if i == 0 else None)
    ax.set_xticks(x, [f"{r['policy']}\n{r['regime']}" for r in rows], fontsize=7)
    ax.set_ylabel("success %")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7, title="member", title_fontsize=7, loc="upper left")
    ax.set_title("success per variant: pooled (bar, Wilson 95 %) and per member (dots)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
