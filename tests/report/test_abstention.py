"""Form B of "not found" (a policy-called timeout) measured from flights flown without it."""

from __future__ import annotations

import math

import pytest

from singer.report.abstention import abstention_markdown, one_turn_s, timeout_abstention, timeout_cost

HZ = 20.0


def flight(regime="absent", *, steps, declared=False, at_target=False, collision=False, policy="dagger@verify"):
    return {"policy": policy, "regime": regime, "declared": declared, "declared_at_target": at_target,
            "collision": collision, "steps": steps, "perception": "learned"}


def test_one_turn_at_the_search_rate():
    assert one_turn_s(0.5) == pytest.approx(4 * math.pi)
    with pytest.raises(ValueError, match="positive"):
        one_turn_s(0.0)


def test_timeout_abstention_counts_what_happened_before_the_timeout():
    rows = [flight(steps=40, collision=True),                 # collided at 2 s: before a 5 s timeout
            flight(steps=200, collision=True),                # collided at 10 s: the timeout came first
            flight(steps=60, declared=True),                  # declared (falsely) at 3 s
            flight(steps=480),                                # flew to the time limit, never declared
            flight(steps=100, collision=True)]                # at exactly 5 s: counts as before
    m = timeout_abstention(rows, timeout_s=5.0, control_hz=HZ)
    assert m["flights"] == 5
    assert m["never_declared"]["count"] == 4
    assert m["abstained_at_timeout"]["count"] == 2            # the 10 s collision and the full flight
    assert m["collided_before_timeout"]["count"] == 2
    assert m["abstained_at_limit"]["count"] == 1              # only the flight that neither declared nor hit
    assert m["median_collision_s"] == pytest.approx(5.0)      # 2, 5, 10 s


def test_timeout_cost_counts_declared_successes_after_the_timeout():
    rows = [flight("search", steps=80, declared=True, at_target=True),    # 4 s: kept
            flight("search", steps=300, declared=True, at_target=True),   # 15 s: cut
            flight("search", steps=300, declared=True, at_target=False),  # false arrival: not a success anyway
            flight("search", steps=300, collision=True)]
    c = timeout_cost(rows, timeout_s=10.0, control_hz=HZ)
    assert (c["flights"], c["declared_success"]["count"], c["cut_by_timeout"]["count"]) == (4, 2, 1)


def test_markdown_reports_both_forms_and_only_the_declaring_policy():
    rows = [flight(steps=40, collision=True), flight(steps=480),
            flight(steps=40, collision=True, policy="dagger@centroid"),
            flight("seen", steps=100, declared=True, at_target=True)]
    text = abstention_markdown(rows, yaw_rate_rps=0.6, control_hz=HZ, perception="learned")
    assert "(2 flights)" in text and "10.5 s" in text
    assert "| correct abstention at the one-turn timeout | 1 of 2 | 50.0% [" in text
    assert "- seen: 0/1 = 0.0%" in text
    assert "Form A" in text and "not learnable" in text
    assert "No `absent` flights" in abstention_markdown(rows[3:], yaw_rate_rps=0.6, control_hz=HZ)


def test_a_row_without_steps_is_refused():
    with pytest.raises(ValueError, match="steps"):
        timeout_abstention([{"policy": "p", "regime": "absent", "declared": False, "declared_at_target": False,
                             "collision": False}], 5.0, HZ)
