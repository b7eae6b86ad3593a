import re

import pytest
from report_testdata import SPEC, make_episodes

from singer.report import markdown as M
from singer.report import tables as T

FIGURES = {"outcomes": "figures/outcomes.png", "dagger_curve": "figures/dagger_curve.png"}


def sections(md):
    """'## title' -> body."""
    parts = re.split(r"^## ", md, flags=re.M)[1:]
    return {p.split("\n", 1)[0]: p.split("\n", 1)[1] for p in parts}


def table_lines(body, needle):
    return [line for line in body.splitlines() if line.startswith("|") and needle in line]


def build(episodes, rounds, curves, sources, **kw):
    args = dict(episodes=episodes, rounds=rounds, curves=curves, sources=sources, figures=FIGURES,
                best_policy="dagger@centroid", notes=["profile tiny", "measured on 2 cores"])
    args.update(kw)
    return M.build_report(**args)


def test_report_has_every_table_and_its_hashes(episodes, rounds, curves, sources):
    md = build(episodes, rounds, curves, sources)
    s = sections(md)
    titles = list(s)
    for prefix in ("Run summary", "Table 1", "Table 2", "Table 3", "Unseen launches",
                   "Learned vs oracle", "Outcome breakdown", "Figures", "Differences from the paper"):
        assert any(t.startswith(prefix) for t in titles), prefix
    for title, body in s.items():
        if title.startswith(("Table", "Unseen", "Learned", "Outcome")):
            assert "*Computed from:* episodes.parquet `" + "a" * 64 + "`" in body, title
            assert "b" * 64 not in body, title  # a table cites only what it was computed from
    assert "rounds.parquet `" + "b" * 64 in s["Run summary"]
    assert "curves.parquet `" + "c" * 64 in s["Run summary"]
    assert "- profile tiny" in s["Run summary"]


def test_table1_cells_are_the_hand_computed_rates(episodes, rounds, curves, sources):
    body = sections(build(episodes, rounds, curves, sources))
    t1 = next(v for k, v in body.items() if k.startswith("Table 1"))
    (bc,) = table_lines(t1, "`bc@plain`")
    # 2/5 success with Wilson [11.8, 76.9]; 1/5 collisions; mean distance 3.40 m; 5 runs;
    # paper 36.7% / 21.3% / 3.71 m; differences +3.3 / -1.3 pts / -0.31 m.
    for cell in ("40.0% [11.8, 76.9]", "20.0% [3.6, 62.4]", "3.40 m", "| 5 |", "36.7%", "21.3%",
                 "3.71 m", "success +3.3 pts; collision -1.3 pts; distance -0.31 m"):
        assert cell in bc, cell
    assert "Compared with the paper" in t1


def test_missing_variant_renders_na(episodes, rounds, curves, sources):
    s = sections(build(episodes, rounds, curves, sources))
    t1 = next(v for k, v in s.items() if k.startswith("Table 1"))
    (row,) = table_lines(t1, "`dagger@plain`")
    assert row.count("n/a") >= 3 and "52.3%" in row
    t3 = next(v for k, v in s.items() if k.startswith("Table 3"))
    head_rows = table_lines(t3, "`iql@head`")
    assert len(head_rows) == 2 and all("n/a" in r for r in head_rows)


def test_run_without_iql_rounds_or_curves(sources):
    no_iql = make_episodes([row for row in SPEC if not row[0].startswith("iql")])
    md = M.build_report(episodes=no_iql, rounds=None, curves=[], sources=sources, figures={},
                        best_policy="dagger@centroid", notes=[])
    s = sections(md)
    assert "no DAgger rounds" in s["Run summary"] and "no BC curves" in s["Run summary"]
    t3 = next(v for k, v in s.items() if k.startswith("Table 3"))
    assert all("n/a" in r for r in table_lines(t3, "`iql@full`"))
    assert "no figures were rendered" in s["Figures"]
    assert "DAgger validation curve, centroid variant" in s["Differences from the paper"]


def test_empty_run_renders(sources):
    md = M.build_report(episodes=[], rounds=None, curves=None, sources={}, figures={},
                        best_policy="dagger@centroid", notes=[])
    assert "Table 1" in md and "no evaluation episodes" in md and "no artifact hashes" in md


