"""Latency statistics as pure functions over raw samples, explicit about method.

Profiles keep every raw sample, so everything here is recomputable; the percentile method
and the confidence of the P99 upper bound are recorded beside the numbers they produce.

The distribution-free bound assumes independent samples. Samples taken in a row are not
(interference comes in bursts, and then the top 1% bunch together), so `dependence` measures
how the largest samples cluster in measuring order and turns that into an effective sample
count (`n_effective`); the bound and the 459-sample rule are applied to it (docs/profile-
format.md, "Dependence").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Final

import numpy as np
import numpy.typing as npt
from scipy.stats import binom, hypergeom

PERCENTILE_METHOD: Final = "linear"
"""numpy's default quantile method (Hyndman-Fan type 7); recorded in profiles."""

P99_CONFIDENCE: Final = 0.99
"""The confidence of every P99 claim: the sample rule's (MLPerf's 459 samples, for times and
for payload frames alike) and the distribution-free upper bound's. At the same confidence the
bound exists exactly when the rule is met: with fewer than 459 samples even the maximum does
not bound P99 at 99% (`p99_upper` is then NaN)."""

EXCEEDANCE_SHARES: Final = (0.02, 0.10)
"""`dependence` looks at how the largest 2% and the largest 10% of the samples cluster: twice
the P99's share (500 samples give 10 exceedances; 1% would give 5, too few to see pairs), and a
share that still clusters when bursts slow more than 2% of the samples."""
DEPENDENCE_ALPHA: Final = 0.001
"""Significance of the runs tests that declare samples dependent, split between the two
levels. Each test is exact for independent samples of any distribution, so at most 0.1% of
independent stages are taken for dependent."""

NOISY_IQR_RATIO = 0.1
"""IQR/median above this flags a noisy stage (torch.utils.benchmark warns at the same ratio)."""

_SECONDS_PER_UNIT = {"ns": 1e-9, "us": 1e-6, "ms": 1e-3, "s": 1.0}


def _check_probability(name: str, value: float) -> None:
    if not 0.0 < value < 1.0:
        raise ValueError(f"{name} must be in (0, 1), got {value}")


def quantile_upper_bound_rank(n: int, q: float, confidence: float) -> int | None:
    """Smallest 1-based rank k with P(X_(k) >= x_q) = P(Binomial(n, q) <= k-1) >= confidence.

    Distribution-free (holds for any continuous distribution); None when even the maximum
    of n samples does not reach that confidence. k - 1 is the binomial's `confidence`
    quantile (scipy.stats.binom.ppf).
    """
    if n < 1:
        raise ValueError(f"n must be at least 1, got {n}")
    _check_probability("q", q)
    _check_probability("confidence", confidence)
    rank = int(binom.ppf(confidence, n, q)) + 1
    return rank if rank <= n else None


def min_samples(q: float = 0.99, confidence: float = P99_CONFIDENCE, overruns: int = 0) -> int:
    """Smallest n such that a threshold exceeded by at most `overruns` of n samples bounds the
    q-quantile at `confidence`: P(Binomial(n, 1-q) <= overruns) <= 1 - confidence.

    This is MLPerf LoadGen's early-stopping rule (459 samples for P99 at 99% with no overrun).
    """
    _check_probability("q", q)
    _check_probability("confidence", confidence)
    if overruns < 0:
        raise ValueError(f"overruns must be non-negative, got {overruns}")

    def bounds(n: int) -> bool:
        return float(binom.cdf(overruns, n, 1.0 - q)) <= 1.0 - confidence

    # The CDF at a fixed k falls as n grows (and is 1 for n <= overruns): double to bracket
    # with lo never bounding, then bisect.
    lo, hi = overruns, overruns + 1
    while not bounds(hi):
        lo, hi = hi, 2 * hi
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if bounds(mid):
            hi = mid
        else:
            lo = mid
    return hi


P99_MIN_SAMPLES = min_samples(0.99, P99_CONFIDENCE, 0)
"""Samples a P99 claim needs at 99% confidence with no overrun (MLPerf: 459)."""
ADAPTIVE_MAX_SAMPLES = 8 * P99_MIN_SAMPLES
"""`--max-samples` when `--precision` is given without it: checks at 918, 1,836 and 3,672."""


