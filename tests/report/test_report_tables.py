import math

import pyarrow as pa
import pytest
from report_testdata import SPEC, make_episodes, make_rounds

from singer.report import tables as T


def by_policy(rows):
    return {r.keys["policy"]: r for r in rows}


def test_wilson_interval_known_values():
    low, high = T.wilson_interval(0, 10)
    assert low == 0.0 and high == pytest.approx(0.27753, abs=1e-4)
    low, high = T.wilson_interval(5, 10)
    assert (low, high) == pytest.approx((0.23659, 0.76341), abs=1e-4)
    low, high = T.wilson_interval(2, 5)
    assert (low, high) == pytest.approx((0.11762, 0.76929), abs=1e-4)
    assert T.wilson_interval(10, 10)[1] == 1.0
    with pytest.raises(ValueError, match="runs > 0"):
        T.wilson_interval(0, 0)
    with pytest.raises(ValueError, match="count <= runs"):
        T.wilson_interval(3, 2)


def test_wilson_interval_shrinks_with_runs():
    narrow = T.wilson_interval(50, 100)
    wide = T.wilson_interval(5, 10)
    assert narrow[1] - narrow[0] < wide[1] - wide[0]


def test_table1_hand_counts(episodes):
    rows = by_policy(T.table1_seen(episodes))
    assert list(rows) == list(T.TABLE1_POLICIES)
    bc = rows["bc@plain"].summary
    assert (bc.runs, bc.success.count, bc.collision.count) == (5, 2, 1)
    assert bc.success.rate == pytest.approx(0.4)
    assert bc.mean_final_distance_m == pytest.approx(3.4)
    assert bc.outcomes == {"success": 2, "collision": 1, "out_of_sight": 1, "timeout": 1}
    # The oracle ("similarity") episodes of dagger@centroid are not part of Table 1.
    dagger = rows["dagger@centroid"].summary
    assert (dagger.runs, dagger.success.count, dagger.collision.count) == (6, 5, 1)
    assert dagger.mean_final_distance_m == pytest.approx(7.0 / 6.0)
    cbc = rows["bc@centroid"].summary
    assert (cbc.runs, cbc.success.count, cbc.collision.count) == (6, 4, 1)
    assert rows["bc@plain"].paper["success"].value == pytest.approx(0.367)
    assert rows["dagger@plain"].paper["collision"].approx


def test_missing_variant_is_an_empty_row(episodes):
    missing = by_policy(T.table1_seen(episodes))["dagger@plain"].summary
    assert missing.runs == 0
    assert missing.success.rate is None and missing.success.ci95 is None
    assert missing.mean_final_distance_m is None


def test_list_of_dicts_gives_the_same_tables(episodes):
    as_rows = episodes.to_pylist()
    a = [r.to_dict() for r in T.table1_seen(episodes)]
    b = [r.to_dict() for r in T.table1_seen(as_rows)]
    assert a == b


def test_table2_per_object(episodes):
    rows = {r.keys["object"]: r for r in T.table2_per_object(episodes, "dagger@centroid")}
    assert set(rows) == {"green clock", "cardboard boxes"}
    clock, boxes = rows["green clock"], rows["cardboard boxes"]
    assert (clock.summary.runs, clock.summary.success.count) == (4, 4)
    assert (boxes.summary.runs, boxes.summary.success.count, boxes.summary.collision.count) == (2, 1, 1)
    assert clock.paper_runs == 50 and clock.paper["success"].value == pytest.approx(0.90)
    assert boxes.paper_runs == 41 and boxes.paper["collision"].value == pytest.approx(0.15)
    # A policy never evaluated keeps one row per object, with no runs.
    absent = T.table2_per_object(episodes, "dagger@plain")
    assert len(absent) == 2 and all(r.summary.runs == 0 for r in absent)


def test_table3_hard_and_unseen(episodes):
    hard = by_policy(T.table3_hard(episodes))
    assert list(hard) == ["dagger@centroid", "iql@full", "iql@head"]
    assert (hard["dagger@centroid"].summary.success.count, hard["dagger@centroid"].summary.runs) == (1, 4)
    assert hard["dagger@centroid"].summary.collision.count == 2
    assert (hard["iql@full"].summary.success.count, hard["iql@full"].summary.collision.count) == (2, 1)
    assert hard["iql@head"].summary.runs == 0
    assert hard["iql@full"].paper["success"].value == pytest.approx(0.647)
    assert hard["iql@full"].paper_runs == 17
    unseen = by_policy(T.table3_unseen(episodes))
    assert (unseen["dagger@centroid"].summary.success.count, unseen["dagger@centroid"].summary.runs) == (3, 4)
    assert (unseen["iql@full"].summary.success.count, unseen["iql@full"].summary.runs) == (1, 3)
    assert unseen["iql@full"].paper["success"].approx


def test_unseen_table_rows(episodes):
    rows = T.unseen_table(episodes)
    keys = [(r.keys["policy"], r.keys["object"]) for r in rows]
    assert ("dagger@centroid", "green clock") in keys and ("dagger@centroid", "all objects") in keys
    # A variant without unseen episodes collapses to one n/a row.
    assert [k for k in keys if k[0] == "bc@plain"] == [("bc@plain", "all objects")]
    cell = {k: r for k, r in zip(keys, rows)}
    assert cell[("dagger@centroid", "green clock")].summary.success.count == 2
    assert cell[("dagger@centroid", "all objects")].summary.runs == 4
    assert cell[("iql@full", "all objects")].paper["success"].value == pytest.approx(0.70)


