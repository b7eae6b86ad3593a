"""report.md: the tables as Markdown, each followed by the artifact hashes it came from, and a
"Differences from the paper" section computed from the numbers (no prose about results is
written by hand: every comparative statement is derived from this run's values).

Rates are shown as percentages with their Wilson 95% interval in brackets; "n/a" marks a
variant, regime or object that this run did not evaluate.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import PurePosixPath, PureWindowsPath

from singer.report import tables as T
from singer.report.tables import PaperValue, Rate, TableRow

NA = "n/a"
# Two values closer than this (in percentage points, or cm for distances) read as equal.
_EQUAL_POINTS = 0.05


# ---------------------------------------------------------------------------------------
# Cell formatting
# ---------------------------------------------------------------------------------------

def format_percent(value: float | None, digits: int = 1) -> str:
    """0.367 -> '36.7%'; None -> 'n/a'."""
    return NA if value is None else f"{100.0 * value:.{digits}f}%"


def format_rate(rate: Rate, *, ci: bool = True) -> str:
    """'36.7% [29.4, 44.6]' (Wilson 95%); 'n/a' when there are no runs."""
    if rate.rate is None:
        return NA
    if not ci:
        return format_percent(rate.rate)
    low, high = rate.ci95
    return f"{format_percent(rate.rate)} [{100 * low:.1f}, {100 * high:.1f}]"


def format_distance(metres: float | None) -> str:
    return NA if metres is None else f"{metres:.2f} m"


def format_paper(value: PaperValue | None, kind: str = "rate") -> str:
    """The paper's value, '~' marking the ones it gives only approximately."""
    if value is None:
        return NA
    text = format_percent(value.value) if kind == "rate" else format_distance(value.value)
    return ("~" + text) if value.approx else text