def adaptive_checks(max_samples: int) -> tuple[int, ...]:
    """Where adaptive sampling may stop: n = 459 x 2^j up to `max_samples`. With a check
    beyond 459 the error of the P99 claim is split among the checks (`check_confidence`), and
    at 459 no bound reaches its share of it, so the checks start at 918."""
    checks = []
    n = P99_MIN_SAMPLES
    while n <= max_samples:
        checks.append(n)
        n *= 2
    return tuple(checks[1:]) if len(checks) > 1 else tuple(checks)


def check_confidence(checks: int, confidence: float = P99_CONFIDENCE) -> float:
    """The confidence of each check's bound so that, whichever check stops, the claim holds
    at `confidence` (a union bound: the error 1 - confidence split evenly)."""
    return 1.0 - (1.0 - confidence) / max(checks, 1)


def precise_enough(s: Summary, precision: float) -> bool:
    """A stage may stop sampling: its P99 claim holds (on `n_effective`) and its upper bound
    lies within `precision` of the point estimate."""
    return (
        s.enough_for_p99
        and math.isfinite(s.p99_upper)
        and (s.p99_upper - s.p99 <= precision * abs(s.p99))
    )


def _as_samples(samples: npt.ArrayLike) -> npt.NDArray[np.float64]:
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"samples must be one-dimensional, got shape {x.shape}")
    if x.size == 0:
        raise ValueError("samples are empty")
    if not np.isfinite(x).all():
        raise ValueError("samples contain NaN or infinite values")
    return x


def _upper_bound(
    x: npt.NDArray[np.float64], q: float, confidence: float, n_effective: int | None = None
) -> float:
    """The bound of one sample set (`_upper_bounds` of one row)."""
    m = x.size if n_effective is None else n_effective
    return float(_upper_bounds(x[None, :], q, confidence, np.array([m]))[0])


def _upper_bounds(
    x: npt.NDArray[np.float64], q: float, confidence: float, n_effective: npt.NDArray[np.int64]
) -> npt.NDArray[np.float64]:
    """Per row of `x` (sample sets of equal size n), the order statistic that leaves above it
    as many samples as the bound of `n_effective` independent samples would (n_effective = n:
    the distribution-free bound). Clustered exceedances count once per cluster, so at most
    that many samples above the true quantile is still no more likely than for independent
    ones. NaN where `n_effective` samples cannot bound the quantile."""
    rows, n = x.shape
    out = np.full(rows, math.nan)
    ordered = np.sort(x, axis=1)
    for m in np.unique(n_effective):
        rank = quantile_upper_bound_rank(int(m), q, confidence) if m >= 1 else None
        if rank is not None:
            sel = n_effective == m
            out[sel] = ordered[sel, n - (int(m) - rank) - 1]
    return out


def quantile_upper_bound(
    samples: npt.ArrayLike, q: float = 0.99, confidence: float = P99_CONFIDENCE
) -> float:
    """Order statistic that is >= the true q-quantile with at least `confidence`; NaN when
    there are too few samples for any order statistic to qualify."""
    return _upper_bound(_as_samples(samples), q, confidence)


def lag1_autocorrelation(samples: npt.ArrayLike) -> float:
    """Sample autocorrelation at lag 1 (the usual estimator, mean-centred, divided by the
    variance); NaN for fewer than 3 samples or constant ones."""
    return float(_lag1(_as_samples(samples)[None, :])[0])


