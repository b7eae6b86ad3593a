"""The paper's tables, computed from one run's evaluation episodes.

Inputs are the evaluate stage's `episodes.parquet` (a `pyarrow.Table`, or the same rows as a
list of dicts), the dagger stage's `rounds.parquet` and the bc stage's `curves.parquet`; see
`notes/data-formats.md`. Every table is a list of `TableRow`: the identifying columns, a
`Summary` of the matching episodes (counts, rates with Wilson 95% intervals, mean final
distance) and the paper's values for the same cell where the paper reports one.

A variant, regime or object without episodes gives a row whose summary has `runs == 0`
(rendered "n/a"), so a run without IQL still produces every table.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import pyarrow as pa

OUTCOMES = ("success", "collision", "out_of_sight", "timeout")
REGIMES = ("seen", "unseen", "hard", "hard_heldout")
VERIFY_REGIMES = ("search", "distractor", "absent")  # beyond the paper: singer.learn.regimes
VERIFY_POLICY = "dagger@verify"
TABLE1_POLICIES = ("bc@plain", "dagger@plain", "bc@centroid", "dagger@centroid")
IQL_POLICIES = ("iql@full", "iql@head")
ALL_POLICIES = TABLE1_POLICIES + IQL_POLICIES
# The policy IQL fine-tunes (issue 7: failures and IQL start from the centroid DAgger policy).
IQL_BASELINE = "dagger@centroid"
ORACLE_PERCEPTION = "similarity"

POLICY_LABELS = {
    "bc@plain": "Pre-centroid BC",
    "dagger@plain": "Pre-centroid DAgger",
    "bc@centroid": "Centroid BC",
    "dagger@centroid": "Centroid DAgger",
    "iql@full": "IQL, full actor",
    "iql@head": "IQL, output layer only",
    "dagger@verify": "Verify DAgger (search + declared arrival)",
}

# z for a two-sided 95% interval.
Z95 = 1.959963984540054

# The columns the tables read from each input; for the episodes, a subset of what the evaluation
# writes (`singer.learn.evaluation.EPISODE_COLUMNS`), so a table with extra columns loads too.
EPISODE_COLUMNS = (
    "policy", "regime", "perception", "query", "outcome", "success", "collision",
    "final_distance_m",
)
ROUND_COLUMNS = ("variant", "round", "samples", "val_success", "val_collision", "chosen")
CURVE_COLUMNS = ("variant", "phase", "epoch", "train_loss", "val_loss")


def policy_label(policy: str) -> str:
    """The paper's name for a policy variant (the raw name when the paper has none)."""
    return POLICY_LABELS.get(policy, policy)


# ---------------------------------------------------------------------------------------
# The paper's numbers (Results, Tables 1-3 and the text around them)
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PaperValue:
    """One number from the paper: a rate as a fraction, or a distance in metres."""

    value: float
    approx: bool = False   # the paper gives it as "~" or "roughly"
    where: str = ""        # where in the paper it is stated


def _pv(value: float, where: str, approx: bool = False) -> PaperValue:
    return PaperValue(value=value, approx=approx, where=where)


PAPER_TABLE1 = {
    "bc@plain": {"success": _pv(0.367, "Table 1"), "collision": _pv(0.213, "Table 1"),
                 "goal_distance_m": _pv(3.71, "Table 1")},
    "dagger@plain": {"success": _pv(0.523, "Table 1"), "collision": _pv(0.20, "Table 1", True),
                     "goal_distance_m": _pv(2.5, "Table 1", True)},
    "bc@centroid": {"success": _pv(0.807, "Table 1"), "collision": _pv(0.133, "Table 1"),
                    "goal_distance_m": _pv(1.84, "Table 1")},
    "dagger@centroid": {"success": _pv(0.880, "Table 1"), "collision": _pv(0.080, "Table 1"),
                        "goal_distance_m": _pv(1.65, "Table 1")},
}
PAPER_TABLE1_RUNS = 150  # fifty rollouts per object, three objects