def _escape(cell) -> str:
    return str(cell).replace("|", "\\|").replace("\n", " ")


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence]) -> str:
    """A GitHub-flavoured Markdown table; '|' inside cells is escaped."""
    if not headers:
        raise ValueError("markdown_table needs at least one header")
    for i, row in enumerate(rows):
        if len(row) != len(headers):
            raise ValueError(f"row {i} has {len(row)} cells for {len(headers)} headers")
    lines = ["| " + " | ".join(_escape(h) for h in headers) + " |",
             "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(_escape(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _key_cell(name: str, value: str) -> str:
    if name == "policy":
        label = T.policy_label(value)
        return f"{label} (`{value}`)" if label != value else f"`{value}`"
    return value


# ---------------------------------------------------------------------------------------
# Comparisons with the paper
# ---------------------------------------------------------------------------------------

def _oracle_share_text(gap: dict) -> str:
    """The share of the learned backend's failures the oracle removes, or why there is none."""
    share = gap["failure_share_removed"]
    if share is None:
        return ""
    if gap["difference"] < 0:
        return ("; the oracle removes none of the failures and does worse, so this gap bounds nothing about "
                "perception (a policy trained on other heatmaps meets a distribution shift in the oracle's)")
    return f", i.e. the oracle removes {format_percent(share)} of the learned backend's failures"


def _signed_points(delta: float) -> str:
    return f"{100 * delta:+.1f} pts"


def compare_cell(row: TableRow) -> str:
    """The 'compared with the paper' cell: our value minus the paper's, per metric."""
    parts = []
    s = row.summary
    for metric, ours in (("success", s.success.rate), ("collision", s.collision.rate)):
        paper = row.paper.get(metric)
        if paper is None:
            continue
        parts.append(f"{metric} {NA}" if ours is None else f"{metric} {_signed_points(ours - paper.value)}")
    paper = row.paper.get("goal_distance_m")
    if paper is not None:
        ours = s.mean_final_distance_m
        parts.append(f"distance {NA}" if ours is None else f"distance {ours - paper.value:+.2f} m")
    return "; ".join(parts) if parts else "no paper value"


def _direction(ours: float, paper: float, unit: str, scale: float, digits: int) -> str:
    delta = (ours - paper) * scale
    if abs(delta) < _EQUAL_POINTS:
        return "equal to the paper's"
    word = "higher" if delta > 0 else "lower"
    return f"{word} by {abs(delta):.{digits}f} {unit}"


def rate_difference(what: str, ours: Rate, paper: PaperValue | None) -> str:
    """One computed sentence: our rate against the paper's, with interval coverage."""
    if paper is None:
        return f"{what}: the paper gives no value."
    paper_text = format_paper(paper)
    if ours.rate is None:
        return f"{what}: not measured in this run (no episodes); paper {paper_text} ({paper.where})."
    low, high = ours.ci95
    inside = "inside" if low <= paper.value <= high else "outside"
    return (f"{what}: ours {format_rate(ours)} (n={ours.runs}) vs paper {paper_text} "
            f"({paper.where}): {_direction(ours.rate, paper.value, 'points', 100.0, 1)}; "
            f"the paper's value lies {inside} our 95% interval.")


def distance_difference(what: str, ours: float | None, runs: int, paper: PaperValue | None) -> str:
    if paper is None:
        return f"{what}: the paper gives no value."
    if ours is None:
        return f"{what}: not measured in this run (no episodes); paper {format_paper(paper, 'distance')}."
    return (f"{what}: ours {format_distance(ours)} (n={runs}) vs paper "
            f"{format_paper(paper, 'distance')} ({paper.where}): "
            f"{_direction(ours, paper.value, 'm', 1.0, 2)}.")


def _overlap(a: Rate, b: Rate) -> bool:
    (a0, a1), (b0, b1) = a.ci95, b.ci95
    return a0 <= b1 and b0 <= a1


def claim_check(claim: str, before_name: str, before: Rate, after_name: str, after: Rate,
                paper_before: PaperValue, paper_after: PaperValue, expect: str) -> str:
    """Does the paper's direction of change (expect 'higher' or 'lower') hold in this run?"""
    paper_delta = paper_after.value - paper_before.value
    head = (f"{claim} (paper: {before_name} {format_paper(paper_before)} -> {after_name} "
            f"{format_paper(paper_after)}, {_signed_points(paper_delta)})")
    if before.rate is None or after.rate is None:
        missing = before_name if before.rate is None else after_name
        return f"{head}: not measured in this run (no episodes for {missing})."
    delta = after.rate - before.rate
    if abs(100 * delta) < _EQUAL_POINTS:
        verdict = "does not hold (no change)"
    else:
        holds = delta > 0 if expect == "higher" else delta < 0
        verdict = "holds" if holds else "does not hold (opposite direction)"
    resolution = ("the two 95% intervals overlap, so this sample does not resolve the difference"
                  if _overlap(before, after) else "the two 95% intervals do not overlap")
    return (f"{head}: ours {format_percent(before.rate)} (n={before.runs}) -> "
            f"{format_percent(after.rate)} (n={after.runs}), {_signed_points(delta)}; "
            f"the paper's direction {verdict}; {resolution}.")


# ---------------------------------------------------------------------------------------
# Tables as Markdown
# ---------------------------------------------------------------------------------------

_METRIC_HEADERS = ("Success [95% CI]", "Collision [95% CI]", "Goal distance", "Runs")


def metrics_table(rows: Sequence[TableRow], *, distance: bool = True) -> str:
    """Keys, our success / collision (with CI), mean final distance and runs; then the
    paper's values for the metrics it reports in these rows, and the comparison column."""
    if not rows:
        return markdown_table(["Rows"], [[f"{NA} (nothing to tabulate in this run)"]])
    key_names = list(rows[0].keys)
    paper_metrics = [m for m in ("success", "collision", "goal_distance_m")
                     if any(m in r.paper for r in rows)]
    paper_runs = any(r.paper_runs is not None for r in rows)
    headers = [k.capitalize() for k in key_names] + ["Success [95% CI]", "Collision [95% CI]"]
    headers += ["Goal distance"] if distance else []
    headers += ["Runs"]
    paper_titles = {"success": "Paper success", "collision": "Paper collision",
                    "goal_distance_m": "Paper goal distance"}
    headers += [paper_titles[m] for m in paper_metrics]
    headers += ["Paper runs"] if paper_runs else []
    headers += ["Compared with the paper"] if paper_metrics else []
    body = []
    for r in rows:
        s = r.summary
        cells = [_key_cell(k, r.keys[k]) for k in key_names]
        cells += [format_rate(s.success), format_rate(s.collision)]
        cells += [format_distance(s.mean_final_distance_m)] if distance else []
        cells += [str(s.runs) if s.runs else f"0 ({NA})"]
        cells += [format_paper(r.paper.get(m), "distance" if m == "goal_distance_m" else "rate")
                  for m in paper_metrics]
        cells += [str(r.paper_runs) if r.paper_runs is not None else NA] if paper_runs else []
        cells += [compare_cell(r)] if paper_metrics else []
        body.append(cells)
    table = markdown_table(headers, body)
    if not paper_metrics:
        table += "\n\nThe paper reports no numbers for this table."
    return table


def outcome_table(rows: Sequence[TableRow]) -> str:
    """Outcome counts (and shares) per variant."""
    headers = ["Policy"] + [o.replace("_", " ").capitalize() for o in T.OUTCOMES] + ["Runs"]
    body = []
    for r in rows:
        s = r.summary
        cells = [_key_cell("policy", r.keys["policy"])]
        for o in T.OUTCOMES:
            cells.append(f"{s.outcomes[o]} ({format_percent(s.outcome_rate(o).rate)})" if s.runs else NA)
        cells.append(str(s.runs) if s.runs else f"0 ({NA})")
        body.append(cells)
    return markdown_table(headers, body)


# ---------------------------------------------------------------------------------------
# Sources and sections
# ---------------------------------------------------------------------------------------

def _check_sources(sources: Mapping[str, str]) -> dict[str, str]:
    if not isinstance(sources, Mapping):
        raise TypeError(f"sources must be a dict of artifact name -> sha256, got {type(sources).__name__}")
    for name, digest in sources.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"source names must be non-empty strings, got {name!r}")
        if not isinstance(digest, str) or not digest.strip():
            raise ValueError(f"source {name!r} has no hash ({digest!r})")
    return dict(sources)


