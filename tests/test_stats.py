"""The statistical tests of cbfverify.stats against published values and scipy, and on broken input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as st

from cbfverify import stats
from cbfverify.errors import InvalidArgument
from tests.tolerances import TOL

# Newcombe (1998), Statistics in Medicine 17:873-890, Table II, method 10 (hybrid score, no
# continuity correction): (k1, n1, k2, n2) -> published 95% limits, printed to 4 decimals.
NEWCOMBE_TABLE_II = [
    ((56, 70, 48, 80), (0.0524, 0.3339)),
    ((9, 10, 3, 10), (0.1705, 0.8090)),
    ((6, 7, 2, 7), (0.0582, 0.8062)),
    ((5, 56, 0, 29), (-0.0381, 0.1926)),
    ((0, 10, 0, 20), (-0.1611, 0.2775)),
    ((10, 10, 0, 20), (0.6791, 1.0000)),
]


@pytest.mark.parametrize(("counts", "limits"), NEWCOMBE_TABLE_II)
def test_newcombe_matches_the_published_table(counts: tuple[int, int, int, int], limits: tuple[float, float]) -> None:
    ci = stats.newcombe_interval(*counts)
    assert ci.low == pytest.approx(limits[0], abs=TOL["published_4_decimals"])
    assert ci.high == pytest.approx(limits[1], abs=TOL["published_4_decimals"])


def test_wilson_is_scipys() -> None:
    ci = stats.wilson_interval(6944, 10_000)
    ref = st.binomtest(6944, 10_000).proportion_ci(method="wilson")
    assert (ci.low, ci.high) == (ref.low, ref.high)


def test_compare_proportions_decides_by_the_difference_interval() -> None:
    # The case: 68.99% of 50,000 against the paper's 6944/10,000. Our own Wilson
    # interval [68.58, 69.39] excludes 69.44, yet the difference of two estimates is compatible.
    ours = stats.wilson_interval(34_495, 50_000)
    assert not ours.contains(0.6944)
    res = stats.compare_proportions(34_495, 50_000, 6944, 10_000)
    assert res.verdict == "reproduced" and res.interval is not None and res.interval.contains(0.0)
    assert "Newcombe" in res.statement and res.detectable is not None and 0 < res.detectable < 0.05
    # A real difference of 5 points is significant.
    far = stats.compare_proportions(6444, 10_000, 6944, 10_000)
    assert far.verdict == "not-reproduced" and far.interval is not None and far.interval.high < 0


def test_compare_proportions_rejects_broken_input() -> None:
    with pytest.raises(InvalidArgument, match="k"):
        stats.compare_proportions(11, 10, 1, 10)
    with pytest.raises(InvalidArgument, match="n_ref"):
        stats.compare_proportions(1, 10, 1, 0)
    with pytest.raises(InvalidArgument, match="confidence"):
        stats.compare_proportions(1, 10, 1, 10, confidence=1.5)


@pytest.mark.parametrize("confidence", [0.95, 0.99])
def test_detectable_differences_are_the_two_sided_formulas_of_the_docstrings(confidence: float) -> None:
    """``detectable`` is (z_{1-alpha/2} + z_P) times the standard error, by scipy's normal quantiles.

    Mutant caught: a one-sided z_{1-alpha} in place of z_{1-alpha/2} (in either test) passed every
    test, which only bounded ``detectable`` loosely. At alpha = 0.05 that changes the factor from
    1.960 + 0.842 = 2.802 to 1.645 + 0.842 = 2.486, 11 % smaller: far beyond the formulas' rounding.
    The docstrings' formulas, for two rates: sqrt(pbar (1 - pbar) (1/n + 1/n_ref)) at the pooled
    rate; for two means: Welch's s_e = sqrt(s^2/n + s_ref^2/n_ref).
    """
    alpha = 1 - confidence
    z = st.norm.ppf(1 - alpha / 2) + st.norm.ppf(stats.POWER)
    k, n, k_ref, n_ref = 34_495, 50_000, 6944, 10_000
    pbar = (k + k_ref) / (n + n_ref)
    res = stats.compare_proportions(k, n, k_ref, n_ref, confidence=confidence)
    assert res.detectable == pytest.approx(z * math.sqrt(pbar * (1 - pbar) * (1 / n + 1 / n_ref)),
                                           rel=TOL["scipy_same_formula_rel"])
    sd, n1, sd_ref, n2 = 0.3, 400, 0.5, 150
    welch = stats.compare_means(1.2, sd, n1, 1.25, n2, ref_sd=sd_ref, confidence=confidence)
    assert welch.detectable == pytest.approx(z * math.sqrt(sd**2 / n1 + sd_ref**2 / n2),
                                             rel=TOL["scipy_same_formula_rel"])


def test_welch_matches_scipy_on_raw_samples() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.normal(1.2, 0.3, 400), rng.normal(1.25, 0.5, 150)
    res = stats.compare_means(float(a.mean()), float(a.std(ddof=1)), a.size, float(b.mean()), b.size,
                              ref_sd=float(b.std(ddof=1)))
    ref = st.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    lo, hi = res.extra["welch_interval"]
    assert lo == pytest.approx(ref.low, rel=TOL["scipy_same_formula_rel"])
    assert hi == pytest.approx(ref.high, rel=TOL["scipy_same_formula_rel"])
    assert res.verdict == ("reproduced" if ref.low <= 0 <= ref.high else "not-reproduced")


def test_welch_rounding_and_assumed_sd() -> None:
    # 1.2130 vs a paper's "1.21" (= [1.205, 1.215]): with a tiny standard error only the
    # rounding half-width makes them compatible; 1.2200 is not.
    ok = stats.compare_means(1.2130, 0.01, 10_000, 1.21, 9961, ref_decimals=2)
    bad = stats.compare_means(1.2200, 0.01, 10_000, 1.21, 9961, ref_decimals=2)
    assert ok.verdict == "reproduced" and bad.verdict == "not-reproduced"
    assert ok.extra["ref_sd_assumed"] and "assumed equal" in ok.statement
    # The statement prints the interval decided on, the widened one (as the evidence column does).
    assert f"[{ok.interval.low:+.4f}, {ok.interval.high:+.4f}]" in ok.statement
    assert "including +-0.005 for the printed 2 decimals" in ok.statement
    with pytest.raises(InvalidArgument, match="n_ref"):
        stats.compare_means(1.0, 0.1, 10, 1.0, 1)
    with pytest.raises(InvalidArgument, match="mean"):
        stats.compare_means(math.nan, 0.1, 10, 1.0, 10)


def test_violation_bound_is_clopper_pearson_and_rule_of_three() -> None:
    n = 10_000_000
    res = stats.violation_bound(n, 0, distribution="the box distribution")
    assert res.interval is not None
    assert res.interval.high == pytest.approx(1 - 0.05 ** (1 / n), rel=TOL["scipy_same_formula_rel"])
    assert res.interval.high == pytest.approx(3 / n, rel=0.01)  # rule of three: -ln(0.05) = 2.996
    assert "p_violation < 3e-07 at 95% over the box distribution" in res.statement
    hit = stats.violation_bound(100, 3, distribution="x")
    assert hit.verdict == "refuted" and hit.interval is not None and hit.interval.contains(0.03)
    # The exact two-sided 95% Clopper-Pearson interval of 3/100 (beta quantiles; a mutation review:
    # the interval at 50 % passed): [0.00623, 0.08518].
    assert (hit.interval.low, hit.interval.high) == pytest.approx((0.0062300, 0.0851761), rel=1e-4)
    with pytest.raises(InvalidArgument, match="violations"):
        stats.violation_bound(10, 11, distribution="x")


def test_existence_is_never_negative() -> None:
    found = stats.existence(3, 1000, rechecked=True, distribution="grazing states")
    assert found.verdict == "reproduced"
    none = stats.existence(0, 1000, rechecked=True, distribution="grazing states")
    assert none.verdict == "inconclusive" and "1,000" in none.statement
    unchecked = stats.existence(2, 1000, rechecked=False, distribution="grazing states")
    assert unchecked.verdict == "inconclusive"
    with pytest.raises(InvalidArgument, match="positive"):
        stats.existence(1, 10, rechecked=True, distribution="x", positive="refuted")


def test_median_interval_is_the_order_statistic_interval() -> None:
    assert stats.min_repeats(0.95) == 6  # 1 - 2/2^6 = 0.969 >= 0.95 > 1 - 2/2^5
    r = [820.0, 1120.0, 900.0, 870.0, 950.0, 990.0, 1010.0]
    res = stats.ratio_in_band(r, 250, 1000)
    assert res.interval is not None
    # k = 7: the 95% interval is [r_(1), r_(7)] (coverage 1 - 2/128); it straddles 1000.
    assert (res.interval.low, res.interval.high) == (820.0, 1120.0) and res.verdict == "inconclusive"
    k = 20  # reference: the largest j with binomial coverage 1 - 2 F(j - 1) >= 0.95
    j = max(j for j in range(1, k // 2 + 1) if 1 - 2 * st.binom.cdf(j - 1, k, 0.5) >= 0.95)
    xs = np.sort(np.random.default_rng(1).uniform(400, 600, k))
    res = stats.ratio_in_band(xs, 250, 1000)
    assert res.interval is not None and (res.interval.low, res.interval.high) == (xs[j - 1], xs[k - j])
    assert res.verdict == "reproduced"
    assert stats.ratio_in_band([1500.0] * 6, 250, 1000).verdict == "not-reproduced"


def test_median_interval_rejects_broken_input() -> None:
    with pytest.raises(InvalidArgument, match="at least 6"):
        stats.ratio_in_band([500.0] * 5, 250, 1000)
    with pytest.raises(InvalidArgument, match="ratios"):
        stats.ratio_in_band([500.0, -1.0, 500, 500, 500, 500], 250, 1000)
    with pytest.raises(InvalidArgument, match="band"):
        stats.ratio_in_band([500.0] * 6, 1000, 250)


def test_a_test_without_power_says_so_and_detectable_differences_read_as_numbers() -> None:
    # One trial against 10,000 at a rate near 1/2: the smallest detectable difference exceeds the 100 points two
    # rates can differ by ("detects |difference| >= 1.4e+02 points" before).
    weak = stats.compare_proportions(1, 1, 6943, 10_000)
    assert "no power" in weak.statement and "e+" not in weak.statement, weak.statement
    strong = stats.compare_proportions(6943, 10_000, 9961, 10_000)
    assert "detects |difference| >= " in strong.statement and "no power" not in strong.statement
    assert "e+" not in stats.compare_means(1.2, 50.0, 10, 1.21, 9961).statement
