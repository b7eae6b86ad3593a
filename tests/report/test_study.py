"""The study aggregate on constructed episode tables (the shape the evaluate stage writes)."""

import json

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from report_testdata import StudyCtx

from singer.report.study import aggregate, load_outcomes, verdict_line


def _episodes(path, flights):
    """flights: [(policy, regime, branch_id, success)], in job order."""
    cols = {"policy": [], "regime": [], "perception": [], "branch_id": [], "success": [], "outcome": []}
    for policy, regime, branch, success in flights:
        cols["policy"].append(policy)
        cols["regime"].append(regime)
        cols["perception"].append("learned")
        cols["branch_id"].append(branch)
        cols["success"].append(success)
        cols["outcome"].append("success" if success else "collision")
    # One oracle row that must be ignored.
    for key, value in (("policy", "dagger"), ("regime", "seen"), ("perception", "similarity"), ("branch_id", 0),
                       ("success", True), ("outcome", "success")):
        cols[key].append(value)
    pq.write_table(pa.table(cols), str(path))
    return path


def _member(dagger, bc):
    """Two flights per branch 0..4 for each policy; outcomes given per start in job order."""
    flights = []
    for policy, outcomes in (("dagger", dagger), ("bc", bc)):
        for k, success in enumerate(outcomes):
            flights.append((policy, "seen", k // 2, success))
    return flights


def test_starts_pair_by_regime_branch_and_occurrence(tmp_path):
    path = _episodes(tmp_path / "e.parquet", [("a", "seen", 3, True), ("a", "seen", 3, False), ("a", "hard", 3, True)])
    out = load_outcomes(path, "learned")
    assert out[("a", "seen")] == {("seen", 3, 0): True, ("seen", 3, 1): False}
    assert out[("a", "hard")] == {("hard", 3, 0): True}
    assert ("dagger", "seen") not in out  # the similarity row is another perception


def test_aggregate_tables_intervals_and_tests(tmp_path):
    # Member m0: dagger alone succeeds on 5 starts, bc alone on none; m1: 3 vs 1.
    m0 = _member([True] * 7 + [False] * 3, [True, True] + [False] * 8)
    m1 = _member([True] * 5 + [False] * 5, [True, False, True] + [False] * 6 + [True])
    inputs = {"m0": _episodes(tmp_path / "m0.parquet", m0), "m1": _episodes(tmp_path / "m1.parquet", m1)}
    ctx = StudyCtx(tmp_path, inputs, {"comparisons": [["dagger", "bc", "seen"], ["bc", "nosuch", "seen"]]})
    aggregate(ctx)
    rows = {(r["policy"], r["regime"]): r for r in json.loads(ctx.output("variants.json").read_text())}
    dagger = rows[("dagger", "seen")]
    assert dagger["per_member"] == {"m0": [7, 10], "m1": [5, 10]}
    assert dagger["pooled"] == pytest.approx(12 / 20) and dagger["mean"] == pytest.approx(0.6)
    assert dagger["pooled_ci"][0] < 0.6 < dagger["pooled_ci"][1]
    assert dagger["mean_ci"][0] <= 0.6 <= dagger["mean_ci"][1]
    comparisons = json.loads(ctx.output("comparisons.json").read_text())
    assert len(comparisons) == 1  # the comparison with a variant that never flew is skipped
    c = comparisons[0]
    # m0: dagger-only on starts 2..6 (5), bc-only none. m1: dagger T T T T T F F F F F against
    # bc T F T F F F F F F T: dagger-only {1, 3, 4} (3), bc-only {9} (1). Pooled 8 vs 1 of 20 pairs.
    assert (c["a_only"], c["b_only"], c["pairs"]) == (8, 1, 20)
    assert c["p_value"] == pytest.approx(2 * (1 + 9) / 512)
    assert c["seeds_ahead"] == 2 and c["significant"] and c["sentence"].startswith("dagger beats bc")
    report = ctx.output("report.md").read_text()
    assert "| dagger | seen | 7/10 | 5/10 |" in report and "dagger beats bc" in report
    assert ctx.output("success_by_seed.png").stat().st_size > 1000
    assert ctx.summary == {"members": 2, "variants": 2, "comparisons": 1, "significant": 1,
                           "verdicts": ["dagger beats bc (seen: 35.0 pts, 8 vs 1 of 20, p = 0.039, ahead in 2 of 2 seeds)"]}
    # Ahead in one member only (m1 reversed): the same kind of counts, no claim.
    m1_rev = _member([True, False, True] + [False] * 6 + [True], [True] * 5 + [False] * 5)
    inputs["m1"] = _episodes(tmp_path / "m1r.parquet", m1_rev)
    other = StudyCtx(tmp_path / "again", inputs, {"comparisons": [["dagger", "bc", "seen"]]}) if (tmp_path / "again").mkdir() is None else None
    aggregate(other)
    c = json.loads(other.output("comparisons.json").read_text())[0]
    assert (c["seeds_ahead"], c["seeds_behind"]) == (1, 1) and not c["significant"]
    assert "not significant" in c["sentence"]


def test_verdict_lines_claim_only_what_is_significant():
    row = {"a": "iql@head", "b": "dagger@centroid", "regime": "hard_heldout", "a_only": 9, "b_only": 17, "pairs": 72,
           "p_value": 0.169, "difference": -8 / 72, "seeds_ahead": 0, "seeds_behind": 3, "seeds": 3, "significant": False}
    assert verdict_line(row) == ("iql@head vs dagger@centroid (hard_heldout): no significant difference "
                                 "(9 vs 17 of 72, p = 0.169)")
    # B ahead and significant: B is the one that "beats".
    row.update(a_only=4, b_only=37, p_value=1e-6, difference=-33 / 72, significant=True)
    assert verdict_line(row).startswith("dagger@centroid beats iql@head (hard_heldout: 45.8 pts, 37 vs 4 of 72, p < 0.001, "
                                        "ahead in 3 of 3 seeds)")
    # A scale study's trend row: the policy at 8 against itself at 5.
    trend = {"a": "dagger@centroid", "b": "dagger@centroid", "regime": "seen", "x": 8, "x_base": 5, "kind": "trend",
             "a_only": 108, "b_only": 31, "pairs": 450, "p_value": 1e-9, "difference": 77 / 450, "seeds_ahead": 3,
             "seeds_behind": 0, "seeds": 3, "significant": True}
    assert verdict_line(trend) == "dagger@centroid: 8 beats 5 (seen: 17.1 pts, 108 vs 31 of 450, p < 0.001, ahead in 3 of 3 seeds)"


def test_claims_are_judged_by_their_paired_comparison(tmp_path):
    m0 = _member([True] * 7 + [False] * 3, [True, True] + [False] * 8)
    m1 = _member([True] * 5 + [False] * 5, [True, False, True] + [False] * 6 + [True])
    inputs = {"m0": _episodes(tmp_path / "m0.parquet", m0), "m1": _episodes(tmp_path / "m1.parquet", m1)}
    claims = [{"claim": "DAgger beats BC", "a": "dagger", "b": "bc", "regime": "seen"},
              {"claim": "BC beats DAgger", "a": "bc", "b": "dagger", "regime": "seen"}]
    ctx = StudyCtx(tmp_path, inputs, {"comparisons": [["dagger", "bc", "seen"], ["bc", "dagger", "seen"]],
                                      "claims": claims})
    aggregate(ctx)
    forward, backward = json.loads(ctx.output("claims.json").read_text())
    assert forward["reproduced"] and forward["verdict"] == "reproduced (2 of 2 seeds ahead)"
    assert forward["rate_a"]["successes"] == 12 and forward["rate_a"]["flights"] == 20
    assert not backward["reproduced"] and backward["verdict"].startswith("reversed: dagger is ahead")
    assert forward["paper_a"] is None  # not one of the paper's policies
    report = ctx.output("report.md").read_text()
    assert "## The paper's claims" in report and "| DAgger beats BC | seen | 60.0 [" in report
    bad = StudyCtx(tmp_path / "bad", inputs, {"comparisons": [], "claims": claims}) if (tmp_path / "bad").mkdir() is None else None
    with pytest.raises(ValueError, match="no comparison \\[dagger, bc, seen\\]"):
        aggregate(bad)


def test_the_papers_rates_come_from_its_tables():
    from singer.report.study import paper_success

    assert paper_success("bc@centroid", "seen").value == 0.807
    assert paper_success("iql@full", "hard").value == 0.647
    assert paper_success("bc@plain", "unseen") is None


def _judged(path, flights, reference):
    """The episodes table with both protocols' columns: paper_text as the flight's own success,
    reference as given (one outcome per flight, oracle row excluded)."""
    _episodes(path, flights)
    table = pq.read_table(str(path))
    own = table.column("success").to_pylist()
    table = table.append_column("success@paper_text", pa.array(own))
    return pq.write_table(table.append_column("success@reference", pa.array(list(reference) + [True])), str(path)) or path


def test_every_protocol_gets_its_rates_comparisons_and_claims(tmp_path):
    m0 = _member([True] * 7 + [False] * 3, [True, True] + [False] * 8)
    m1 = _member([True] * 5 + [False] * 5, [True, False, True] + [False] * 6 + [True])
    # Under the reference rule every BC flight succeeds: the claim turns around.
    inputs = {m: _judged(tmp_path / f"{m}.parquet", flights, [s for p, _, _, s in flights if p == "dagger"] + [True] * 10)
              for m, flights in (("m0", m0), ("m1", m1))}
    claims = [{"claim": "DAgger beats BC", "a": "dagger", "b": "bc", "regime": "seen"}]
    ctx = StudyCtx(tmp_path, inputs, {"comparisons": [["dagger", "bc", "seen"]], "claims": claims,
                                      "protocols": ["paper_text", "reference"]})
    aggregate(ctx)
    got = {c["protocol"]: c for c in json.loads(ctx.output("claims.json").read_text())}
    assert got["paper_text"]["reproduced"] and got["reference"]["verdict"].startswith("reversed: bc is ahead")
    rows = json.loads(ctx.output("variants.json").read_text())
    assert {(r["policy"], r["protocol"]): r["per_member"]["m0"] for r in rows}[("bc", "reference")] == [10, 10]
    report = ctx.output("report.md").read_text()
    assert "## Protocol `paper_text`" in report and "## Protocol `reference`" in report
    assert ctx.output("success_by_seed.png").is_file() and ctx.output("success_by_seed_reference.png").is_file()
    assert ctx.summary["protocols"] == ["paper_text", "reference"]
    assert ctx.summary["verdicts"][0].startswith("[paper_text] dagger beats bc")
    assert ctx.summary["verdicts"][1].startswith("[reference] bc beats dagger")
    # The claims table puts each claim's protocols side by side.
    from singer.report.study import claims_markdown

    table = claims_markdown(json.loads(ctx.output("claims.json").read_text()))
    assert table[0].startswith("| protocol | paper claim") and table[2].startswith("| paper_text |")
    assert table[3].startswith("| reference |")


def test_a_protocol_the_episodes_were_not_judged_under_is_named(tmp_path):
    m0 = _member([True] * 10, [False] * 10)
    inputs = {"m0": _judged(tmp_path / "m0.parquet", m0, [True] * 20)}
    ctx = StudyCtx(tmp_path, inputs, {"comparisons": [], "protocols": ["facing"]})
    with pytest.raises(ValueError, match="no column success@facing \\(judged under: paper_text, reference\\)"):
        aggregate(ctx)
