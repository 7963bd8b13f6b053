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
from typing import Final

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

EXCEEDANCE_SHARE: Final = 0.02
"""`dependence` looks at how the largest 2% of the samples cluster: twice the P99's share, so
that 500 samples give 10 exceedances (1% would give 5, too few to see pairs)."""
DEPENDENCE_ALPHA: Final = 0.001
"""Significance of the runs test that declares samples dependent. The test is exact for
independent samples of any distribution, so at most 0.1% of independent stages are taken for
dependent."""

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
    """The order statistic that leaves above it as many samples as the bound of `n_effective`
    independent samples would (all of x when None): clustered exceedances count once per
    cluster, so at most that many samples above the true quantile is still no more likely
    than for independent ones. NaN when `n_effective` samples cannot bound it."""
    m = x.size if n_effective is None else n_effective
    rank = quantile_upper_bound_rank(m, q, confidence) if m >= 1 else None
    if rank is None:
        return math.nan
    k = x.size - (m - rank)
    return float(np.partition(x, k - 1)[k - 1])


def quantile_upper_bound(
    samples: npt.ArrayLike, q: float = 0.99, confidence: float = P99_CONFIDENCE
) -> float:
    """Order statistic that is >= the true q-quantile with at least `confidence`; NaN when
    there are too few samples for any order statistic to qualify."""
    return _upper_bound(_as_samples(samples), q, confidence)


def lag1_autocorrelation(samples: npt.ArrayLike) -> float:
    """Sample autocorrelation at lag 1 (the usual estimator, mean-centred, divided by the
    variance); NaN for fewer than 3 samples or constant ones."""
    x = _as_samples(samples)
    if x.size < 3:
        return math.nan
    d = x - x.mean()
    denominator = float(d @ d)
    return float(d[:-1] @ d[1:]) / denominator if denominator > 0 else math.nan


@dataclass(frozen=True)
class Dependence:
    """How the largest samples cluster in measuring order, and what that leaves of n.

    `exceedances` samples lie strictly above the sample quantile at 1 - EXCEEDANCE_SHARE; they
    form `runs` maximal runs of consecutive samples. For independent samples (exchangeable is
    enough) the exceedances sit at uniformly random positions, so `runs` follows the
    hypergeometric law P(R = r) = C(n-m+1, r) C(m-1, m-r) / C(n, m) and `p_value` = P(R <= runs)
    is exact. Below DEPENDENCE_ALPHA the samples are dependent, and `n_effective` is n times
    runs / E[R] (E[R] = m (n-m+1) / n): the extremal index (1 / mean cluster size) estimated by
    runs, as a count of independent samples. Otherwise `n_effective` is n.
    """

    n: int
    lag1: float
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
    n = int(x.size)
    lag1 = lag1_autocorrelation(x) if n >= 3 else math.nan
    m_target = math.ceil(EXCEEDANCE_SHARE * n)
    if n < 3 or m_target >= n:
        return Dependence(n, lag1, 0, 0, 1.0, n)
    threshold = np.partition(x, n - m_target - 1)[n - m_target - 1]
    above = x > threshold
    m = int(above.sum())
    if m < 2:  # ties at the top: nothing to cluster
        return Dependence(n, lag1, m, m, 1.0, n)
    runs = int(above[0]) + int(np.count_nonzero(above[1:] & ~above[:-1]))
    p_value = float(hypergeom.cdf(runs, n, n - m + 1, m))
    if p_value >= alpha:
        return Dependence(n, lag1, m, runs, p_value, n)
    expected = m * (n - m + 1) / n
    return Dependence(n, lag1, m, runs, p_value, max(1, min(n, math.floor(n * runs / expected))))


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
        noisy=p75 - p25 > NOISY_IQR_RATIO * abs(p50),
        enough_for_p99=not math.isnan(upper),
        unit=unit,
        n_effective=dep.n_effective,
        lag1=dep.lag1,
    )
