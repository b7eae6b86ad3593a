import numpy as np
import pytest
from scipy import stats as scipy_stats

from singer.report.stats import (compare, format_p, mcnemar_exact, pair_outcomes, stratified_bootstrap_mean,
                                 summarize_seeds)


def _pairs(a_only, b_only, both=0, neither=0):
    a = [True] * a_only + [False] * b_only + [True] * both + [False] * neither
    b = [False] * a_only + [True] * b_only + [True] * both + [False] * neither
    return a, b


@pytest.mark.parametrize("a_only, b_only, p", [
    (5, 0, 2 / 32),            # 2 * (1/2)^5
    (6, 0, 2 / 64),            # the smallest one-sided sweep that is significant
    (3, 1, 2 * 5 / 16),        # 2 * (C(4,0) + C(4,1)) / 2^4
    (1, 0, 1.0),               # one discordant pair: 2 * 1/2
    (0, 0, 1.0),               # all concordant: no evidence either way
    (10, 10, 1.0),             # balanced: capped at 1
    (2, 9, 2 * (1 + 11 + 55) / 2048),
])
def test_exact_mcnemar_against_hand_computed_values(a_only, b_only, p):
    a, b = _pairs(a_only, b_only, both=4, neither=3)
    test = mcnemar_exact(a, b)
    assert (test.a_only, test.b_only, test.pairs) == (a_only, b_only, a_only + b_only + 7)
    assert test.p_value == pytest.approx(p, rel=1e-12)
    assert test.difference == pytest.approx((a_only - b_only) / test.pairs)


def test_exact_mcnemar_agrees_with_scipy_binomtest():
    rng = np.random.default_rng(0)
    for _ in range(20):
        a_only, b_only = (int(x) for x in rng.integers(0, 30, 2))
        if a_only + b_only == 0:
            continue
        a, b = _pairs(a_only, b_only)
        expected = scipy_stats.binomtest(a_only, a_only + b_only, 0.5).pvalue
        assert mcnemar_exact(a, b).p_value == pytest.approx(expected, rel=1e-9)


def test_mcnemar_rejects_unpaired_input():
    with pytest.raises(ValueError, match="paired"):
        mcnemar_exact([True, False], [True])


def test_pairs_align_on_common_starts():
    a = {("s", 1): True, ("s", 2): False, ("s", 3): True}
    b = {("s", 3): False, ("s", 1): True, ("s", 9): True}
    xa, xb, keys = pair_outcomes(a, b)
    assert keys == [("s", 1), ("s", 3)]
    assert xa.tolist() == [True, True] and xb.tolist() == [True, False]


def test_stratified_bootstrap_keeps_constant_seeds_constant():
    mean, low, high = stratified_bootstrap_mean({0: [1, 1, 1], 1: [0, 0, 0, 0]})
    assert (mean, low, high) == (0.5, 0.5, 0.5)


def test_stratified_bootstrap_on_a_two_outcome_seed():
    # One seed with outcomes {1, 0}: the resampled mean is 0, 1/2 or 1 with probabilities 1/4, 1/2, 1/4,
    # so the central 95 % interval spans [0, 1].
    mean, low, high = stratified_bootstrap_mean({7: [1, 0]}, resamples=4000)
    assert mean == 0.5 and low == 0.0 and high == 1.0
    again = stratified_bootstrap_mean({7: [1, 0]}, resamples=4000)
    assert again == (mean, low, high)  # deterministic


def test_stratified_bootstrap_weighs_seeds_equally():
    # Seed 0: 1 of 10; seed 1: 9 of 10 but flown 10x as often would dominate a pooled rate.
    data = {0: [1] + [0] * 9, 1: [1] * 90 + [0] * 10}
    mean, low, high = stratified_bootstrap_mean(data)
    assert mean == pytest.approx((0.1 + 0.9) / 2)
    assert low < mean < high
    s = summarize_seeds(data)
    assert s.per_seed == {0: (1, 10), 1: (90, 100)}
    assert s.pooled == pytest.approx(91 / 110) and s.pooled_low < s.pooled < s.pooled_high
    with pytest.raises(ValueError, match="at least one"):
        stratified_bootstrap_mean({0: []})


def _seeded(per_seed):
    """{seed: (a_only, b_only, both, neither)} -> two {seed: {start: success}} maps."""
    out_a, out_b = {}, {}
    for seed, counts in per_seed.items():
        a, b = _pairs(*counts)
        out_a[seed] = {i: x for i, x in enumerate(a)}
        out_b[seed] = {i: x for i, x in enumerate(b)}
    return out_a, out_b


def test_a_claim_needs_p_below_005_and_a_majority_of_seeds():
    a, b = _seeded({0: (4, 0, 5, 5), 1: (3, 0, 5, 5), 2: (2, 1, 5, 5)})  # 9 vs 1, ahead in 3 of 3
    verdict = compare("dagger", "bc", a, b)
    assert verdict.test.a_only == 9 and verdict.test.b_only == 1
    assert verdict.test.p_value == pytest.approx(2 * 11 / 1024)
    assert verdict.significant and verdict.sentence().startswith("dagger beats bc (")
    # The same pooled counts, but ahead in only one seed of three: no claim.
    a, b = _seeded({0: (9, 0, 5, 5), 1: (0, 1, 5, 5), 2: (0, 0, 5, 5)})
    verdict = compare("dagger", "bc", a, b)
    assert verdict.test.p_value < 0.05 and verdict.seeds_ahead == 1 and not verdict.significant
    assert "not significant" in verdict.sentence()
    # B ahead: the sentence names B as the winner.
    a, b = _seeded({0: (0, 4, 5, 5), 1: (0, 4, 5, 5)})
    verdict = compare("iql", "dagger", a, b)
    assert verdict.significant and verdict.sentence().startswith("dagger beats iql (8 vs 0 discordant")
    assert "p = 0.008; ahead in 2 of 2 seeds" in verdict.sentence()
    # All concordant.
    a, b = _seeded({0: (0, 0, 5, 5)})
    verdict = compare("x", "y", a, b)
    assert verdict.test.p_value == 1.0 and not verdict.significant


def test_format_p():
    assert format_p(0.0004) == "< 0.001" and format_p(0.0312) == "0.031"
