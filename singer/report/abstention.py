"""Saying "not found" on queries that name nothing in the scene: which of two forms is learnable.

The two forms a declaring policy could take on an `absent` query:

- **A, a learned "not found" output**, trained to fire once the drone has searched one full
  turn without seeing the query. SV-Net is reactive: its inputs are the current image (and
  heatmap features), the current state and the last `HISTORY_FRAMES` control steps (0.25 s).
  Under the search convention (hold position, turn at a fixed rate) those inputs after one
  full turn are the inputs of the turn's start: the same pose gives the same image, state and
  history. The label differs (searching vs done) while the input does not, so no function of
  SV-Net's inputs can learn it; it needs memory or a search clock as an input. Not flown.
- **B, arrival probability staying low until a timeout the policy itself calls**: the policy
  ends its own flight as "not found" after `timeout_s` (one full turn at the search rate) if
  it has not declared arrival. The arrival head only has to stay low, which is a function of
  the current input. B only truncates a flight, so it is measured exactly from the flights
  evaluate flew without it: a flight that neither declared nor collided by `timeout_s` would
  have ended there as a correct abstention, and its trajectory up to then is the same.

`timeout_abstention` measures B on the absent regime and what the same rule would cost on
findable regimes (declared successes that come after the timeout).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import numpy as np

from singer.report.tables import Rate
from singer.report.verification import _pct as _rate  # "p% [lo, hi]", the report's rate cell

REQUIRED = ("policy", "regime", "declared", "declared_at_target", "collision", "steps")


def one_turn_s(yaw_rate_rps: float) -> float:
    """Seconds of one full turn at the search yaw rate."""
    if not yaw_rate_rps > 0:
        raise ValueError(f"the search yaw rate must be positive, got {yaw_rate_rps!r}")
    return 2.0 * math.pi / float(yaw_rate_rps)


def _end_s(row: Mapping, control_hz: float) -> float:
    return float(row["steps"]) / float(control_hz)


def timeout_abstention(rows: Iterable[Mapping], timeout_s: float, control_hz: float) -> dict:
    """Form B on one group of `absent` flights: {flights, never_declared, abstained_at_timeout,
    abstained_at_limit, collided_before_timeout, median_collision_s} (rates with Wilson 95 %).

    abstained_at_timeout: neither declared nor collided within `timeout_s` (the policy's own
    "not found" at the timeout). abstained_at_limit: the same over the whole flight (the
    episode's time limit as the timeout)."""
    rows = _checked(rows)
    n = len(rows)

    def before(row) -> bool:
        return _end_s(row, control_hz) <= timeout_s

    collisions = [_end_s(r, control_hz) for r in rows if bool(r["collision"])]
    return {
        "flights": n,
        "timeout_s": float(timeout_s),
        "never_declared": Rate(sum(not bool(r["declared"]) for r in rows), n).to_dict(),
        "abstained_at_timeout": Rate(sum(not ((bool(r["declared"]) or bool(r["collision"])) and before(r))
                                         for r in rows), n).to_dict(),
        "abstained_at_limit": Rate(sum(not bool(r["declared"]) and not bool(r["collision"]) for r in rows), n).to_dict(),
        "collided_before_timeout": Rate(sum(bool(r["collision"]) and before(r) for r in rows), n).to_dict(),
        "median_collision_s": float(np.median(collisions)) if collisions else None,
    }


def timeout_cost(rows: Iterable[Mapping], timeout_s: float, control_hz: float) -> dict:
    """What form B's timeout costs on a findable regime: {flights, declared_success,
    cut_by_timeout} where cut_by_timeout counts declared successes declared after `timeout_s`
    (the rule would have ended them as "not found")."""
    rows = _checked(rows)
    success = [bool(r["declared"]) and bool(r["declared_at_target"]) and not bool(r["collision"]) for r in rows]
    n = len(rows)
    return {
        "flights": n,
        "declared_success": Rate(sum(success), n).to_dict(),
        "cut_by_timeout": Rate(sum(s and _end_s(r, control_hz) > timeout_s for s, r in zip(success, rows)), n).to_dict(),
    }


def _checked(rows: Iterable[Mapping]) -> list[Mapping]:
    rows = list(rows)
    for row in rows:
        missing = [k for k in REQUIRED if k not in row]
        if missing:
            raise ValueError(f"episode row lacks {missing} (needs {list(REQUIRED)})")
    return rows


def _count_and_rate(rate: dict) -> str:
    return "n/a" if rate["rate"] is None else f"{rate['count']}/{rate['runs']} = {_rate(rate)}"


def abstention_markdown(rows: Iterable[Mapping], *, yaw_rate_rps: float, control_hz: float,
                        policy: str = "dagger@verify", perception: str | None = None) -> str:
    """The report's subsection: form B measured on `absent` (and its cost on the findable
    regimes), form A's reason for not being learnable."""
    timeout = one_turn_s(yaw_rate_rps)
    rows = [r for r in rows if str(r["policy"]) == policy and (perception is None or r.get("perception") == perception)]
    absent = [r for r in rows if r["regime"] == "absent"]
    if not absent:
        return f"No `absent` flights of `{policy}` in this run."
    b = timeout_abstention(absent, timeout, control_hz)
    lines = [f"`{policy}` on `absent` queries ({b['flights']} flights). Form B, the policy's own \"not found\" "
             f"after one full search turn ({timeout:.1f} s at {yaw_rate_rps:g} rad/s) without declaring arrival, "
             "measured exactly from the same flights (the rule only truncates them):", "",
             "| Measure | Flights | Rate [Wilson 95 %] |", "|---|---|---|"]
    for label, key in (("arrival never declared (the arrival head stayed low)", "never_declared"),
                       ("correct abstention at the one-turn timeout", "abstained_at_timeout"),
                       ("collided before the timeout", "collided_before_timeout"),
                       ("correct abstention at the episode's time limit", "abstained_at_limit")):
        lines.append(f"| {label} | {b[key]['count']} of {b[key]['runs']} | {_rate(b[key])} |")
    if b["median_collision_s"] is not None:
        lines += ["", f"Median time to collision: {b['median_collision_s']:.1f} s."]
    costs = [(regime, timeout_cost([r for r in rows if r["regime"] == regime], timeout, control_hz))
             for regime in ("seen", "unseen", "search", "distractor")]
    costs = [(regime, c) for regime, c in costs if c["flights"]]
    if costs:
        lines += ["", "What the same timeout costs where the target exists (declared successes declared after it):",
                  ""] + [f"- {regime}: {_count_and_rate(c['cut_by_timeout'])} of flights "
                         f"(declared success {_count_and_rate(c['declared_success'])})" for regime, c in costs]
    lines += ["", "Form A, a learned \"not found\" output, is not learnable by SV-Net as it stands: its inputs are "
              "the current frame, state and 0.25 s of history, and after one full turn in place they repeat the "
              "inputs of the turn's start while the label changes. It would need memory or a search clock as an input."]
    return "\n".join(lines)