def sources_for(sources: Mapping[str, str], uses: Sequence[str]) -> dict[str, str]:
    """The sources whose name contains one of `uses` as a word ("episodes" matches
    "episodes.parquet" and "evaluate.episodes"), in sorted order."""
    wanted = set(uses)
    return {name: sources[name] for name in sorted(sources)
            if wanted & set(re.split(r"[^0-9A-Za-z_]+", name))}


def sources_note(sources: Mapping[str, str], uses: Sequence[str]) -> str:
    """The line under a table naming the artifact hashes it was computed from."""
    matched = sources_for(sources, uses)
    if matched:
        items = ", ".join(f"{name} `{digest}`" for name, digest in matched.items())
        return f"*Computed from:* {items}."
    if sources:
        items = ", ".join(f"{name} `{sources[name]}`" for name in sorted(sources))
        return (f"*Computed from:* {', '.join(uses)} (no source of that name was given; "
                f"all run inputs: {items}).")
    return f"*Computed from:* {', '.join(uses)} (no artifact hashes were given)."


@dataclass(frozen=True)
class Section:
    """A report section: heading text and Markdown body."""

    title: str
    body: str


def render_report(title: str, sections: Sequence[Section], *, intro: str = "") -> str:
    """The whole document: '# title', an optional intro, then '## ' per section."""
    parts = [f"# {title}", ""]
    if intro:
        parts += [intro.strip(), ""]
    for section in sections:
        parts += [f"## {section.title}", "", section.body.strip(), ""]
    return "\n".join(parts).rstrip() + "\n"


def table_section(title: str, caption: str, table_md: str, sources: Mapping[str, str],
                  uses: Sequence[str], extra: str = "") -> Section:
    # The hashes come last so they follow every table of the section (Table 3 has two).
    body = [caption, "", table_md]
    if extra:
        body += ["", extra]
    body += ["", sources_note(sources, uses)]
    return Section(title, "\n".join(body))


# ---------------------------------------------------------------------------------------
# The whole report
# ---------------------------------------------------------------------------------------

