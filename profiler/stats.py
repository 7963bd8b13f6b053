"""Latency statistics as pure functions over raw samples, explicit about method.

Profiles keep every raw sample, so everything here is recomputable; the percentile method
and the confidence of the P99 upper bound are recorded beside the numbers they produce.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Final

import numpy as np
import numpy.typing as npt
from scipy.stats import binom

PERCENTILE_METHOD: Final = "linear"
"""numpy's default quantile method (Hyndman-Fan type 7); recorded in profiles."""

P99_CONFIDENCE: Final = 0.99
"""The confidence of every P99 claim: the sample rule's (MLPerf's 459 samples, for times and
for payload frames alike) and the distribution-free upper bound's. At the same confidence the
bound exists exactly when the rule is met: with fewer than 459 samples even the maximum does
not bound P99 at 99% (`p99_upper` is then NaN)."""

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


def _as_samples(samples: npt.ArrayLike) -> npt.NDArray[np.float64]:
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"samples must be one-dimensional, got shape {x.shape}")
    if x.size == 0:
        raise ValueError("samples are empty")
    if not np.isfinite(x).all():
        raise ValueError("samples contain NaN or infinite values")
    return x


def _upper_bound(x: npt.NDArray[np.float64], q: float, confidence: float) -> float:
    rank = quantile_upper_bound_rank(x.size, q, confidence)
    if rank is None:
        return math.nan
    return float(np.partition(x, rank - 1)[rank - 1])


def quantile_upper_bound(
    samples: npt.ArrayLike, q: float = 0.99, confidence: float = P99_CONFIDENCE
) -> float:
    """Order statistic that is >= the true q-quantile with at least `confidence`; NaN when
    there are too few samples for any order statistic to qualify."""
    return _upper_bound(_as_samples(samples), q, confidence)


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
        return {"n": self.n} | {f"{k}{suffix}": v for k, v in values.items()}


def summarize(
    samples: npt.ArrayLike, *, unit: str = "", confidence: float = P99_CONFIDENCE
) -> Summary:
    """Summarise raw samples measured in `unit`; `confidence` is that of the P99 upper bound.

    Raises ValueError on empty or non-finite samples rather than reporting NaN statistics.
    """
    x = _as_samples(samples)
    p25, p50, p75, p90, p99 = np.quantile(
        x, [0.25, 0.5, 0.75, 0.9, 0.99], method=PERCENTILE_METHOD
    ).tolist()
    mean = float(x.mean())
    std = float(x.std(ddof=1)) if x.size > 1 else 0.0
    return Summary(
        n=int(x.size),
        mean=mean,
        std=std,
        min=float(x.min()),
        p50=p50,
        p90=p90,
        p99=p99,
        max=float(x.max()),
        p99_upper=_upper_bound(x, 0.99, confidence),
        p99_upper_confidence=confidence,
        method=PERCENTILE_METHOD,
        cv=std / abs(mean) if mean else math.nan,
        noisy=p75 - p25 > NOISY_IQR_RATIO * abs(p50),
        enough_for_p99=x.size >= P99_MIN_SAMPLES,
        unit=unit,
    )