# Table 2 (best policy, per object); keyed by a word that identifies the object in a query.
PAPER_TABLE2 = {
    "clock": {"success": _pv(0.90, "Table 2"), "collision": _pv(0.08, "Table 2"), "runs": 50},
    "leafblower": {"success": _pv(0.84, "Table 2"), "collision": _pv(0.04, "Table 2"), "runs": 50},
    "boxes": {"success": _pv(0.90, "Table 2"), "collision": _pv(0.15, "Table 2"), "runs": 41},
}
_PAPER_OBJECT_KEYWORDS = (("clock", "clock"), ("leafblower", "leafblower"),
                          ("leaf blower", "leafblower"), ("box", "boxes"))

PAPER_TABLE3_HARD = {
    IQL_BASELINE: {"success": _pv(0.353, "Table 3"), "collision": _pv(0.471, "Table 3")},
    "iql@full": {"success": _pv(0.647, "Table 3"), "collision": _pv(0.294, "Table 3")},
    "iql@head": {"success": _pv(0.529, "Table 3"), "collision": _pv(0.412, "Table 3")},
}
PAPER_TABLE3_RUNS = 17

# Unseen launches: the text gives only "per-object success close to 90%" for the best policy
# and "roughly 70%" for the full-actor IQL policy; nothing for the other variants.
PAPER_UNSEEN = {
    IQL_BASELINE: {"success": _pv(0.90, "Sec. 5.1 text, per object", True)},
    "iql@full": {"success": _pv(0.70, "Sec. 5.1 text", True)},
}

# DAgger validation curve (Fig. 5): peak 92% at iteration eight, later declining toward 86%.
PAPER_DAGGER_PEAK = _pv(0.92, "Fig. 5")
PAPER_DAGGER_PEAK_ROUND = 8
PAPER_DAGGER_FINAL = _pv(0.86, "Fig. 5", True)


def paper_object(query: str) -> str | None:
    """Which of the paper's three objects a query names (None when it names none of them)."""
    text = query.lower()
    for keyword, name in _PAPER_OBJECT_KEYWORDS:
        if keyword in text:
            return name
    return None


# ---------------------------------------------------------------------------------------
# Rates and summaries
# ---------------------------------------------------------------------------------------