FIGURE_ORDER = ("outcomes", "dagger_curve", "trajectories", "heatmaps", "failures", "bc_loss")
FIGURE_CAPTIONS = {
    "outcomes": "Outcome breakdown per variant (seen regime): success above the axis; "
                "collisions, target out of sight and timeouts below it, hatched (cf. the paper's Fig. 4).",
    "dagger_curve": "DAgger validation success (solid) and collision (dotted) per round; "
                    "the star marks the round the rollback chose (cf. the paper's Fig. 5).",
    "trajectories": "Top-down trajectories over the scene's occupancy, coloured by outcome; "
                    "stars mark the targets.",
    "heatmaps": "Heatmap and centroid examples: RGB frame | turbo heatmap with its 75th-percentile "
                "contour and the centroid (b, e) with a disc of the apparent size s (cf. Fig. 3).",
    "failures": "Failure examples: top-down paths of failed episodes and their final frames (cf. Fig. 6).",
    "bc_loss": "Behavioural-cloning train (solid) and validation (dashed) loss per epoch.",
}


def _check_figures(figures: Mapping[str, str]) -> list[tuple[str, str]]:
    if not isinstance(figures, Mapping):
        raise TypeError(f"figures must be a dict of name -> relative PNG path, got {type(figures).__name__}")
    for name, rel in figures.items():
        rel = str(rel)
        if PurePosixPath(rel).is_absolute() or PureWindowsPath(rel).is_absolute():
            raise ValueError(f"figure {name!r} path {rel!r} is absolute; the report is copied to "
                             "reports/latest/, so figure paths must be relative to report.md")
        if ".." in PurePosixPath(rel).parts:
            raise ValueError(f"figure {name!r} path {rel!r} leaves the report's folder")
    order = [n for n in FIGURE_ORDER if n in figures] + sorted(set(figures) - set(FIGURE_ORDER))
    return [(n, str(figures[n])) for n in order]


def figures_section(figures: Mapping[str, str]) -> Section:
    items = _check_figures(figures)
    if not items:
        return Section("Figures", f"{NA}: no figures were rendered for this run.")
    body = []
    for name, rel in items:
        caption = FIGURE_CAPTIONS.get(name, name)
        body += [f"![{name}]({rel})", "", f"*Figure ({name}):* {caption}", ""]
    return Section("Figures", "\n".join(body))


def _heldout_text(rows: list[dict], baseline: str, perception: str | None) -> str:
    """Table 3 on fresh starts of the hard branches, and the selection bias it measures: the
    selection set holds exactly the starts where the baseline failed, so the baseline's
    success there is near 0 by construction and any other policy gains from chance alone."""
    if not any(r.get("regime") == "hard_heldout" for r in rows):
        return ""
    table = metrics_table(T.table3_hard(rows, baseline=baseline, perception=perception, regime="hard_heldout"))
    lines = ["On held-out starts of the same hard branches (fresh perturbations, identities the selection "
             "never flew):", "", table, ""]
    for policy in (baseline,) + T.IQL_POLICIES:
        sel = _rate_of(rows, policy=policy, regime="hard", perception=perception)
        held = _rate_of(rows, policy=policy, regime="hard_heldout", perception=perception)
        if sel.rate is None or held.rate is None:
            continue
        lines.append(f"- `{policy}`: {100 * sel.rate:.1f} % on the selection starts, {100 * held.rate:.1f} % held out "
                     f"({_signed_points(held.rate - sel.rate)} when the starts are fresh).")
    lines.append("")
    lines.append("The baseline's gap between the two is the selection bias; IQL's comparison with DAgger is fair "
                 "on the held-out starts only. Paired tests over seeds: `make study`.")
    return "\n".join(lines) + "\n\n"


def _rate_of(rows: list[dict], **conditions) -> Rate:
    return T.summarize(T._select(rows, **conditions)).success


def _summary_of(rows: list[dict], **conditions) -> T.Summary:
    return T.summarize(T._select(rows, **conditions))


def _find_variant(summaries: Sequence[dict], word: str) -> dict | None:
    for s in summaries:
        if word in re.split(r"[^0-9A-Za-z_]+", str(s["variant"])):
            return s
    return None


