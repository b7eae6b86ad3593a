"""The data-scale aggregate on constructed episode tables: points from overrides, pooled rows,
paired tests at each point and across points, and the smallest significant point."""

import json

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from report_testdata import StudyCtx

from singer.report.scale import aggregate, member_points, override_value
from singer.report.stats import mcnemar_exact
from singer.report.tables import wilson_interval


def _episodes(path, flights):
    """flights: [(policy, regime, branch_id, success, collision)], in job order."""
    cols = {k: [] for k in ("policy", "regime", "perception", "branch_id", "success", "collision")}
    for policy, regime, branch, success, collided in flights:
        for key, value in zip(cols, (policy, regime, "learned", branch, success, collided)):
            cols[key].append(value)
    pq.write_table(pa.table(cols), str(path))
    return path


def test_override_value_takes_the_last_setting_with_or_without_plus():
    assert override_value(["seed=1", "expert.nbranches=12", "+expert.nbranches=36"], "expert.nbranches") == "36"
    assert override_value(["seed=1"], "expert.nbranches") is None


def test_a_member_without_the_scale_setting_is_bad_input():
    with pytest.raises(ValueError, match="member 'b' does not set expert.nbranches"):
        member_points({"a": ["expert.nbranches=12"], "b": ["seed=1"]}, "expert.nbranches", "seed")
    with pytest.raises(ValueError, match="not a number"):
        member_points({"a": ["expert.nbranches=many"]}, "expert.nbranches", "seed")
    assert member_points({"a": ["expert.nbranches=12"]}, "expert.nbranches", "seed") == {"a": (12.0, "default")}


def _member(centroid_wins: int, plain_wins: int, starts: int = 10):
    """bc@centroid and bc@plain on `starts` seen starts (one per branch); a failure is a collision."""
    flights = []
    for policy, wins in (("bc@centroid", centroid_wins), ("bc@plain", plain_wins)):
        for b in range(starts):
            flights.append((policy, "seen", b, b < wins, b >= wins))
    return flights


def test_the_curve_pools_seeds_per_point_and_tests_pairs(tmp_path):
    # 12 branches: both variants fail everywhere. 36: centroid wins 8 of 10 starts in each seed.
    design = {"b12_s0": (12, 0, 0, 0), "b12_s1": (12, 1, 0, 0), "b36_s0": (36, 0, 8, 0), "b36_s1": (36, 1, 8, 1)}
    inputs, overrides = {}, {}
    for member, (x, seed, cw, pw) in design.items():
        inputs[member] = _episodes(tmp_path / f"{member}.parquet", _member(cw, pw))
        overrides[member] = ["evaluate.seen_branches=12", f"seed={seed}", f"expert.nbranches={x}"]
    params = {"x": "expert.nbranches", "stratum": "seed", "comparisons": [["bc@centroid", "bc@plain", "seen"]],
              "trend": [["bc@centroid", "seen"]], "bootstrap_resamples": 200}
    ctx = StudyCtx(tmp_path, inputs, params, overrides, name="scale")
    aggregate(ctx)
    rows = json.loads(ctx.output("curve.json").read_text())
    row = next(r for r in rows if (r["policy"], r["x"]) == ("bc@centroid", 36))
    assert row["per_stratum"] == {"0": [8, 10], "1": [8, 10]}
    assert row["success"] == pytest.approx(0.8)
    assert row["success_ci"] == pytest.approx(list(wilson_interval(16, 20)))
    assert row["collision"] == pytest.approx(0.2) and row["flights"] == 20
    plain36 = next(r for r in rows if (r["policy"], r["x"]) == ("bc@plain", 36))
    assert plain36["per_stratum"] == {"0": [0, 10], "1": [1, 10]}

    tests = json.loads(ctx.output("comparisons.json").read_text())
    at12 = next(t for t in tests if t["kind"] == "variants" and t["x"] == 12)
    assert (at12["a_only"], at12["b_only"], at12["p_value"], at12["significant"]) == (0, 0, 1.0, False)
    at36 = next(t for t in tests if t["kind"] == "variants" and t["x"] == 36)
    # Seed 0: 8 centroid-only; seed 1: start 0 both succeed, starts 1-7 centroid-only.
    assert (at36["pairs"], at36["a_only"], at36["b_only"]) == (20, 15, 0)
    assert at36["p_value"] == pytest.approx(mcnemar_exact([True] * 15, [False] * 15).p_value)
    assert at36["significant"] and at36["seeds_ahead"] == 2
    trend = next(t for t in tests if t["kind"] == "trend")
    assert (trend["x"], trend["x_base"], trend["a_only"], trend["b_only"]) == (36, 12, 16, 0)

    text = ctx.output("report.md").read_text()
    assert "bc@centroid beats bc@plain on seen from expert.nbranches = 36 on" in text
    assert ctx.output("scale_curve.png").stat().st_size > 0
    assert ctx.summary["points"] == [12.0, 36.0]


