"""The paired comparison of two modes' success (policy.evaluate): McNemar's exact test and Newcombe's interval."""

from __future__ import annotations

import numpy as np
import pytest
from statsmodels.stats.contingency_tables import mcnemar
from statsmodels.stats.proportion import confint_proportions_2indep

from policy.evaluate import mcnemar_exact_p, paired_difference_interval
from policy.runtime.results import paired_vs


@pytest.mark.parametrize("b,c", [(0, 0), (0, 6), (2, 6), (5, 5), (1, 12), (9, 3)])
def test_mcnemar_matches_statsmodels(b: int, c: int) -> None:
    expected = mcnemar([[40, b], [c, 3]], exact=True).pvalue
    assert mcnemar_exact_p(b, c) == pytest.approx(expected, rel=1e-9)


def test_uncorrelated_table_gives_the_independent_newcombe_interval() -> None:
    # a*d == b*c: the outcomes are uncorrelated, the paired interval must equal the unpaired score interval
    a, b, c, d = 20, 10, 20, 10
    n = a + b + c + d
    lo, hi = paired_difference_interval(a, b, c, d)
    ref = confint_proportions_2indep(a + b, n, a + c, n, method="newcomb", compare="diff")
    assert (lo, hi) == pytest.approx(ref, abs=1e-4)  # statsmodels' z is 1.95996..., ours 1.96


def test_pairing_narrows_the_interval_of_correlated_outcomes() -> None:
    # 150 episodes, the two modes agree on all but 6 (2 won, 4 lost): correlated outcomes
    lo, hi = paired_difference_interval(138, 2, 4, 6)
    n = 150
    ulo, uhi = confint_proportions_2indep(140, n, 142, n, method="newcomb", compare="diff")
    assert lo < -2 / n < hi
    assert hi - lo < 0.75 * (uhi - ulo)
    # identical outcomes: zero difference, an interval around it
    lo, hi = paired_difference_interval(140, 0, 0, 10)
    assert lo < 0 < hi


def test_interval_covers_the_true_difference_about_95_percent_of_the_time() -> None:
    rng = np.random.default_rng(0)
    n, reps, covered = 150, 2000, 0
    # a shared per-episode difficulty makes the outcomes correlated, as two modes on one seed are
    p_a, p_b = 0.95, 0.97
    for _ in range(reps):
        u = rng.random(n)
        flip = rng.random(n) < 0.3  # 30% of episodes draw mode a's outcome independently
        ua = np.where(flip, rng.random(n), u)
        sa, sb = ua < p_a, u < p_b
        a = int(np.sum(sa & sb))
        b = int(np.sum(sa & ~sb))
        c = int(np.sum(~sa & sb))
        lo, hi = paired_difference_interval(a, b, c, n - a - b - c)
        covered += lo <= p_a - p_b <= hi
    assert 0.92 <= covered / reps <= 0.985


def test_paired_vs_matches_episodes_by_inference_and_env_seed() -> None:
    def ep(sample_seed: int, seed: int, success: bool) -> dict:
        return {"sample_seed": sample_seed, "seed": seed, "success": success}

    mode = [ep(0, 1, True), ep(0, 2, False), ep(1, 1, True), ep(1, 9, True)]
    ref = [ep(1, 1, False), ep(0, 2, True), ep(0, 1, True), ep(0, 5, False)]
    out = paired_vs(mode, ref)
    assert out is not None
    assert (out["pairs"], out["both"], out["only_this"], out["only_reference"], out["neither"]) == (3, 1, 1, 1, 0)
    assert out["diff_points"] == 0.0 and out["mcnemar_p"] == 1.0
    assert paired_vs([ep(3, 3, True)], ref) is None