def differences_from_paper(episodes, rounds=None, *, best_policy: str,
                           perception: str | None = None,
                           iql_baseline: str = T.IQL_BASELINE) -> list[str]:
    """Computed statements comparing each headline number of this run with the paper's."""
    rows = T.load_episodes(episodes)
    perception = perception if perception is not None else T.evaluation_perception(rows)
    lines: list[str] = []

    for row in T.table1_seen(rows, perception=perception):
        name = f"Table 1, {T.policy_label(row.keys['policy'])}"
        s = row.summary
        lines.append(rate_difference(f"{name}, success", s.success, row.paper.get("success")))
        lines.append(rate_difference(f"{name}, collision", s.collision, row.paper.get("collision")))
        lines.append(distance_difference(f"{name}, goal distance", s.mean_final_distance_m,
                                         s.runs, row.paper.get("goal_distance_m")))

    for row in T.table2_per_object(rows, best_policy, perception=perception):
        if row.paper:
            name = f"Table 2, {T.policy_label(best_policy)}, {row.keys['object']}"
            lines.append(rate_difference(f"{name}, success", row.summary.success, row.paper.get("success")))
            lines.append(rate_difference(f"{name}, collision", row.summary.collision,
                                         row.paper.get("collision")))

    for row in T.table3_hard(rows, baseline=iql_baseline, perception=perception):
        name = f"Table 3 (hard branches), {T.policy_label(row.keys['policy'])}"
        lines.append(rate_difference(f"{name}, success", row.summary.success, row.paper.get("success")))
        lines.append(rate_difference(f"{name}, collision", row.summary.collision, row.paper.get("collision")))

    for row in T.table3_unseen(rows, baseline=iql_baseline, perception=perception):
        if row.paper:
            name = f"Unseen launches, {T.policy_label(row.keys['policy'])}, all objects"
            lines.append(rate_difference(f"{name}, success", row.summary.success, row.paper.get("success")))

    seen = dict(regime="seen", perception=perception)
    p1 = T.PAPER_TABLE1
    claims = [
        ("Centroid conditioning raises BC success", "bc@plain", "bc@centroid", "success", "higher", seen),
        ("DAgger raises pre-centroid success", "bc@plain", "dagger@plain", "success", "higher", seen),
        ("DAgger raises centroid success", "bc@centroid", "dagger@centroid", "success", "higher", seen),
        ("DAgger lowers centroid collisions", "bc@centroid", "dagger@centroid", "collision", "lower", seen),
    ]
    for claim, a, b, metric, expect, cond in claims:
        sa, sb = _summary_of(rows, policy=a, **cond), _summary_of(rows, policy=b, **cond)
        ra, rb = (sa.success, sb.success) if metric == "success" else (sa.collision, sb.collision)
        lines.append(claim_check(claim, a, ra, b, rb, p1[a][metric], p1[b][metric], expect))
    hard = dict(regime="hard", perception=perception)
    for iql in T.IQL_POLICIES:
        lines.append(claim_check(
            f"{T.policy_label(iql)} raises success on the hard branches", iql_baseline,
            _rate_of(rows, policy=iql_baseline, **hard), iql, _rate_of(rows, policy=iql, **hard),
            T.PAPER_TABLE3_HARD[T.IQL_BASELINE]["success"], T.PAPER_TABLE3_HARD[iql]["success"], "higher"))
    unseen = dict(regime="unseen", perception=perception)
    lines.append(claim_check(
        "IQL (full actor) lowers success on the unseen launches", iql_baseline,
        _rate_of(rows, policy=iql_baseline, **unseen), "iql@full", _rate_of(rows, policy="iql@full", **unseen),
        T.PAPER_UNSEEN[T.IQL_BASELINE]["success"], T.PAPER_UNSEEN["iql@full"]["success"], "lower"))

    summaries = T.dagger_summary(rounds) if rounds is not None else []
    centroid = _find_variant(summaries, "centroid")
    paper_curve = (f"paper: peak {format_paper(T.PAPER_DAGGER_PEAK)} at round {T.PAPER_DAGGER_PEAK_ROUND}, "
                   f"declining toward {format_paper(T.PAPER_DAGGER_FINAL)} ({T.PAPER_DAGGER_PEAK.where})")
    if centroid is None:
        lines.append(f"DAgger validation curve, centroid variant ({paper_curve}): not measured in this run.")
    else:
        declines = centroid["last_val_success"] < centroid["peak_val_success"]
        lines.append(
            f"DAgger validation curve, variant {centroid['variant']} ({paper_curve}): ours peaks at "
            f"{format_percent(centroid['peak_val_success'])} in round {centroid['peak_round']} "
            f"({_direction(centroid['peak_val_success'], T.PAPER_DAGGER_PEAK.value, 'points', 100.0, 1)}), "
            f"ends at {format_percent(centroid['last_val_success'])} in round {centroid['last_round']} "
            f"after {centroid['rounds']} rounds; the late decline the paper reports "
            f"{'is present' if declines else 'is absent'}; the rollback chose round "
            f"{centroid['chosen_round'] if centroid['chosen_round'] is not None else NA}.")

    for regime in ("seen", "unseen"):
        gap = T.perception_gap(rows, best_policy, regime, learned=perception)
        if gap is None:
            lines.append(f"Learned vs oracle heatmaps, {T.policy_label(best_policy)}, {regime} (the paper "
                         "attributes most remaining failures to perception, without a number): "
                         "not measured in this run.")
            continue
        share_text = _oracle_share_text(gap)
        lines.append(
            f"Learned vs oracle heatmaps, {T.policy_label(best_policy)}, {regime} (the paper attributes most "
            f"remaining failures to perception, without a number): success "
            f"{format_percent(gap['learned'].rate)} (n={gap['learned'].runs}) with the learned heatmaps vs "
            f"{format_percent(gap['oracle'].rate)} (n={gap['oracle'].runs}) with the oracle, "
            f"{_signed_points(gap['difference'])}{share_text}.")

    scale = []
    for regime, paper_runs, per in (("seen", T.PAPER_TABLE1_RUNS, "50 per object"),
                                    ("unseen", 33, "11 per object"),
                                    ("hard", T.PAPER_TABLE3_RUNS, "the 17 hard branches")):
        n = _summary_of(rows, policy=best_policy, regime=regime, perception=perception).runs
        scale.append(f"{regime} {n} (paper {paper_runs}, {per})")
    lines.append(f"Sample size, {T.policy_label(best_policy)} episodes per regime: " + "; ".join(scale) + ".")
    return lines


