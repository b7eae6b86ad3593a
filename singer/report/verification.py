"""Metrics of declared, verified arrival (beyond the paper), from one row per episode.

Definitions (per episode; `declared` means the policy itself ended the flight):
- declared success: declared, inside the success distance with the target in view at that
  step, and no collision before it;
- false arrival: declared anywhere else (in front of a distractor, short of the target);
- missed arrival: never declared although it was, at some step, inside the success
  distance with the target in view;
- SPL (Anderson et al. 2018, "On evaluation of embodied navigation agents"):
  mean over episodes of S_i * l_i / max(p_i, l_i), with S_i the declared success, l_i the
  shortest path (the expert's path length from that start) and p_i the flown path length;
- SPL judged from outside: the same with S_i the paper's success (final position within the
  success distance, target in view), where rows carry `success`: the one SPL a policy
  without an arrival output has, so the two policies compare on it;
- correct abstention (queries naming nothing in the scene): never declared, no collision;
- search time: seconds until the target was first in view (episodes that ever saw it).

Rates carry Wilson 95 % intervals; SPL and search time a normal interval of the mean.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import numpy as np

from singer.report.tables import Rate

REQUIRED = ("policy", "regime", "declared", "declared_at_target", "ever_at_target", "collision",
            "path_length_m", "shortest_path_m", "first_in_view_s")


def path_length(positions) -> float:
    """Length (m) of a polyline (T, 3)."""
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def spl_term(success: bool, shortest: float, flown: float) -> float:
    """One episode's S * l / max(p, l); 0 for a failure."""
    if not success:
        return 0.0
    if not shortest > 0:
        raise ValueError(f"the shortest path length must be positive, got {shortest!r}")
    return float(shortest / max(flown, shortest))


def declared_success(row: Mapping) -> bool:
    return bool(row["declared"]) and bool(row["declared_at_target"]) and not bool(row["collision"])


def _mean_ci(values: list[float]) -> dict:
    if not values:
        return {"mean": None, "ci95_low": None, "ci95_high": None, "n": 0}
    v = np.asarray(values, dtype=np.float64)
    half = 1.96 * float(v.std(ddof=1)) / math.sqrt(len(v)) if len(v) > 1 else 0.0
    return {"mean": float(v.mean()), "ci95_low": float(v.mean() - half), "ci95_high": float(v.mean() + half),
            "n": int(len(v))}


def _spl(rows: list[Mapping], success: list[bool]) -> dict:
    # No SPL where a row has no shortest path (nothing to find: the absent regime).
    if not rows or not all(float(r["shortest_path_m"]) > 0 for r in rows):
        return _mean_ci([])
    return _mean_ci([spl_term(s, float(r["shortest_path_m"]), float(r["path_length_m"])) for s, r in zip(success, rows)])


def verification_metrics(rows: Iterable[Mapping]) -> dict:
    """The metrics above for one group of episodes (one policy on one regime)."""
    rows = list(rows)
    for row in rows:
        missing = [k for k in REQUIRED if k not in row]
        if missing:
            raise ValueError(f"episode row lacks {missing} (needs {list(REQUIRED)})")
    n = len(rows)
    success = [declared_success(r) for r in rows]
    declared = [bool(r["declared"]) for r in rows]
    out = {
        "episodes": n,
        "declared_success": Rate(sum(success), n).to_dict(),
        "false_arrival": Rate(sum(d and not s for d, s in zip(declared, success)), n).to_dict(),
        "missed_arrival": Rate(sum((not d) and bool(r["ever_at_target"]) for d, r in zip(declared, rows)), n).to_dict(),
        "collision": Rate(sum(bool(r["collision"]) for r in rows), n).to_dict(),
        "correct_abstention": Rate(sum((not d) and not bool(r["collision"]) for d, r in zip(declared, rows)), n).to_dict(),
        "spl": _spl(rows, success),
        "spl_outside": (_spl(rows, [bool(r["success"]) for r in rows]) if all("success" in r for r in rows)
                        else _mean_ci([])),
        "search_time_s": _mean_ci([float(r["first_in_view_s"]) for r in rows
                                   if r["first_in_view_s"] is not None and np.isfinite(float(r["first_in_view_s"]))]),
    }
    out["found"] = Rate(out["search_time_s"]["n"], n).to_dict()
    return out


