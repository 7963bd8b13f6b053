"""Statistics against known distributions and scipy as an oracle."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats as sps

from profiler.stats import (
    DEPENDENCE_ALPHA,
    NOISY_IQR_RATIO,
    P99_CONFIDENCE,
    P99_MIN_SAMPLES,
    PERCENTILE_METHOD,
    Summary,
    adaptive_checks,
    check_confidence,
    dependence,
    lag1_autocorrelation,
    min_samples,
    precise_enough,
    quantile_upper_bound,
    quantile_upper_bound_rank,
    summarize,
)

# Floating-point slack when a binomial CDF sits exactly on the confidence level.
CDF_TOL = 1e-9


def assert_rank_matches_scipy(n: int, q: float, confidence: float) -> None:
    rank = quantile_upper_bound_rank(n, q, confidence)
    if rank is None:
        assert sps.binom.cdf(n - 1, n, q) < confidence + CDF_TOL
        return
    assert 1 <= rank <= n
    assert sps.binom.cdf(rank - 1, n, q) >= confidence - CDF_TOL
    if rank > 1:
        assert sps.binom.cdf(rank - 2, n, q) < confidence + CDF_TOL


# --- quantile_upper_bound_rank ------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(
    n=st.integers(1, 20_000),
    q=st.floats(0.01, 0.999),
    confidence=st.floats(0.5, 0.999),
)
def test_rank_matches_scipy_binomial(n: int, q: float, confidence: float) -> None:
    assert_rank_matches_scipy(n, q, confidence)


@pytest.mark.parametrize("q", [0.5, 0.9, 0.99, 0.999])
def test_rank_matches_scipy_at_a_million_samples(q: float) -> None:
    assert_rank_matches_scipy(10**6, q, 0.95)
    assert quantile_upper_bound_rank(10**6, q, 0.95) == int(sps.binom.ppf(0.95, 10**6, q)) + 1


def test_rank_is_none_until_the_maximum_gives_the_confidence() -> None:
    # P(max >= x_0.99) = 1 - 0.99^n first reaches 0.95 at n = 299.
    assert quantile_upper_bound_rank(298, 0.99, 0.95) is None
    assert quantile_upper_bound_rank(299, 0.99, 0.95) == 299


def test_rank_is_below_the_maximum_for_large_n() -> None:
    rank = quantile_upper_bound_rank(5000, 0.99, 0.95)
    assert rank is not None
    assert 4950 < rank < 5000


@pytest.mark.parametrize(
    ("n", "q", "confidence"),
    [(0, 0.99, 0.95), (10, 0.0, 0.95), (10, 1.0, 0.95), (10, 0.99, 0.0), (10, 0.99, 1.0)],
)
def test_rank_rejects_bad_arguments(n: int, q: float, confidence: float) -> None:
    with pytest.raises(ValueError):
        quantile_upper_bound_rank(n, q, confidence)


# --- min_samples --------------------------------------------------------------------------


def test_min_samples_matches_mlperf_early_stopping() -> None:
    assert min_samples(0.99, 0.99, 0) == 459
    assert min_samples(0.99, 0.99, 1) == 662
    assert P99_MIN_SAMPLES == 459


@settings(max_examples=100, deadline=None)
@given(
    q=st.floats(0.5, 0.999),
    confidence=st.floats(0.5, 0.999),
    overruns=st.integers(0, 20),
)
def test_min_samples_matches_scipy_binomial(q: float, confidence: float, overruns: int) -> None:
    n = min_samples(q, confidence, overruns)
    assert sps.binom.cdf(overruns, n, 1 - q) <= 1 - confidence + CDF_TOL
    assert sps.binom.cdf(overruns, n - 1, 1 - q) > 1 - confidence - CDF_TOL


@pytest.mark.parametrize(
    ("q", "confidence", "overruns"), [(1.0, 0.99, 0), (0.99, 0.0, 0), (0.99, 0.99, -1)]
)
def test_min_samples_rejects_bad_arguments(q: float, confidence: float, overruns: int) -> None:
    with pytest.raises(ValueError):
        min_samples(q, confidence, overruns)


# --- quantile_upper_bound -----------------------------------------------------------------


def test_upper_bound_is_the_order_statistic_of_that_rank() -> None:
    values = np.random.default_rng(0).permutation(np.arange(1, 5001))
    expected_rank = int(sps.binom.ppf(0.99, 5000, 0.99)) + 1
    assert quantile_upper_bound(values) == expected_rank
    assert quantile_upper_bound(values) < values.max()


@pytest.mark.parametrize("n", [500, 2000])
def test_upper_bound_covers_true_p99_at_the_stated_confidence(n: int) -> None:
    trials = 2000
    rng = np.random.default_rng(1234 + n)
    true_p99 = math.log(100.0)  # exponential with scale 1
    draws = rng.exponential(1.0, size=(trials, n))
    covered = np.mean([quantile_upper_bound(row) >= true_p99 for row in draws])
    # 3.5 Monte-Carlo standard errors below the nominal level.
    assert covered >= 0.99 - 3.5 * math.sqrt(0.99 * 0.01 / trials)
    if n == 2000:
        # Not trivially the maximum, whose coverage would be 1 - 0.99^2000 > 0.999999.
        assert covered < 1.0


def test_upper_bound_is_nan_when_too_few_samples() -> None:
    assert math.isnan(quantile_upper_bound(np.arange(10)))


# --- summarize ----------------------------------------------------------------------------


def test_summary_of_uniform() -> None:
    s = summarize(np.random.default_rng(7).uniform(0.0, 1.0, 200_000))
    assert s.p50 == pytest.approx(0.5, abs=0.005)
    assert s.p90 == pytest.approx(0.9, abs=0.003)
    assert s.p99 == pytest.approx(0.99, abs=0.001)
    assert s.mean == pytest.approx(0.5, abs=0.005)
    assert s.std == pytest.approx(1 / math.sqrt(12), rel=0.01)
    assert s.p99 < s.p99_upper < s.max
    assert s.method == PERCENTILE_METHOD == "linear"
    assert s.enough_for_p99


def test_summary_of_exponential() -> None:
    scale = 3.0
    s = summarize(np.random.default_rng(8).exponential(scale, 200_000))
    assert s.p99 == pytest.approx(scale * math.log(100.0), rel=0.03)
    assert s.p50 == pytest.approx(scale * math.log(2.0), rel=0.02)
    assert s.mean == pytest.approx(scale, rel=0.02)
    assert s.cv == pytest.approx(1.0, rel=0.02)
    assert s.noisy  # IQR/median = ln 3 / ln 2 for any exponential


def test_linear_percentiles_on_a_small_array() -> None:
    s = summarize(np.array([4, 1, 3, 2]))
    assert (s.min, s.p50, s.p90, s.p99, s.max) == pytest.approx((1, 2.5, 3.7, 3.97, 4))
    assert s.std == pytest.approx(math.sqrt(5 / 3))  # ddof=1


def test_single_sample() -> None:
    s = summarize(np.array([42], dtype=np.int64))
    assert (s.n, s.mean, s.std, s.min, s.p50, s.p99, s.max) == (1, 42, 0, 42, 42, 42, 42)
    assert s.cv == 0
    assert math.isnan(s.p99_upper)
    assert not s.noisy
    assert not s.enough_for_p99


def test_ten_samples_have_no_p99_upper_bound() -> None:
    s = summarize(np.arange(1, 11))
    assert s.n == 10
    assert math.isnan(s.p99_upper)
    assert s.p99_upper_confidence == 0.99


def test_upper_bound_exists_exactly_when_the_sample_rule_holds() -> None:
    """One confidence for the rule and the bound: the bound needs the rule's 459 samples."""
    assert P99_CONFIDENCE == 0.99 and P99_MIN_SAMPLES == 459
    assert quantile_upper_bound_rank(P99_MIN_SAMPLES - 1, 0.99, P99_CONFIDENCE) is None
    assert quantile_upper_bound_rank(P99_MIN_SAMPLES, 0.99, P99_CONFIDENCE) == P99_MIN_SAMPLES