def _per_protocol(judged: Sequence[T.Judgement], rows: list[dict], render) -> str:
    """`render(rows)` once per protocol, each under its name (the episodes' own rows when the
    run judged under none)."""
    if not judged:
        return render(rows)
    return "\n\n".join(f"**Judged by `{j.name}`**:\n\n{render(j.rows)}" for j in judged)


# The (policies, regime) cells the protocols are compared on: the paper tables' rows.
_COMPARED = ((T.TABLE1_POLICIES, "seen"), ((T.IQL_BASELINE,) + T.IQL_POLICIES, "hard"),
             ((T.IQL_BASELINE,) + T.IQL_POLICIES, "hard_heldout"), (T.ALL_POLICIES, "unseen"))


def protocols_section(judged: Sequence[T.Judgement], perception: str | None) -> Section:
    """Each protocol's rules, and every paper-table cell judged by each side by side, with the
    flights whose success two protocols judge differently."""
    lines = ["Every flight is judged after it flew, under each protocol of `evaluate.protocol` "
             "(`singer.learn.protocols`); the first is this report's headline: the sections after Table 3 and "
             "the differences from the paper use it. Tables 1-3 show each protocol.", ""]
    for j in judged:
        undecided = f" {j.inexact} flights were cut before its horizon (not exact)." if j.inexact else ""
        lines.append(f"- `{j.name}`: {j.rules}{undecided}")
    first = judged[0]
    headers = ["Policy", "Regime", "Flights"]
    for j in judged:
        headers += [f"Success ({j.name})", f"Collision ({j.name})"]
    headers += [f"Judged differently ({first.name} vs {j.name})" for j in judged[1:]]
    body = []
    for policies, regime in _COMPARED:
        for policy in policies:
            views = [T._select(j.rows, policy=policy, regime=regime, perception=perception) for j in judged]
            if not views[0]:
                continue
            cells = [_key_cell("policy", policy), regime, str(len(views[0]))]
            for view in views:
                s = T.summarize(view)
                cells += [format_rate(s.success), format_rate(s.collision)]
            cells += [str(sum(a["success"] != b["success"] for a, b in zip(views[0], v))) for v in views[1:]]
            body.append(cells)
    lines += ["", markdown_table(headers, body) if body else f"{NA}: no paper-table flights in this run."]
    return Section("Evaluation protocols", "\n".join(lines))


