"""Bandwidth estimators (`--estimator`): what a policy is told the link carries in a period,
from the past only.

An estimator sees the mean capacity of each period that has ended (`curves.replay.link.cut`)
and, for the first period, the capacity at time 0 (a car knows its link's rate when it
connects). Each is a pure function of those numbers, and a constant stretch estimates to its
exact value: `last` returns the last mean itself, `ewma` moves by alpha times the difference
(0 when nothing changed), `harmonic` and `percentile` of equal values are that value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numpy.lib.stride_tricks import sliding_window_view

from curves.errors import CurvesInputError

KINDS = ("last", "ewma", "harmonic", "percentile")
SPEC = "last|ewma:ALPHA|harmonic:N|percentile:P:N"


@dataclass(frozen=True)
class Estimator:
    """`last`: the last period's mean; `ewma:ALPHA`: e += ALPHA (mean - e) per period;
    `harmonic:N`: the harmonic mean of the last N means (0 if one is 0), as bitrate
    controllers predict throughput; `percentile:P:N`: the P-th percentile of the last N."""

    kind: str = "last"
    alpha: float = 1.0
    window: int = 1
    percentile: float = 50.0

    @property
    def spec(self) -> str:
        """The `--estimator` text that gives this estimator."""
        if self.kind == "ewma":
            return f"ewma:{self.alpha:g}"
        if self.kind == "harmonic":
            return f"harmonic:{self.window}"
        if self.kind == "percentile":
            return f"percentile:{self.percentile:g}:{self.window}"
        return "last"


def parse_estimator(text: str) -> Estimator:
    """`--estimator` text as an Estimator; CurvesInputError saying the accepted forms."""
    kind, *parts = text.split(":")
    try:
        if kind == "last" and not parts:
            return Estimator()
        if kind == "ewma" and len(parts) == 1:
            alpha = float(parts[0])
            if not 0.0 < alpha <= 1.0:
                raise ValueError("ALPHA must be in (0, 1]")
            return Estimator("ewma", alpha=alpha)
        if kind == "harmonic" and len(parts) == 1:
            return Estimator("harmonic", window=_window(parts[0]))
        if kind == "percentile" and len(parts) == 2:
            p = float(parts[0])
            if not (math.isfinite(p) and 0.0 <= p <= 100.0):
                raise ValueError("P must be in [0, 100]")
            return Estimator("percentile", window=_window(parts[1]), percentile=p)
    except ValueError as exc:
        raise CurvesInputError(f"--estimator {text!r}: {exc}") from None
    raise CurvesInputError(f"--estimator {text!r} is not one of {SPEC}")


def _window(text: str) -> int:
    n = int(text)
    if not 1 <= n <= 10_000:
        raise ValueError("N must be an integer from 1 to 10000")
    return n


def estimates(
    estimator: Estimator, means: npt.NDArray[np.float64], first: float
) -> npt.NDArray[np.float64]:
    """The estimate for each period: `first` for period 0, then from `means[:j]` only."""
    past = np.concatenate([[first], means[:-1]])  # past[j]: the newest value known at j
    if estimator.kind == "last":
        return past
    if estimator.kind == "ewma":
        out = np.empty_like(past)
        e = first
        for j, m in enumerate(past.tolist()):  # a recurrence; e += a (m - e) is exact at m == e
            e = first if j == 0 else e + estimator.alpha * (m - e)
            out[j] = e
        return out
    if len(past) == 1:
        return past
    # Period j >= 1 knows means[:j]: its window is the last N of them (fewer at the start).
    n = estimator.window
    windows = sliding_window_view(np.concatenate([np.full(n - 1, np.nan), means[:-1]]), n)
    out = np.empty_like(past)
    out[0] = first
    if estimator.kind == "harmonic":
        with np.errstate(divide="ignore"):
            inverse = np.nansum(1.0 / windows, axis=1)
            harmonic = np.sum(~np.isnan(windows), axis=1) / inverse  # 1/0 = inf: a 0 gives 0
        low, high = np.nanmin(windows, axis=1), np.nanmax(windows, axis=1)
        out[1:] = np.where(low == high, low, harmonic)
    else:
        out[1:] = np.nanpercentile(windows, estimator.percentile, axis=1)
    return out