def test_enough_for_p99_threshold() -> None:
    assert not summarize(np.ones(458)).enough_for_p99
    assert summarize(np.ones(459)).enough_for_p99


def test_noisy_flag_threshold() -> None:
    # Uniform on [100 - w, 100 + w] has IQR = w around a median of 100.
    below = summarize(np.linspace(100 - 0.09 * 100, 100 + 0.09 * 100, 1001))
    above = summarize(np.linspace(100 - 0.11 * 100, 100 + 0.11 * 100, 1001))
    assert NOISY_IQR_RATIO == 0.1
    assert not below.noisy
    assert above.noisy


def test_nanosecond_samples_to_millisecond_columns() -> None:
    ns = np.array([1_000_000, 2_000_000, 3_000_000, 4_000_000, 5_000_000], dtype=np.int64)
    cols = summarize(ns, unit="ns").to("ms").columns()
    assert list(cols) == [
        "n",
        "n_effective",
        "lag1_autocorr",
        "mean_ms",
        "std_ms",
        "min_ms",
        "p50_ms",
        "p90_ms",
        "p99_ms",
        "max_ms",
        "p99_upper_ms",
    ]
    assert cols["n"] == 5
    assert cols["mean_ms"] == pytest.approx(3.0)
    assert cols["min_ms"] == pytest.approx(1.0)
    assert cols["p90_ms"] == pytest.approx(4.6)
    assert cols["max_ms"] == pytest.approx(5.0)
    assert math.isnan(cols["p99_upper_ms"])


