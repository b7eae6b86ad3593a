"""Paired statistics for policy comparisons: exact McNemar, a seed-stratified bootstrap, and
the rule that turns a test into a sentence.

Every variant flies the same starts, so two variants' outcomes on one start are a pair. Only
the discordant pairs carry information about which variant is better: b = starts where A
succeeds and B fails, c = the reverse. Under the null hypothesis (no difference) each
discordant pair goes either way with probability 1/2, so b ~ Binomial(b + c, 1/2). The exact
two-sided p-value is min(1, 2 P(X <= min(b, c))). The chi-square approximation is not used,
because the counts here are small.

Seeds are strata. The mean over seeds gets a bootstrap interval that resamples starts within
each seed, so a seed's weight never changes. The pooled rate keeps its Wilson interval
(`singer.report.tables.wilson_interval`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from singer.report.tables import wilson_interval

ALPHA = 0.05


def _binomial_cdf_half(k: int, n: int) -> float:
    """P(X <= k) for X ~ Binomial(n, 1/2), exactly (integers, then one division)."""
    if k < 0:
        return 0.0
    if k >= n:
        return 1.0
    return sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n


@dataclass(frozen=True)
class McNemar:
    """Exact McNemar test of A against B on paired binary outcomes."""

    pairs: int       # starts flown by both
    a_only: int      # b: A succeeded, B did not
    b_only: int      # c: B succeeded, A did not
    p_value: float   # exact two-sided

    @property
    def discordant(self) -> int:
        return self.a_only + self.b_only

    @property
    def difference(self) -> float:
        """Paired difference in success rate, A minus B (0 when there are no pairs)."""
        return (self.a_only - self.b_only) / self.pairs if self.pairs else 0.0


def mcnemar_exact(a: Sequence[bool], b: Sequence[bool]) -> McNemar:
    """Exact McNemar test. `a[i]` and `b[i]` are the two variants' outcomes on start i."""
    a = np.asarray(a, dtype=bool)
    b = np.asarray(b, dtype=bool)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired outcomes must be two 1-d arrays of one length, got {a.shape} and {b.shape}")
    a_only = int(np.sum(a & ~b))
    b_only = int(np.sum(~a & b))
    n = a_only + b_only
    p = 1.0 if n == 0 else min(1.0, 2.0 * _binomial_cdf_half(min(a_only, b_only), n))
    return McNemar(pairs=int(a.size), a_only=a_only, b_only=b_only, p_value=p)


def pair_outcomes(a: Mapping, b: Mapping) -> tuple[np.ndarray, np.ndarray, list]:
    """Align two {start identity: success} maps on their common starts, sorted by identity."""
    common = sorted(set(a) & set(b), key=repr)
    return (np.array([bool(a[k]) for k in common], dtype=bool),
            np.array([bool(b[k]) for k in common], dtype=bool), common)


@dataclass(frozen=True)
class SeedSummary:
    """One variant over seeds: per-seed rates, the pooled rate with its Wilson interval, and
    the mean over seeds with a seed-stratified bootstrap interval."""

    per_seed: dict       # seed -> (successes, runs)
    pooled: float
    pooled_low: float
    pooled_high: float
    mean: float
    mean_low: float
    mean_high: float


def stratified_bootstrap_mean(outcomes_by_seed: Mapping, *, resamples: int = 2000, seed: int = 0,
                              level: float = 0.95) -> tuple[float, float, float]:
    """Mean over seeds of each seed's success rate, with a percentile bootstrap interval.

    Each resample draws every seed's outcomes with replacement from that seed only. That keeps
    the design (each seed weighs the same) and reflects only the within-seed sampling error.
    A seed whose outcomes are all equal contributes no spread. Deterministic for `seed`.
    """
    groups = [np.asarray(v, dtype=float) for _, v in sorted(outcomes_by_seed.items(), key=lambda kv: repr(kv[0]))]
    if not groups or any(g.size == 0 for g in groups):
        raise ValueError("every seed needs at least one outcome")
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    mean = float(np.mean([g.mean() for g in groups]))
    rng = np.random.default_rng([int(seed), 0xB007])
    draws = np.zeros(int(resamples))
    for g in groups:
        idx = rng.integers(0, g.size, size=(int(resamples), g.size))
        draws += g[idx].mean(axis=1)
    draws /= len(groups)
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(draws, [tail, 1.0 - tail])
    return mean, float(low), float(high)