def test_perception_table_and_gap(episodes):
    rows = T.perception_table(episodes, "dagger@centroid")
    keys = [(r.keys["regime"], r.keys["heatmaps"]) for r in rows]
    assert keys == [("seen", "learned (segmenter)"), ("seen", "oracle (similarity)"),
                    ("unseen", "learned (segmenter)"), ("unseen", "oracle (similarity)")]
    assert [r.summary.success.count for r in rows] == [5, 6, 3, 4]
    gap = T.perception_gap(episodes, "dagger@centroid", "seen")
    assert gap["difference"] == pytest.approx(1 / 6)
    assert gap["failure_share_removed"] == pytest.approx(1.0)
    assert T.perception_gap(episodes, "bc@plain", "seen") is None


def test_outcome_breakdown_counts(episodes):
    rows = by_policy(T.outcome_breakdown(episodes))
    assert list(rows)[:4] == list(T.TABLE1_POLICIES)
    assert rows["bc@centroid"].summary.outcomes == {"success": 4, "collision": 1, "out_of_sight": 0,
                                                    "timeout": 1}
    assert rows["iql@head"].summary.runs == 0
    hard = by_policy(T.outcome_breakdown(episodes, regime="hard"))
    assert hard["iql@full"].summary.outcomes["timeout"] == 1


def test_evaluation_perception_rules():
    assert T.evaluation_perception(make_episodes(SPEC)) == "segmenter"
    assert T.evaluation_perception([]) is None
    only_oracle = make_episodes([("bc@plain", "seen", "similarity", "green clock", ["success"], [1.0])])
    assert T.evaluation_perception(only_oracle) == "similarity"
    two = make_episodes([("bc@plain", "seen", "segmenter", "green clock", ["success"], [1.0]),
                         ("bc@plain", "seen", "clipseg", "green clock", ["collision"], [2.0])])
    with pytest.raises(ValueError, match="several non-oracle"):
        T.table1_seen(two)
    chosen = by_policy(T.table1_seen(two, perception="clipseg"))["bc@plain"].summary
    assert (chosen.runs, chosen.collision.count) == (1, 1)


def test_bad_episode_input_raises():
    good = make_episodes([("bc@plain", "seen", "segmenter", "green clock", ["success"], [1.0])]).to_pylist()
    bad_outcome = [dict(good[0], outcome="crashed")]
    with pytest.raises(ValueError, match="unknown outcome 'crashed'"):
        T.table1_seen(bad_outcome)
    bad_flag = [dict(good[0], success=False)]
    with pytest.raises(ValueError, match="disagrees with outcome"):
        T.table1_seen(bad_flag)
    bad_regime = [dict(good[0], regime="training")]
    with pytest.raises(ValueError, match="unknown regime"):
        T.table1_seen(bad_regime)
    bad_distance = [dict(good[0], final_distance_m=math.nan)]
    with pytest.raises(ValueError, match="final_distance_m"):
        T.table1_seen(bad_distance)
    with pytest.raises(ValueError, match="missing column"):
        T.table1_seen(pa.table({"policy": ["bc@plain"]}))
    with pytest.raises(TypeError, match="pyarrow.Table or a list of dicts"):
        T.table1_seen({"policy": "bc@plain"})


def test_dagger_and_bc_summaries(curves):
    rounds = {d["variant"]: d for d in T.dagger_summary(make_rounds())}
    c = rounds["centroid"]
    assert (c["rounds"], c["chosen_round"], c["peak_round"], c["last_round"]) == (4, 2, 2, 3)
    assert c["peak_val_success"] == pytest.approx(0.9) and c["last_val_success"] == pytest.approx(0.85)
    assert c["samples"] == 400
    bc = {(b["variant"], b["phase"]): b for b in T.bc_summary(curves)}
    assert bc[("plain", "command")]["epochs"] == 5
    assert bc[("plain", "command")]["best_epoch"] == 4
    two_chosen = [dict(r, chosen=True) for r in make_rounds().to_pylist()]
    with pytest.raises(ValueError, match="chosen"):
        T.dagger_summary(two_chosen)


def test_paper_object_matching():
    assert T.paper_object("green clock") == "clock"
    assert T.paper_object("red Leaf Blower") == "leafblower"
    assert T.paper_object("cardboard boxes") == "boxes"
    assert T.paper_object("blue chair") is None


def test_each_protocols_rows_read_its_own_columns(episodes):
    from report_testdata import as_flown, judged_as, reached_then_crashed

    table = judged_as(episodes, paper_text=as_flown, reference=reached_then_crashed)
    assert T.protocol_names(table) == ["paper_text", "reference"] == T.protocol_names(table.to_pylist())
    assert T.protocol_names(episodes) == []
    flown, reference = T.judged_episodes(table, "paper_text"), T.judged_episodes(table, "reference")
    assert flown == T.load_episodes(episodes)
    bc_flown = by_policy(T.table1_seen(flown))["bc@plain"].summary
    bc_reference = by_policy(T.table1_seen(reference))["bc@plain"].summary
    assert (bc_flown.success.count, bc_flown.collision.count) == (2, 1)
    assert (bc_reference.success.count, bc_reference.collision.count) == (3, 0)
    with pytest.raises(ValueError, match="outcome@nosuch"):
        T.judged_episodes(table, "nosuch")
