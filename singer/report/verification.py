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
        "spl": _mean_ci([spl_term(s, float(r["shortest_path_m"]), float(r["path_length_m"]))
                         for s, r in zip(success, rows)] if all(
                             float(r["shortest_path_m"]) > 0 for r in rows) else []),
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