def _run_summary(rows: list[dict], rounds, curves, sources: Mapping[str, str], notes: Sequence[str],
                 perception: str | None, best_policy: str) -> Section:
    body = [f"Best policy: {_key_cell('policy', best_policy)}. Evaluation heatmaps: "
            f"`{perception if perception is not None else NA}`; oracle: `{T.ORACLE_PERCEPTION}`.", ""]
    counts = T.episode_counts(rows)
    body.append("Episodes evaluated:")
    body.append("")
    body.append(markdown_table(["Policy", "Regime", "Perception", "Episodes"],
                               [[_key_cell("policy", c["policy"]), c["regime"], c["perception"], c["episodes"]]
                                for c in counts])
                if counts else f"{NA}: this run has no evaluation episodes.")
    body += ["", sources_note(sources, ["episodes"]), ""]

    dagger = T.dagger_summary(rounds) if rounds is not None else []
    body.append("DAgger rounds:")
    body.append("")
    body.append(markdown_table(
        ["Variant", "Rounds", "Chosen round", "Val. success (chosen)", "Val. collision (chosen)",
         "Peak (round)", "Last (round)", "Samples"],
        [[d["variant"], d["rounds"], NA if d["chosen_round"] is None else d["chosen_round"],
          format_percent(d["chosen_val_success"]), format_percent(d["chosen_val_collision"]),
          f"{format_percent(d['peak_val_success'])} ({d['peak_round']})",
          f"{format_percent(d['last_val_success'])} ({d['last_round']})", d["samples"]]
         for d in dagger]) if dagger else f"{NA}: this run has no DAgger rounds.")
    body += ["", sources_note(sources, ["rounds"]), ""]

    bc = T.bc_summary(curves) if curves is not None else []
    body.append("Behavioural cloning:")
    body.append("")
    body.append(markdown_table(
        ["Variant", "Phase", "Epochs", "Final train loss", "Final val. loss", "Best val. loss (epoch)"],
        [[b["variant"], b["phase"], b["epochs"], f"{b['final_train_loss']:.4g}", f"{b['final_val_loss']:.4g}",
          f"{b['best_val_loss']:.4g} ({b['best_epoch']})"] for b in bc]) if bc
        else f"{NA}: this run has no BC curves.")
    body += ["", sources_note(sources, ["curves"]), ""]

    if notes:
        body += ["Notes:", ""] + [f"- {n}" for n in notes] + [""]
    body.append("Artifacts:")
    body.append("")
    body.append(markdown_table(["Artifact", "sha256"], [[n, f"`{sources[n]}`"] for n in sorted(sources)])
                if sources else f"{NA}: no artifact hashes were given.")
    return Section("Run summary", "\n".join(body))