def test_unit_conversion_keeps_dimensionless_fields() -> None:
    s = summarize(np.random.default_rng(3).exponential(2e6, 1000), unit="ns")
    ms = s.to("ms")
    assert ms.unit == "ms"
    assert ms.p99_upper == pytest.approx(s.p99_upper * 1e-6)
    assert ms.std == pytest.approx(s.std * 1e-6)
    assert (ms.cv, ms.noisy, ms.n, ms.method) == (s.cv, s.noisy, s.n, s.method)
    assert ms.to("ns").p99 == pytest.approx(s.p99)


def test_unitless_columns_have_no_suffix() -> None:
    assert "p99" in summarize(np.arange(5)).columns()


def test_conversion_needs_time_units() -> None:
    with pytest.raises(ValueError):
        summarize(np.arange(5)).to("ms")
    with pytest.raises(ValueError):
        summarize(np.arange(5), unit="ns").to("minutes")


@pytest.mark.parametrize(
    "samples",
    [np.array([]), np.array([1.0, np.nan]), np.array([1.0, np.inf]), np.ones((2, 2))],
    ids=["empty", "nan", "inf", "2d"],
)
def test_bad_samples_raise(samples: np.ndarray) -> None:
    with pytest.raises(ValueError):
        summarize(samples)
    with pytest.raises(ValueError):
        quantile_upper_bound(samples)


def test_summary_is_frozen() -> None:
    s = summarize(np.arange(5))
    assert isinstance(s, Summary)
    with pytest.raises(AttributeError):
        s.n = 3  # type: ignore[misc]


# --- dependence and n_effective -----------------------------------------------------------


def _runs_pmf_by_enumeration(n: int, m: int) -> dict[int, float]:
    """The law of the number of runs of m exceedances at random positions among n, counted."""
    import itertools

    counts: dict[int, int] = {}
    for positions in itertools.combinations(range(n), m):
        runs = 1 + sum(1 for a, b in itertools.pairwise(positions) if b != a + 1)
        counts[runs] = counts.get(runs, 0) + 1
    total = sum(counts.values())
    return {r: c / total for r, c in counts.items()}


@pytest.mark.parametrize(("n", "m"), [(9, 4), (12, 3), (10, 5)])
def test_runs_law_is_the_hypergeometric_the_docstring_names(n: int, m: int) -> None:
    for runs, p in _runs_pmf_by_enumeration(n, m).items():
        assert sps.hypergeom.pmf(runs, n, n - m + 1, m) == pytest.approx(p)


def test_independent_samples_keep_every_sample() -> None:
    rng = np.random.default_rng(11)
    weak = 0
    trials = 1000
    for _ in range(trials):
        d = dependence(rng.lognormal(0.0, 0.3, 500))
        assert d.exceedances in (10, 50) and 1 <= d.runs <= d.exceedances
        weak += d.n_effective < 500
    # The runs test is exact: at most DEPENDENCE_ALPHA of independent stages are flagged
    # (3.5 Monte-Carlo standard errors of slack).
    assert weak / trials <= DEPENDENCE_ALPHA + 3.5 * math.sqrt(DEPENDENCE_ALPHA / trials)


def test_bursts_that_bunch_the_top_are_dependent() -> None:
    x = np.random.default_rng(5).lognormal(0.0, 0.05, 500)
    for start in (50, 180, 300, 420):
        x[start : start + 5] *= 3.0  # four bursts of five slow samples: 4% of the samples
    d = dependence(x)
    assert d.dependent and d.p_value < DEPENDENCE_ALPHA
    assert d.runs < d.exceedances and d.n_effective < P99_MIN_SAMPLES
    assert d.lag1 > 0.5
    s = summarize(x)
    assert s.n_effective == d.n_effective and not s.enough_for_p99 and math.isnan(s.p99_upper)