def metrics_by_group(rows: Iterable[Mapping]) -> list[dict]:
    """`verification_metrics` per (policy, regime), in first-seen order."""
    groups: dict[tuple[str, str], list[Mapping]] = {}
    for row in rows:
        groups.setdefault((str(row["policy"]), str(row["regime"])), []).append(row)
    return [{"policy": p, "regime": r, **verification_metrics(g)} for (p, r), g in groups.items()]


COMPARED = ("dagger@centroid", "dagger@verify")
SHOWN_REGIMES = ("seen", "unseen", "search", "distractor", "absent")


def _pct(rate: dict) -> str:
    if rate["rate"] is None:
        return "n/a"
    return f"{100 * rate['rate']:.1f}% [{100 * rate['ci95_low']:.1f}, {100 * rate['ci95_high']:.1f}]"


def _mean(m: dict, digits: int = 2) -> str:
    if m["mean"] is None:
        return "n/a"
    return f"{m['mean']:.{digits}f} [{m['ci95_low']:.{digits}f}, {m['ci95_high']:.{digits}f}]"


def verification_markdown(rows: Iterable[Mapping], perception: str | None = None) -> str:
    """The report's section body: per (policy, regime) the outcome success judged from outside,
    declared success, false and missed arrival, SPL, abstention and search time; then the
    paired test of dagger@verify against dagger@centroid (same starts) on each regime."""
    from singer.report.stats import compare

    rows = [r for r in rows if str(r["policy"]) in COMPARED and str(r["regime"]) in SHOWN_REGIMES
            and (perception is None or r.get("perception") == perception)]
    if not rows:
        return "No verification flights in this run."
    lines = ["| Policy | Regime | Runs | Success (outside) | Declared success | False arrival | Missed arrival | "
             "SPL | SPL (outside) | Correct abstention | First sight (s) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    groups = {(g["policy"], g["regime"]): g for g in metrics_by_group(rows)}
    for regime in SHOWN_REGIMES:
        for policy in COMPARED:
            g = groups.get((policy, regime))
            if g is None:
                continue
            sel = [r for r in rows if r["policy"] == policy and r["regime"] == regime]
            outside = Rate(sum(bool(r["success"]) for r in sel), len(sel)).to_dict()
            declares = policy == "dagger@verify"
            lines.append("| " + " | ".join([
                f"`{policy}`", regime, str(g["episodes"]), _pct(outside),
                _pct(g["declared_success"]) if declares else "n/a (no arrival output)",
                _pct(g["false_arrival"]) if declares else "n/a",
                _pct(g["missed_arrival"]) if declares else "n/a",
                _mean(g["spl"]) if declares else "n/a",
                _mean(g["spl_outside"]),
                _pct(g["correct_abstention"]) if declares and regime == "absent" else "n/a",
                _mean(g["search_time_s"], 1)]) + " |")
    tests = ["", "Paired on the same starts (exact McNemar on success judged from outside, the only "
             "measure both policies have):", ""]
    for regime in SHOWN_REGIMES:
        if regime == "absent":
            continue
        a = {i: bool(r["success"]) for i, r in enumerate(r for r in rows if r["policy"] == "dagger@verify"
                                                          and r["regime"] == regime)}
        b = {i: bool(r["success"]) for i, r in enumerate(r for r in rows if r["policy"] == "dagger@centroid"
                                                          and r["regime"] == regime)}
        if not a or len(a) != len(b):
            continue
        v = compare("dagger@verify", "dagger@centroid", {0: a}, {0: b})
        tests.append(f"- {regime}: {v.sentence()}")
    return "\n".join(lines + tests)