def build_report(*, episodes, rounds, curves, sources: Mapping[str, str], figures: Mapping[str, str],
                 best_policy: str, notes: Sequence[str] = (), perception: str | None = None,
                 iql_baseline: str = T.IQL_BASELINE, protocols: Sequence[T.Judgement] = (),
                 title: str = "SINGER reproduction: results of this run") -> str:
    """The whole report.md text from one run's tables.

    episodes / rounds / curves: pyarrow Tables or lists of dicts (rounds or curves may be
    None or empty for a run without them); sources: artifact name -> sha256, cited under
    each table by name ("episodes", "rounds", "curves" as a word in the name); figures:
    name -> PNG path relative to report.md; best_policy: the policy of Table 2 and the
    learned-vs-oracle table; notes: free lines the caller adds to the run summary; protocols:
    the episodes as each evaluation protocol judged them (`episodes` being the first's), for
    Tables 1-3 per protocol and the section comparing them.
    """
    if not isinstance(best_policy, str) or not best_policy:
        raise ValueError(f"best_policy must be a policy name such as 'dagger@centroid', got {best_policy!r}")
    if isinstance(notes, str):
        raise TypeError("notes must be a list of strings, not one string")
    sources = _check_sources(sources)
    rows = T.load_episodes(episodes)
    perception = perception if perception is not None else T.evaluation_perception(rows)
    round_rows = T.load_rounds(rounds)
    curve_rows = T.load_curves(curves)
    ep = ["episodes"]
    judged = [replace(j, rows=T.load_episodes(j.rows)) for j in protocols]

    sections = [_run_summary(rows, round_rows, curve_rows, sources, notes, perception, best_policy)]
    if judged:
        sections.append(protocols_section(judged, perception))
    sections.append(table_section(
        "Table 1: BC and DAgger variants, seen regime",
        "Success, collision and mean final goal distance per variant on the seen (training-branch) "
        "starts; brackets are Wilson 95% intervals.",
        _per_protocol(judged, rows, lambda r: metrics_table(T.table1_seen(r, perception=perception))), sources, ep))
    sections.append(table_section(
        f"Table 2: per-object performance of {T.policy_label(best_policy)}",
        f"Seen regime, policy `{best_policy}`.",
        _per_protocol(judged, rows, lambda r: metrics_table(T.table2_per_object(r, best_policy,
                                                                                perception=perception))),
        sources, ep))
    sections.append(table_section(
        "Table 3: offline IQL vs the DAgger baseline on the hard branches",
        f"The hard branches are those where `{iql_baseline}` failed during failure collection.",
        _per_protocol(judged, rows, lambda r: (
            metrics_table(T.table3_hard(r, baseline=iql_baseline, perception=perception)) + "\n\n"
            + _heldout_text(r, iql_baseline, perception) + "On the unseen launches (all objects):\n\n"
            + metrics_table(T.table3_unseen(r, baseline=iql_baseline, perception=perception)))), sources, ep))
    sections.append(table_section(
        "Unseen launches per variant and object",
        "New start poses, not used in training; each variant's last row pools its objects.",
        metrics_table(T.unseen_table(rows, perception=perception)), sources, ep))
    gaps = []
    for regime in ("seen", "unseen"):
        gap = T.perception_gap(rows, best_policy, regime, learned=perception)
        if gap is not None:
            gaps.append(f"- {regime}: oracle minus learned success {_signed_points(gap['difference'])}"
                        + _oracle_share_text(gap))
    sections.append(table_section(
        f"Learned vs oracle heatmaps for {T.policy_label(best_policy)}",
        f"The same policy flown with the learned segmenter's heatmaps and with the oracle "
        f"(`{T.ORACLE_PERCEPTION}`) heatmaps rendered from the scene's labels. Where the oracle does "
        "better, the difference bounds how much of the remaining failure is perception; where it does "
        "worse, its maps are a distribution shift for a policy trained on other heatmaps, and the check "
        "says nothing about perception.",
        metrics_table(T.perception_table(rows, best_policy, learned=perception)), sources, ep,
        extra="\n".join(gaps)))
    sections.append(table_section(
        "Outcome breakdown per variant (seen regime)",
        "Episode counts by outcome (share of the variant's runs).",
        outcome_table(T.outcome_breakdown(rows, perception=perception)), sources, ep))
    sections.append(figures_section(figures))
    diffs = differences_from_paper(rows, round_rows, best_policy=best_policy, perception=perception,
                                   iql_baseline=iql_baseline)
    sections.append(Section(
        "Differences from the paper",
        "Each statement is computed from this run's episodes and rounds against the paper's "
        "reported value" + (f", the episodes judged by `{judged[0].name}`" if judged else "") + ". The paper "
        "evaluated its own Gaussian-splatting scenes with CLIPSeg heatmaps; nothing here is tuned to match it.\n\n" + "\n".join(f"- {d}" for d in diffs)
        + "\n\n" + sources_note(sources, ["episodes", "rounds"])))
    return render_report(title, sections)


__all__ = [
    "NA", "Section", "build_report", "claim_check", "compare_cell", "differences_from_paper",
    "distance_difference", "figures_section", "format_distance", "format_paper", "format_percent",
    "format_rate", "markdown_table", "metrics_table", "outcome_table", "rate_difference",
    "protocols_section", "render_report", "sources_for", "sources_note", "table_section",
]