def _lag1(x: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """`lag1_autocorrelation` of each row."""
    d = x - x.mean(axis=1, keepdims=True)
    denominator = np.einsum("ij,ij->i", d, d)
    if x.shape[1] < 3:
        return np.full(x.shape[0], math.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.einsum("ij,ij->i", d[:, :-1], d[:, 1:]) / denominator
    return np.where(denominator > 0, ratio, math.nan)


@dataclass(frozen=True)
class Dependence:
    """How the largest samples cluster in measuring order, and what that leaves of n.

    At each level of EXCEEDANCE_SHARES, the m samples strictly above the sample quantile at
    1 - share form R maximal runs of consecutive samples. For independent samples
    (exchangeable is enough) the exceedances sit at uniformly random positions, so R follows
    the hypergeometric law P(R = r) = C(n-m+1, r) C(m-1, m-r) / C(n, m), and P(R <= runs) is an
    exact p-value. Where it is below DEPENDENCE_ALPHA / levels the samples are dependent, and
    that level gives n times runs / E[R] (E[R] = m (n-m+1) / n): the extremal index (1 / mean
    cluster size) estimated by runs, as a count of independent samples. `n_effective` is the
    smallest over the levels (n when none is dependent); `share`, `exceedances`, `runs` and
    `p_value` are the level's that set it (the smallest p-value's when none did).
    """

    n: int
    lag1: float
    share: float
    exceedances: int
    runs: int
    p_value: float
    n_effective: int

    @property
    def dependent(self) -> bool:
        return self.n_effective < self.n


def dependence(samples: npt.ArrayLike, alpha: float = DEPENDENCE_ALPHA) -> Dependence:
    """The clustering of `samples` (in the order they were taken) as `Dependence` says."""
    x = _as_samples(samples)
    lag1, share, m, runs, p_value, n_eff = _dependence(x[None, :], alpha)
    return Dependence(
        x.size,
        float(lag1[0]),
        float(share[0]),
        int(m[0]),
        int(runs[0]),
        float(p_value[0]),
        int(n_eff[0]),
    )


def _dependence(x: npt.NDArray[np.float64], alpha: float) -> tuple[npt.NDArray[Any], ...]:
    """`Dependence` of each row of `x` (sample sets of equal size, in measuring order) as
    arrays: lag-1 autocorrelation, share, exceedances, runs, p-value, n_effective."""
    rows, n = x.shape
    lag1 = _lag1(x)
    share = np.full(rows, EXCEEDANCE_SHARES[0])
    m = np.zeros(rows, dtype=np.int64)
    runs = np.zeros(rows, dtype=np.int64)
    p_value = np.ones(rows)
    n_eff = np.full(rows, n, dtype=np.int64)
    for level in EXCEEDANCE_SHARES:
        m_target = math.ceil(level * n)
        if n < 3 or m_target >= n:
            continue
        threshold = np.partition(x, n - m_target - 1, axis=1)[:, n - m_target - 1]
        above = x > threshold[:, None]
        m_l = above.sum(axis=1)
        runs_l = above[:, 0] + np.count_nonzero(above[:, 1:] & ~above[:, :-1], axis=1)
        testable = m_l >= 2  # ties at the top leave nothing to cluster
        p_l = np.ones(rows)
        p_l[testable] = hypergeom.cdf(runs_l[testable], n, n - m_l[testable] + 1, m_l[testable])
        with np.errstate(invalid="ignore", divide="ignore"):
            estimate = np.floor(n * runs_l / (m_l * (n - m_l + 1) / n))
        dependent = testable & (p_l < alpha / len(EXCEEDANCE_SHARES))
        candidate = np.where(dependent, np.clip(estimate, 1, n), n).astype(np.int64)
        # The first level, then any level that lowers n_effective or, while none has, has
        # the smaller p-value, is the one recorded.
        takes = (
            (level == EXCEEDANCE_SHARES[0])
            | (candidate < n_eff)
            | ((n_eff == n) & (candidate == n) & (p_l < p_value))
        )
        share[takes], m[takes], runs[takes], p_value[takes] = (
            level,
            m_l[takes],
            runs_l[takes],
            p_l[takes],
        )
        n_eff = np.minimum(n_eff, candidate)
    return lag1, share, m, runs, p_value, n_eff


@dataclass(frozen=True)
class Claims:
    """What `summarize` decides about the P99, for many sample sets at once (arrays, one
    entry per row): simulations check the rule over thousands of runs with these."""

    p99_upper: npt.NDArray[np.float64]
    n_effective: npt.NDArray[np.int64]
    enough_for_p99: npt.NDArray[np.bool_]
    noisy: npt.NDArray[np.bool_]


def p99_claims(samples: npt.ArrayLike, confidence: float = P99_CONFIDENCE) -> Claims:
    """`summarize`'s P99 bound, n_effective, claim and noise flag for each row of a 2-D array
    of sample sets (each row in measuring order)."""
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] == 0 or not np.isfinite(x).all():
        raise ValueError(f"samples must be a finite 2-D array of sample sets, got {x.shape}")
    n_eff = _dependence(x, DEPENDENCE_ALPHA)[5]
    upper = _upper_bounds(x, 0.99, confidence, n_eff)
    p25, p50, p75 = np.quantile(x, [0.25, 0.5, 0.75], axis=1, method=PERCENTILE_METHOD)
    return Claims(upper, n_eff, ~np.isnan(upper), _noisy(p25, p50, p75))


def _noisy(p25: Any, p50: Any, p75: Any) -> Any:
    """IQR over the median above NOISY_IQR_RATIO (elementwise)."""
    return p75 - p25 > NOISY_IQR_RATIO * np.abs(p50)


@dataclass(frozen=True)
class Summary:
    """Per-stage statistics of one sample set, in `unit` ("" when unitless)."""

    n: int
    mean: float
    std: float
    min: float
    p50: float
    p90: float
    p99: float
    max: float
    p99_upper: float
    p99_upper_confidence: float
    method: str
    cv: float
    noisy: bool
    enough_for_p99: bool
    unit: str = ""
    #: Effective independent samples (`dependence`); n when the samples show no clustering.
    n_effective: int = 0
    lag1: float = math.nan

    def to(self, unit: str) -> Summary:
        """The same summary in another time unit (ns, us, ms, s)."""
        if self.unit not in _SECONDS_PER_UNIT or unit not in _SECONDS_PER_UNIT:
            raise ValueError(
                f"cannot convert {self.unit!r} to {unit!r}; time units: {list(_SECONDS_PER_UNIT)}"
            )
        f = _SECONDS_PER_UNIT[self.unit] / _SECONDS_PER_UNIT[unit]
        return replace(
            self,
            mean=self.mean * f,
            std=self.std * f,
            min=self.min * f,
            p50=self.p50 * f,
            p90=self.p90 * f,
            p99=self.p99 * f,
            max=self.max * f,
            p99_upper=self.p99_upper * f,
            unit=unit,
        )

    def columns(self) -> dict[str, float]:
        """Profile columns `n, mean_<unit>, ..., p99_upper_<unit>` (no suffix when unitless)."""
        suffix = f"_{self.unit}" if self.unit else ""
        values = {
            "mean": self.mean,
            "std": self.std,
            "min": self.min,
            "p50": self.p50,
            "p90": self.p90,
            "p99": self.p99,
            "max": self.max,
            "p99_upper": self.p99_upper,
        }
        return {"n": self.n, "n_effective": self.n_effective, "lag1_autocorr": self.lag1} | {
            f"{k}{suffix}": v for k, v in values.items()
        }


def summarize(
    samples: npt.ArrayLike, *, unit: str = "", confidence: float = P99_CONFIDENCE
) -> Summary:
    """Summarise raw samples measured in `unit`, in the order they were taken; `confidence` is
    that of the P99 upper bound, which (like `enough_for_p99`) counts `n_effective` samples.

    Raises ValueError on empty or non-finite samples rather than reporting NaN statistics.
    """
    x = _as_samples(samples)
    dep = dependence(x)
    p25, p50, p75, p90, p99 = np.quantile(
        x, [0.25, 0.5, 0.75, 0.9, 0.99], method=PERCENTILE_METHOD
    ).tolist()
    mean = float(x.mean())
    std = float(x.std(ddof=1)) if x.size > 1 else 0.0
    # The bound exists exactly when n_effective meets the sample rule at this confidence.
    upper = _upper_bound(x, 0.99, confidence, dep.n_effective)
    return Summary(
        n=int(x.size),
        mean=mean,
        std=std,
        min=float(x.min()),
        p50=p50,
        p90=p90,
        p99=p99,
        max=float(x.max()),
        p99_upper=upper,
        p99_upper_confidence=confidence,
        method=PERCENTILE_METHOD,
        cv=std / abs(mean) if mean else math.nan,
        noisy=bool(_noisy(p25, p50, p75)),
        enough_for_p99=not math.isnan(upper),
        unit=unit,
        n_effective=dep.n_effective,
        lag1=dep.lag1,
    )