def test_ties_at_the_top_are_not_clusters() -> None:
    d = dependence(np.ones(500))
    assert (d.exceedances, d.n_effective, d.p_value) == (0, 500, 1.0)
    assert math.isnan(d.lag1) and math.isnan(lag1_autocorrelation(np.ones(10)))
    d = dependence(np.r_[np.ones(499), 2.0])  # one sample above the rest: no pair to cluster
    assert d.n_effective == 500


def test_lag1_matches_the_textbook_estimator() -> None:
    x = np.random.default_rng(2).normal(size=200).cumsum()
    d = x - x.mean()
    assert lag1_autocorrelation(x) == pytest.approx(float(d[:-1] @ d[1:] / (d @ d)))


def test_the_bound_leaves_as_many_samples_above_it_as_n_effective_would() -> None:
    x = np.random.default_rng(4).permutation(np.arange(1.0, 2001.0))
    # 2000 independent: the rank of binom.ppf; as if 1000 effective: the order statistic with
    # as many samples above it as the bound of 1000 independent samples leaves.
    from profiler.stats import _upper_bound

    rank_1000 = quantile_upper_bound_rank(1000, 0.99, 0.99)
    assert rank_1000 is not None
    assert _upper_bound(x, 0.99, 0.99, 1000) == 2000 - (1000 - rank_1000)
    assert _upper_bound(x, 0.99, 0.99, 2000) == quantile_upper_bound(x)
    assert math.isnan(_upper_bound(x, 0.99, 0.99, 458))


# --- adaptive sampling --------------------------------------------------------------------


def test_checks_are_459_times_powers_of_two() -> None:
    assert adaptive_checks(3672) == (918, 1836, 3672)
    assert adaptive_checks(5000) == (918, 1836, 3672)
    assert adaptive_checks(917) == (459,)  # one check: all the error on it
    assert adaptive_checks(100) == ()


def test_the_error_is_split_across_the_checks() -> None:
    assert check_confidence(1) == pytest.approx(0.99)
    assert check_confidence(3) == pytest.approx(1 - 0.01 / 3)
    # Every check after the first can bound at its share of the error.
    for n in adaptive_checks(3672):
        assert quantile_upper_bound_rank(n, 0.99, check_confidence(3)) is not None


def test_precise_enough_needs_the_claim_and_the_precision() -> None:
    tight = summarize(np.random.default_rng(1).lognormal(0.0, 0.02, 918), confidence=0.995)
    assert precise_enough(tight, 0.05)
    assert not precise_enough(tight, 1e-6)
    few = summarize(np.ones(100))
    assert not precise_enough(few, 0.5)


def test_optional_stopping_at_the_checks_keeps_the_coverage() -> None:
    """Stopping at the first check whose bound is within 5% (lognormal sigma 0.1, so stops
    happen at each check), the bound still covers the true P99 in 99% of runs: the checks
    split the error. 2,000 runs, vectorised over runs at each check."""
    runs, checks = 2000, adaptive_checks(3672)
    conf = check_confidence(len(checks))
    rng = np.random.default_rng(99)
    x = rng.lognormal(0.0, 0.1, (runs, checks[-1]))
    true_p99 = math.exp(0.1 * sps.norm.ppf(0.99))
    bound = np.full(runs, np.nan)
    open_ = np.ones(runs, dtype=bool)
    stopped_at = np.zeros(runs, dtype=int)
    for n in checks:
        rank = quantile_upper_bound_rank(n, 0.99, conf)
        assert rank is not None
        part = np.sort(x[:, :n], axis=1)
        upper, point = part[:, rank - 1], np.quantile(part, 0.99, axis=1)
        stop = open_ & ((upper - point <= 0.05 * point) | (n == checks[-1]))
        bound[stop], stopped_at[stop] = upper[stop], n
        open_ &= ~stop
    assert set(np.unique(stopped_at)) >= {918, 1836}  # the rule stops at several checks
    covered = float(np.mean(bound >= true_p99))
    assert covered >= 0.99 - 3.5 * math.sqrt(0.99 * 0.01 / runs)