def test_differences_are_computed(episodes, rounds):
    lines = M.differences_from_paper(episodes, rounds, best_policy="dagger@centroid")
    text = "\n".join(lines)
    assert ("Table 1, Pre-centroid BC, success: ours 40.0% [11.8, 76.9] (n=5) vs paper 36.7% "
            "(Table 1): higher by 3.3 points; the paper's value lies inside our 95% interval.") in lines
    assert "Table 1, Pre-centroid DAgger, success: not measured in this run" in text
    # Centroid BC 40.0% -> 66.7% is the paper's direction; collisions 16.7% -> 16.7% is not.
    assert any(l.startswith("Centroid conditioning raises BC success") and "direction holds" in l
               for l in lines)
    assert any(l.startswith("DAgger lowers centroid collisions") and "does not hold (no change)" in l
               for l in lines)
    assert any("peaks at 90.0% in round 2" in l and "is present" in l for l in lines)
    assert any("oracle removes 100.0%" in l for l in lines)


def test_differences_follow_the_data_not_the_paper():
    # Centroid BC worse than plain BC: the statement must say the paper's direction fails.
    worse = make_episodes([
        ("bc@plain", "seen", "segmenter", "green clock", ["success"] * 9 + ["collision"], [1.0] * 10),
        ("bc@centroid", "seen", "segmenter", "green clock", ["success"] + ["collision"] * 9, [1.0] * 10),
    ])
    lines = M.differences_from_paper(worse, None, best_policy="bc@centroid")
    (claim,) = [l for l in lines if l.startswith("Centroid conditioning raises BC success")]
    assert "does not hold (opposite direction)" in claim and "do not overlap" in claim
    assert any("Centroid BC, success: ours 10.0%" in l and "lower by 70.7 points" in l
               and "outside" in l for l in lines)


def test_report_is_deterministic(episodes, rounds, curves, sources):
    assert build(episodes, rounds, curves, sources) == build(episodes.to_pylist(), rounds, curves, sources)


def test_figures_section_and_paths(episodes, rounds, curves, sources):
    s = sections(build(episodes, rounds, curves, sources))
    fig = s["Figures"]
    assert fig.index("![outcomes](figures/outcomes.png)") < fig.index("![dagger_curve](figures/dagger_curve.png)")
    with pytest.raises(ValueError, match="absolute"):
        build(episodes, rounds, curves, sources, figures={"outcomes": "/tmp/outcomes.png"})
    with pytest.raises(ValueError, match="leaves"):
        build(episodes, rounds, curves, sources, figures={"outcomes": "../outcomes.png"})


def test_bad_arguments(episodes, rounds, curves, sources):
    with pytest.raises(ValueError, match="best_policy"):
        build(episodes, rounds, curves, sources, best_policy="")
    with pytest.raises(ValueError, match="has no hash"):
        build(episodes, rounds, curves, {"episodes.parquet": ""})
    with pytest.raises(TypeError, match="notes"):
        build(episodes, rounds, curves, sources, notes="one string")


def test_formatting_helpers():
    assert M.format_rate(T.Rate(0, 0)) == "n/a"
    assert M.format_rate(T.Rate(1, 2)) == "50.0% [9.5, 90.5]"
    assert M.format_rate(T.Rate(1, 2), ci=False) == "50.0%"
    assert M.format_paper(T.PaperValue(0.2, approx=True)) == "~20.0%"
    assert M.format_paper(T.PaperValue(2.5, approx=True), "distance") == "~2.50 m"
    table = M.markdown_table(["a", "b"], [["x|y", 1]])
    assert table.splitlines() == ["| a | b |", "|---|---|", "| x\\|y | 1 |"]
    with pytest.raises(ValueError, match="row 0 has 1 cells"):
        M.markdown_table(["a", "b"], [["x"]])
    assert M.sources_for({"evaluate.episodes": "1", "dagger.rounds": "2", "episodesx": "3"},
                         ["episodes"]) == {"evaluate.episodes": "1"}
    doc = M.render_report("T", [M.Section("A", "body a"), M.Section("B", "body b")], intro="hi")
    assert doc == "# T\n\nhi\n\n## A\n\nbody a\n\n## B\n\nbody b\n"