def summarize_seeds(outcomes_by_seed: Mapping, **bootstrap) -> SeedSummary:
    """A `SeedSummary` of {seed: sequence of success booleans}."""
    per_seed = {s: (int(np.sum(v)), int(len(v))) for s, v in outcomes_by_seed.items()}
    wins = sum(k for k, _ in per_seed.values())
    runs = sum(n for _, n in per_seed.values())
    low, high = wilson_interval(wins, runs)
    mean, mlow, mhigh = stratified_bootstrap_mean(outcomes_by_seed, **bootstrap)
    return SeedSummary(per_seed=per_seed, pooled=wins / runs, pooled_low=low, pooled_high=high,
                       mean=mean, mean_low=mlow, mean_high=mhigh)


@dataclass(frozen=True)
class Verdict:
    """Whether "A beats B" may be said: p < alpha on the pooled pairs, and A ahead in a strict
    majority of the seeds. Otherwise the difference is reported as not significant."""

    a: str
    b: str
    test: McNemar
    seeds_ahead: int     # seeds where A's paired difference is > 0
    seeds_behind: int    # seeds where it is < 0
    seeds: int

    @property
    def significant(self) -> bool:
        return self.test.p_value < ALPHA and self.direction != 0 and self.majority_agrees

    @property
    def direction(self) -> int:
        return int(np.sign(self.test.a_only - self.test.b_only))

    @property
    def majority_agrees(self) -> bool:
        agreeing = self.seeds_ahead if self.direction > 0 else self.seeds_behind
        return agreeing * 2 > self.seeds

    def sentence(self) -> str:
        t = self.test
        p = format_p(t.p_value)
        p_text = f"p {p}" if p.startswith("<") else f"p = {p}"
        if self.significant:
            if self.direction > 0:
                winner, loser, wins, losses, ahead = self.a, self.b, t.a_only, t.b_only, self.seeds_ahead
            else:
                winner, loser, wins, losses, ahead = self.b, self.a, t.b_only, t.a_only, self.seeds_behind
            return (f"{winner} beats {loser} ({wins} vs {losses} discordant of {t.pairs} paired starts, "
                    f"exact McNemar {p_text}; ahead in {ahead} of {self.seeds} seeds).")
        return (f"{self.a} vs {self.b}: the difference is not significant ({t.a_only} vs {t.b_only} discordant of "
                f"{t.pairs} paired starts, exact McNemar {p_text}; {self.a} ahead in {self.seeds_ahead} and "
                f"behind in {self.seeds_behind} of {self.seeds} seeds).")


def compare(a: str, b: str, outcomes_a: Mapping, outcomes_b: Mapping) -> Verdict:
    """The paired comparison of variants a and b over seeds. The outcome maps are
    {seed: {start identity: success}}; only starts that both variants flew in a seed count."""
    pooled_a, pooled_b = [], []
    ahead = behind = 0
    seeds = sorted(set(outcomes_a) & set(outcomes_b), key=repr)
    for s in seeds:
        xa, xb, _ = pair_outcomes(outcomes_a[s], outcomes_b[s])
        pooled_a.append(xa)
        pooled_b.append(xb)
        diff = int(np.sum(xa & ~xb)) - int(np.sum(~xa & xb))
        ahead += diff > 0
        behind += diff < 0
    test = mcnemar_exact(np.concatenate(pooled_a) if pooled_a else np.zeros(0, bool),
                         np.concatenate(pooled_b) if pooled_b else np.zeros(0, bool))
    return Verdict(a=a, b=b, test=test, seeds_ahead=ahead, seeds_behind=behind, seeds=len(seeds))


def format_p(p: float) -> str:
    return "< 0.001" if p < 0.001 else f"{p:.3f}"