def test_no_significant_point_is_said_plainly(tmp_path):
    inputs = {m: _episodes(tmp_path / f"{m}.parquet", _member(1, 1)) for m in ("a", "b")}
    overrides = {"a": ["expert.nbranches=12", "seed=0"], "b": ["expert.nbranches=36", "seed=0"]}
    ctx = StudyCtx(tmp_path, inputs, {"comparisons": [["bc@centroid", "bc@plain", "seen"]]}, overrides)
    aggregate(ctx)
    assert "bc@centroid beats bc@plain on seen at none of the points measured" in ctx.output("report.md").read_text()


def _judged_episodes(path, flights):
    """flights: [(policy, regime, branch_id, {protocol: success})]; a failure is a timeout."""
    cols = {k: [] for k in ("policy", "regime", "perception", "branch_id", "success", "collision",
                            "success@paper_text", "collision@paper_text", "success@reference", "collision@reference")}
    for policy, regime, branch, judged in flights:
        for key, value in (("policy", policy), ("regime", regime), ("perception", "learned"), ("branch_id", branch),
                           ("success", judged["paper_text"]), ("collision", False)):
            cols[key].append(value)
        for protocol in ("paper_text", "reference"):
            cols[f"success@{protocol}"].append(judged[protocol])
            cols[f"collision@{protocol}"].append(False)
    pq.write_table(pa.table(cols), str(path))
    return path


def test_a_study_of_switches_tests_each_arm_against_the_first_under_each_protocol(tmp_path):
    from singer.report.scale import member_arms

    arms = {"ours": [], "subset": ["dagger.validation=test_subset"]}
    # Under paper_text the subset arm wins 6 more of 10 starts in each seed; under reference none.
    design = {"ours_s0": ([], 0, 2), "ours_s1": ([], 1, 2),
              "sub_s0": (["dagger.validation=test_subset"], 0, 8), "sub_s1": (["dagger.validation=test_subset"], 1, 8)}
    inputs, overrides = {}, {}
    for member, (extra, seed, wins) in design.items():
        flights = [("dagger@centroid", "seen", b, {"paper_text": b < wins, "reference": b < 5}) for b in range(10)]
        inputs[member] = _judged_episodes(tmp_path / f"{member}.parquet", flights)
        overrides[member] = [f"seed={seed}", *extra]
    params = {"arms": arms, "stratum": "seed", "protocols": ["paper_text", "reference"],
              "trend": [["dagger@centroid", "seen"]], "bootstrap_resamples": 200}
    ctx = StudyCtx(tmp_path, inputs, params, overrides, name="selection")
    aggregate(ctx)
    tests = json.loads(ctx.output("comparisons.json").read_text())
    by_protocol = {t["protocol"]: t for t in tests}
    paper, reference = by_protocol["paper_text"], by_protocol["reference"]
    assert (paper["x_text"], paper["x_base_text"], paper["a_only"], paper["b_only"]) == ("subset", "ours", 12, 0)
    assert paper["significant"]
    assert (reference["a_only"], reference["b_only"], reference["significant"]) == (0, 0, False)
    assert ctx.summary["points"] == ["ours", "subset"] and ctx.summary["protocols"] == ["paper_text", "reference"]
    assert any(v.startswith("[paper_text] dagger@centroid: subset beats ours") for v in ctx.summary["verdicts"])
    text = ctx.output("report.md").read_text()
    assert "## Judged under `reference`" in text and "# Study of switches `selection`" in text
    assert ctx.output("scale_curve.png").stat().st_size > 0 and ctx.output("scale_curve_reference.png").stat().st_size > 0

    with pytest.raises(ValueError, match="member 'odd' .* matches no arm"):
        member_arms({"odd": ["seed=0", "dagger.rounds=3"]}, arms, "seed")
    (tmp_path / "bad").mkdir()
    with pytest.raises(ValueError, match="no column success@strict"):
        aggregate(StudyCtx(tmp_path / "bad", inputs, {**params, "protocols": ["strict"]}, overrides, name="bad"))
