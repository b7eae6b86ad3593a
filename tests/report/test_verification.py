"""Metric definitions of declared arrival, SPL included, against hand-computed episodes."""

import math

import pytest

from singer.report.verification import metrics_by_group, path_length, spl_term, verification_metrics


def _row(declared, at_target, ever, collision=False, path=10.0, shortest=5.0, first=1.0, regime="search"):
    return {"policy": "dagger@verify", "regime": regime, "declared": declared, "declared_at_target": at_target,
            "ever_at_target": ever, "collision": collision, "path_length_m": path, "shortest_path_m": shortest,
            "first_in_view_s": first}


def test_metrics_by_hand():
    rows = [
        _row(True, True, True, path=10.0, shortest=5.0, first=2.0),    # success, SPL 0.5
        _row(True, True, True, path=4.0, shortest=5.0, first=4.0),     # success, flown shorter: SPL 1
        _row(True, False, False, first=float("nan")),                  # false arrival, never saw it
        _row(False, False, True),                                      # missed arrival
        _row(False, False, False, collision=True, first=None),          # crash
    ]
    m = verification_metrics(rows)
    assert m["episodes"] == 5
    assert m["declared_success"]["count"] == 2
    assert m["false_arrival"]["count"] == 1
    assert m["missed_arrival"]["count"] == 1
    assert m["collision"]["count"] == 1
    assert m["correct_abstention"]["count"] == 1   # the missed arrival never declared and did not crash
    assert m["spl"]["mean"] == pytest.approx((0.5 + 1.0) / 5)
    assert m["search_time_s"]["mean"] == pytest.approx((2.0 + 4.0 + 1.0) / 3)
    assert m["found"]["count"] == 3
    lo, hi = m["declared_success"]["ci95_low"], m["declared_success"]["ci95_high"]
    assert lo < 0.4 < hi


def test_declared_after_a_collision_is_no_success():
    m = verification_metrics([_row(True, True, True, collision=True)])
    assert m["declared_success"]["count"] == 0 and m["false_arrival"]["count"] == 1


def test_spl_and_path_length():
    assert spl_term(False, 3.0, 1.0) == 0.0
    assert spl_term(True, 3.0, 6.0) == 0.5
    assert spl_term(True, 3.0, 2.0) == 1.0
    with pytest.raises(ValueError):
        spl_term(True, 0.0, 2.0)
    assert path_length([[0, 0, 0], [3, 4, 0], [3, 4, 1]]) == pytest.approx(6.0)
    assert path_length([[1, 1, 1]]) == 0.0


def test_groups_and_missing_columns():
    rows = [_row(True, True, True), _row(False, False, False, regime="absent", shortest=0.0)]
    groups = metrics_by_group(rows)
    assert [(g["policy"], g["regime"]) for g in groups] == [("dagger@verify", "search"), ("dagger@verify", "absent")]
    assert groups[1]["correct_abstention"]["rate"] == 1.0
    assert groups[1]["spl"]["mean"] is None  # no shortest path where nothing is to be found
    with pytest.raises(ValueError, match="lacks"):
        verification_metrics([{"policy": "x"}])
    assert math.isnan(float("nan"))


def test_spl_judged_from_outside_counts_the_papers_success():
    """A policy without an arrival output never declares, so its SPL counts the outside success."""
    rows = [dict(_row(False, False, True, path=10.0, shortest=5.0), success=True),    # 0.5
            dict(_row(False, False, False, path=3.0, shortest=6.0), success=True),    # flown shorter: 1
            dict(_row(False, False, False, collision=True), success=False)]
    m = verification_metrics(rows)
    assert m["spl"]["mean"] == 0.0  # nothing declared
    assert m["spl_outside"]["mean"] == pytest.approx((0.5 + 1.0) / 3)
    assert verification_metrics([_row(True, True, True)])["spl_outside"]["n"] == 0  # rows without `success`