def wilson_interval(count: int, runs: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion count/runs.

    Preferred over the normal approximation because it stays inside [0, 1] and keeps its
    coverage at the small run counts an evaluation here has (17 hard branches, 11 launches).
    """
    if runs <= 0:
        raise ValueError(f"wilson_interval needs runs > 0, got {runs}")
    if not 0 <= count <= runs:
        raise ValueError(f"wilson_interval needs 0 <= count <= runs, got {count} of {runs}")
    p = count / runs
    z2 = z * z
    denom = 1.0 + z2 / runs
    center = (p + z2 / (2.0 * runs)) / denom
    half = z * math.sqrt(p * (1.0 - p) / runs + z2 / (4.0 * runs * runs)) / denom
    # At 0 or all successes the bound is exactly 0 or 1; rounding would otherwise leave 1e-16.
    low = 0.0 if count == 0 else max(0.0, center - half)
    high = 1.0 if count == runs else min(1.0, center + half)
    return low, high


@dataclass(frozen=True)
class Rate:
    """count out of runs, with its Wilson 95% interval; rate is None when runs == 0."""

    count: int
    runs: int

    @property
    def rate(self) -> float | None:
        return self.count / self.runs if self.runs else None

    @property
    def ci95(self) -> tuple[float, float] | None:
        return wilson_interval(self.count, self.runs) if self.runs else None

    def to_dict(self) -> dict:
        ci = self.ci95
        return {"count": self.count, "runs": self.runs, "rate": self.rate,
                "ci95_low": ci[0] if ci else None, "ci95_high": ci[1] if ci else None}


@dataclass(frozen=True)
class Summary:
    """Aggregate of a group of episodes."""

    runs: int
    outcomes: dict[str, int]            # every name in OUTCOMES -> count
    mean_final_distance_m: float | None

    @property
    def success(self) -> Rate:
        return Rate(self.outcomes["success"], self.runs)

    @property
    def collision(self) -> Rate:
        return Rate(self.outcomes["collision"], self.runs)

    def outcome_rate(self, outcome: str) -> Rate:
        return Rate(self.outcomes[outcome], self.runs)

    def to_dict(self) -> dict:
        return {"runs": self.runs, "outcomes": dict(self.outcomes),
                "success": self.success.to_dict(), "collision": self.collision.to_dict(),
                "mean_final_distance_m": self.mean_final_distance_m}


def summarize(rows: Iterable[Mapping]) -> Summary:
    """Counts per outcome and the mean final distance of already-validated episode rows."""
    counts = {name: 0 for name in OUTCOMES}
    distances = []
    for row in rows:
        counts[row["outcome"]] += 1
        distances.append(float(row["final_distance_m"]))
    runs = len(distances)
    mean = math.fsum(distances) / runs if runs else None
    return Summary(runs=runs, outcomes=counts, mean_final_distance_m=mean)


@dataclass(frozen=True)
class TableRow:
    """One row of a report table.

    keys: the identifying columns in display order (e.g. {"policy": "bc@plain"});
    paper: the paper's value per metric ("success", "collision", "goal_distance_m");
    paper_runs: the paper's run count for this row, where it gives one.
    """

    keys: dict[str, str]
    summary: Summary
    paper: dict[str, PaperValue] = field(default_factory=dict)
    paper_runs: int | None = None

    def to_dict(self) -> dict:
        return {"keys": dict(self.keys), **self.summary.to_dict(),
                "paper": {k: {"value": v.value, "approx": v.approx, "where": v.where}
                          for k, v in self.paper.items()},
                "paper_runs": self.paper_runs}


# ---------------------------------------------------------------------------------------
# Input handling
# ---------------------------------------------------------------------------------------

def _as_rows(data, required: Sequence[str], what: str) -> list[dict]:
    """Rows of a pyarrow Table or list of dicts, restricted to (and checked for) `required`."""
    if data is None:
        return []
    if isinstance(data, pa.Table):
        missing = [c for c in required if c not in data.column_names]
        if missing:
            raise ValueError(f"{what} is missing column(s) {missing}; it has {data.column_names}")
        # Select first so that list columns (trajectories) are never converted here.
        return data.select(list(required)).to_pylist()
    if isinstance(data, Mapping) or not isinstance(data, Iterable):
        raise TypeError(f"{what} must be a pyarrow.Table or a list of dicts, got {type(data).__name__}")
    rows = []
    for i, row in enumerate(data):
        if not isinstance(row, Mapping):
            raise TypeError(f"{what} row {i} is a {type(row).__name__}, expected a dict")
        missing = [c for c in required if c not in row]
        if missing:
            raise ValueError(f"{what} row {i} is missing column(s) {missing}")
        rows.append({c: row[c] for c in required})
    return rows


def load_episodes(episodes) -> list[dict]:
    """Validated episode rows (the columns the tables need).

    Raises ValueError on an unknown outcome or regime, success/collision flags that disagree
    with the outcome, or a non-finite final distance: each would silently skew a rate.
    """
    rows = _as_rows(episodes, EPISODE_COLUMNS, "episodes")
    for i, row in enumerate(rows):
        where = f"episodes row {i} (policy {row['policy']!r}, regime {row['regime']!r})"
        if row["outcome"] not in OUTCOMES:
            raise ValueError(f"{where}: unknown outcome {row['outcome']!r}; expected one of {OUTCOMES}")
        if row["regime"] not in REGIMES + VERIFY_REGIMES:
            raise ValueError(f"{where}: unknown regime {row['regime']!r}; expected one of {REGIMES + VERIFY_REGIMES}")
        if bool(row["success"]) != (row["outcome"] == "success"):
            raise ValueError(f"{where}: success={row['success']} disagrees with outcome {row['outcome']!r}")
        if bool(row["collision"]) != (row["outcome"] == "collision"):
            raise ValueError(f"{where}: collision={row['collision']} disagrees with outcome {row['outcome']!r}")
        d = row["final_distance_m"]
        if d is None or not math.isfinite(float(d)):
            raise ValueError(f"{where}: final_distance_m is {d!r}, expected a finite number")
    return rows


JUDGED = ("outcome", "success", "collision", "final_distance_m")  # a protocol's columns the tables read


def protocol_names(episodes) -> list[str]:
    """The protocols an episodes table was judged under (its `outcome@<name>` columns), in order."""
    if isinstance(episodes, pa.Table):
        columns = episodes.column_names
    else:
        episodes = list(episodes or [])
        columns = list(episodes[0]) if episodes else []
    return [c.split("@", 1)[1] for c in columns if c.startswith("outcome@")]


@dataclass(frozen=True)
class Judgement:
    """The episodes as one evaluation protocol judged them: its name, its rules in words, the
    rows (`judged_episodes`) and how many flights its trace could not decide (`exact@` false)."""

    name: str
    rules: str
    rows: list[dict]
    inexact: int = 0


def judged_episodes(episodes, protocol: str) -> list[dict]:
    """Validated episode rows as `protocol` judged them: outcome, success, collision and
    final_distance_m from its `<column>@<protocol>` columns (the evaluate stage's), the rest as
    flown; every table reads them as it reads the flights' own."""
    own = {f"{c}@{protocol}": c for c in JUDGED}
    rows = _as_rows(episodes, [c for c in EPISODE_COLUMNS if c not in JUDGED] + list(own), "episodes")
    return load_episodes([{own.get(k, k): v for k, v in row.items()} for row in rows])


def load_rounds(rounds) -> list[dict]:
    """DAgger round rows sorted by (variant, round)."""
    rows = _as_rows(rounds, ROUND_COLUMNS, "rounds")
    return sorted(rows, key=lambda r: (str(r["variant"]), int(r["round"])))


def load_curves(curves) -> list[dict]:
    """BC loss-curve rows sorted by (variant, phase, epoch)."""
    rows = _as_rows(curves, CURVE_COLUMNS, "curves")
    return sorted(rows, key=lambda r: (str(r["variant"]), str(r["phase"]), int(r["epoch"])))


def _rows(episodes) -> list[dict]:
    # Every table validates its input; on a list of dicts that is a cheap pass, so callers
    # that build several tables convert a pyarrow Table once with load_episodes.
    return load_episodes(episodes)


def evaluation_perception(episodes) -> str | None:
    """The perception backend of the main evaluation: the one value that is not the oracle.

    None when there are no episodes. When only oracle episodes exist, the oracle is the main
    backend. More than one non-oracle backend is ambiguous and raises: pass `perception=`.
    """
    values = sorted({str(r["perception"]) for r in _rows(episodes)})
    if not values:
        return None
    learned = [v for v in values if v != ORACLE_PERCEPTION]
    if not learned:
        return ORACLE_PERCEPTION
    if len(learned) > 1:
        raise ValueError(f"episodes hold several non-oracle perception backends {learned}; "
                         "pass perception= to choose the one the tables report")
    return learned[0]


def _select(rows: list[dict], **conditions) -> list[dict]:
    return [r for r in rows if all(r[k] == v for k, v in conditions.items())]


def _main(rows: list[dict], perception: str | None) -> str | None:
    return perception if perception is not None else evaluation_perception(rows)


def _ordered_policies(rows: list[dict], preferred: Sequence[str]) -> list[str]:
    present = sorted({str(r["policy"]) for r in rows} - set(preferred))
    return list(preferred) + present


def _objects(rows: list[dict]) -> list[str]:
    return sorted({str(r["query"]) for r in rows})


# ---------------------------------------------------------------------------------------
# Tables
# ---------------------------------------------------------------------------------------

def table1_seen(episodes, *, perception: str | None = None,
                policies: Sequence[str] = TABLE1_POLICIES) -> list[TableRow]:
    """Table 1: success, collision and mean final distance per variant on the seen regime."""
    rows = _rows(episodes)
    perception = _main(rows, perception)
    out = []
    for policy in policies:
        sel = _select(rows, policy=policy, regime="seen", perception=perception)
        out.append(TableRow(keys={"policy": policy}, summary=summarize(sel),
                            paper=dict(PAPER_TABLE1.get(policy, {})),
                            paper_runs=PAPER_TABLE1_RUNS if policy in PAPER_TABLE1 else None))
    return out


def table2_per_object(episodes, policy: str, *, regime: str = "seen",
                      perception: str | None = None) -> list[TableRow]:
    """Table 2: per-object success, collision and runs of one policy (the best one).

    Objects are every query that appears anywhere in the episodes, so an object the policy
    was never evaluated on shows as an n/a row instead of disappearing.
    """
    rows = _rows(episodes)
    perception = _main(rows, perception)
    out = []
    for query in _objects(rows):
        sel = _select(rows, policy=policy, regime=regime, perception=perception, query=query)
        paper = PAPER_TABLE2.get(paper_object(query) or "", {}) if regime == "seen" else {}
        out.append(TableRow(keys={"object": query}, summary=summarize(sel),
                            paper={k: v for k, v in paper.items() if k != "runs"},
                            paper_runs=paper.get("runs")))
    return out


def table3_hard(episodes, *, baseline: str = IQL_BASELINE,
                perception: str | None = None, regime: str = "hard") -> list[TableRow]:
    """Table 3: the DAgger baseline and IQL (full, head) on the hard branches: `hard` re-flies
    the starts that selected them, `hard_heldout` flies fresh starts of the same branches."""
    rows = _rows(episodes)
    perception = _main(rows, perception)
    out = []
    for policy in (baseline,) + IQL_POLICIES:
        sel = _select(rows, policy=policy, regime=regime, perception=perception)
        paper_key = IQL_BASELINE if policy == baseline else policy
        out.append(TableRow(keys={"policy": policy}, summary=summarize(sel),
                            paper=dict(PAPER_TABLE3_HARD.get(paper_key, {})),
                            paper_runs=PAPER_TABLE3_RUNS))
    return out


def table3_unseen(episodes, *, baseline: str = IQL_BASELINE,
                  perception: str | None = None) -> list[TableRow]:
    """IQL (full, head) against the DAgger baseline on the unseen launches, all objects."""
    rows = _rows(episodes)
    perception = _main(rows, perception)
    out = []
    for policy in (baseline,) + IQL_POLICIES:
        sel = _select(rows, policy=policy, regime="unseen", perception=perception)
        paper_key = IQL_BASELINE if policy == baseline else policy
        out.append(TableRow(keys={"policy": policy}, summary=summarize(sel),
                            paper=dict(PAPER_UNSEEN.get(paper_key, {}))))
    return out


ALL_OBJECTS = "all objects"


def unseen_table(episodes, *, policies: Sequence[str] | None = None,
                 perception: str | None = None) -> list[TableRow]:
    """Unseen launches per variant x object, each variant followed by its all-objects row."""
    rows = _rows(episodes)
    perception = _main(rows, perception)
    policies = list(policies) if policies is not None else _ordered_policies(rows, ALL_POLICIES)
    objects = _objects(rows)
    out = []
    for policy in policies:
        evaluated = bool(_select(rows, policy=policy, regime="unseen", perception=perception))
        # A variant this run did not evaluate gets one n/a row, not one per object.
        for query in objects if evaluated else ():
            sel = _select(rows, policy=policy, regime="unseen", perception=perception, query=query)
            paper = {}
            if policy == IQL_BASELINE:
                paper = dict(PAPER_UNSEEN[IQL_BASELINE])  # "per-object success close to 90%"
            out.append(TableRow(keys={"policy": policy, "object": query},
                                summary=summarize(sel), paper=paper))
        sel = _select(rows, policy=policy, regime="unseen", perception=perception)
        paper = dict(PAPER_UNSEEN.get(policy, {}))
        out.append(TableRow(keys={"policy": policy, "object": ALL_OBJECTS},
                            summary=summarize(sel), paper=paper))
    return out


def perception_table(episodes, policy: str, *, learned: str | None = None,
                     oracle: str = ORACLE_PERCEPTION,
                     regimes: Sequence[str] = ("seen", "unseen")) -> list[TableRow]:
    """One policy with the learned heatmaps and with the oracle (similarity) heatmaps."""
    rows = _rows(episodes)
    learned = _main(rows, learned)
    backends = [learned] if learned == oracle else [learned, oracle]
    out = []
    for regime in regimes:
        for backend in backends:
            if backend is None:
                continue
            sel = _select(rows, policy=policy, regime=regime, perception=backend)
            role = "oracle" if backend == oracle else "learned"
            out.append(TableRow(keys={"regime": regime, "heatmaps": f"{role} ({backend})"},
                                summary=summarize(sel)))
    return out


def perception_gap(episodes, policy: str, regime: str, *, learned: str | None = None,
                   oracle: str = ORACLE_PERCEPTION) -> dict | None:
    """How much of a policy's failure the oracle heatmaps remove on one regime.

    Returns learned and oracle success rates, their difference, and the share of the learned
    backend's failures that the oracle turns into successes (difference / learned failure
    rate, 0 when the oracle does worse); None when either side has no episodes or the
    learned backend never fails.
    """
    rows = _rows(episodes)
    learned = _main(rows, learned)
    if learned is None or learned == oracle:
        return None
    a = summarize(_select(rows, policy=policy, regime=regime, perception=learned)).success
    b = summarize(_select(rows, policy=policy, regime=regime, perception=oracle)).success
    if a.rate is None or b.rate is None:
        return None
    failure = 1.0 - a.rate
    # An oracle that does worse removes no failures; a negative share would read as a fraction.
    return {"learned": a, "oracle": b, "difference": b.rate - a.rate,
            "failure_share_removed": max(0.0, b.rate - a.rate) / failure if failure > 0 else None}


def outcome_breakdown(episodes, *, regime: str = "seen", perception: str | None = None,
                      policies: Sequence[str] | None = None) -> list[TableRow]:
    """Outcome counts (success / collision / out_of_sight / timeout) per variant."""
    rows = _rows(episodes)
    perception = _main(rows, perception)
    policies = list(policies) if policies is not None else _ordered_policies(rows, ALL_POLICIES)
    return [TableRow(keys={"policy": p},
                     summary=summarize(_select(rows, policy=p, regime=regime, perception=perception)))
            for p in policies]


def episode_counts(episodes) -> list[dict]:
    """How many episodes each (policy, regime, perception) has, sorted; for the run summary."""
    counts: dict[tuple[str, str, str], int] = {}
    for r in _rows(episodes):
        key = (str(r["policy"]), str(r["regime"]), str(r["perception"]))
        counts[key] = counts.get(key, 0) + 1
    order = {p: i for i, p in enumerate(ALL_POLICIES)}
    keys = sorted(counts, key=lambda k: (order.get(k[0], len(order)), k[0],
                                         (REGIMES + VERIFY_REGIMES).index(k[1]), k[2]))
    return [{"policy": k[0], "regime": k[1], "perception": k[2], "episodes": counts[k]}
            for k in keys]


def dagger_summary(rounds) -> list[dict]:
    """Per DAgger variant: rounds run, the chosen round, the peak and the last round."""
    rows = load_rounds(rounds)
    out = []
    for variant in sorted({str(r["variant"]) for r in rows}):
        sel = [r for r in rows if r["variant"] == variant]
        chosen = [r for r in sel if bool(r["chosen"])]
        if len(chosen) > 1:
            raise ValueError(f"rounds for variant {variant!r} mark {len(chosen)} rounds as chosen; expected one")
        # The first round with the highest validation success: ties go to the earlier round.
        peak = max(sel, key=lambda r: (float(r["val_success"]), -int(r["round"])))
        last = sel[-1]
        out.append({
            "variant": variant,
            "rounds": len(sel),
            "chosen_round": int(chosen[0]["round"]) if chosen else None,
            "chosen_val_success": float(chosen[0]["val_success"]) if chosen else None,
            "chosen_val_collision": float(chosen[0]["val_collision"]) if chosen else None,
            "peak_round": int(peak["round"]),
            "peak_val_success": float(peak["val_success"]),
            "last_round": int(last["round"]),
            "last_val_success": float(last["val_success"]),
            "samples": int(last["samples"]),
        })
    return out


def bc_summary(curves) -> list[dict]:
    """Per BC variant and phase: epochs and the final and best validation loss."""
    rows = load_curves(curves)
    out = []
    keys = sorted({(str(r["variant"]), str(r["phase"])) for r in rows})
    for variant, phase in keys:
        sel = [r for r in rows if r["variant"] == variant and r["phase"] == phase]
        best = min(sel, key=lambda r: (float(r["val_loss"]), int(r["epoch"])))
        out.append({"variant": variant, "phase": phase, "epochs": len(sel),
                    "final_train_loss": float(sel[-1]["train_loss"]),
                    "final_val_loss": float(sel[-1]["val_loss"]),
                    "best_val_loss": float(best["val_loss"]), "best_epoch": int(best["epoch"])})
    return out