def test_an_oracle_that_does_worse_removes_no_failures():
    # Learned heatmaps: 1 of 2 flights succeeds; oracle: none. No negative "share removed".
    episodes = make_episodes([
        ("dagger@centroid", "seen", "segmenter", "green clock", ["success", "collision"], [1.0, 0.2]),
        ("dagger@centroid", "seen", "similarity", "green clock", ["collision", "collision"], [0.2, 0.2]),
    ])
    lines = M.differences_from_paper(episodes, None, best_policy="dagger@centroid")
    seen = next(l for l in lines if l.startswith("Learned vs oracle heatmaps") and ", seen (" in l)
    assert "-50.0 pts" in seen
    assert "removes none of the failures" in seen and "removes -" not in seen
    md = build(episodes, None, None, {})
    body = sections(md)["Learned vs oracle heatmaps for Centroid DAgger"]
    assert "removes none of the failures" in body and "-100.0%" not in body


def test_table3_shows_held_out_hard_starts_and_the_selection_bias(rounds, curves, sources):
    from report_testdata import C, S, T as TIMEOUT

    spec = list(SPEC) + [
        ("dagger@centroid", "hard_heldout", "segmenter", "green clock", [S, S, C, TIMEOUT, S, S], [1, 1, 2, 6, 1, 1]),
        ("iql@full", "hard_heldout", "segmenter", "green clock", [S, C, C, TIMEOUT, S, C], [1, 2, 2, 6, 1, 2]),
    ]
    md = build(make_episodes(spec), rounds, curves, sources)
    body = next(b for t, b in sections(md).items() if t.startswith("Table 3"))
    assert "On held-out starts of the same hard branches" in body
    # dagger@centroid: 1/4 on the selection starts, 4/6 held out; iql@full: 2/4 and 2/6.
    assert "`dagger@centroid`: 25.0 % on the selection starts, 66.7 % held out (+41.7 pts" in body
    assert "`iql@full`: 50.0 % on the selection starts, 33.3 % held out (-16.7 pts" in body
    plain = build(make_episodes(SPEC), rounds, curves, sources)
    assert "held-out starts" not in plain  # no held-out rows: no held-out table


def test_tables_1_to_3_show_each_protocol_and_a_section_compares_them(episodes, rounds, curves, sources):
    from report_testdata import as_flown, judged_as, reached_then_crashed

    table = judged_as(episodes, paper_text=as_flown, reference=reached_then_crashed)
    judged = [T.Judgement("paper_text", "the paper's text.", T.judged_episodes(table, "paper_text")),
              T.Judgement("reference", "first entry.", T.judged_episodes(table, "reference"), inexact=2)]
    s = sections(build(judged[0].rows, rounds, curves, sources, protocols=judged))
    for prefix in ("Table 1", "Table 2", "Table 3"):
        body = next(v for k, v in s.items() if k.startswith(prefix))
        assert body.index("**Judged by `paper_text`**") < body.index("**Judged by `reference`**"), prefix
    t1 = next(v for k, v in s.items() if k.startswith("Table 1"))
    flown_part, reference_part = t1.split("**Judged by `reference`**")
    assert "40.0% [11.8, 76.9]" in table_lines(flown_part, "`bc@plain`")[0]
    assert "60.0%" in table_lines(reference_part, "`bc@plain`")[0]
    compared = s["Evaluation protocols"]
    assert "- `reference`: first entry. 2 flights were cut before its horizon (not exact)." in compared
    (row,) = table_lines(compared, "`bc@plain`")
    assert row.endswith("| 1 |")  # one flight judged differently
    assert "Judged differently (paper_text vs reference)" in compared
    assert "judged by `paper_text`" in s["Differences from the paper"]
    # Without protocols the report is as before: no protocol section, one table per section.
    plain = sections(build(episodes, rounds, curves, sources))
    assert "Evaluation protocols" not in plain and "Judged by" not in md_of(plain)


def md_of(s):
    return "\n".join(s.values())
