"""The link a replay runs on: a trace's piecewise-constant functions of time (formats.traces)
repeated past their end, as Mahimahi repeats its traces, and cut into allocation periods.

Pure functions of numpy arrays: `edges` are the n + 1 segment boundaries from 0 (seconds),
`values` one number per segment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


def repeated(edges: Array, values: Array, until_s: float) -> tuple[Array, Array]:
    """The function over [0, until_s] at least: the trace, then again from its end, as often
    as needed (the last segment of one repetition and the first of the next stay apart)."""
    duration = float(edges[-1])
    times = max(1, int(np.ceil(until_s / duration)))
    if times == 1:
        return edges, values
    offsets = np.repeat(np.arange(times) * duration, len(values))
    starts = np.tile(edges[:-1], times) + offsets
    return np.append(starts, times * duration), np.tile(values, times)


def value_at(edges: Array, values: Array, times_s: npt.ArrayLike) -> Array:
    """The value in force at each time (the segment that contains it), repeating past the end."""
    t = np.mod(np.asarray(times_s, dtype=np.float64), edges[-1])
    index = np.searchsorted(edges, t, side="right") - 1
    return values[np.clip(index, 0, len(values) - 1)]


@dataclass(frozen=True)
class PeriodCut:
    """A function cut at period boundaries into constant pieces: period j owns pieces
    `first[j]` to `first[j + 1]`, each with its start local to the period (the first at 0)
    and its value; `mean` and `low` are the time-weighted mean and the minimum per period."""

    starts: Array
    values: Array
    first: npt.NDArray[np.int64]
    mean: Array
    low: Array


def cut(edges: Array, values: Array, bounds_s: Array) -> PeriodCut:
    """`edges`/`values` cut at the period boundaries `bounds_s` (k + 1 of them, increasing,
    within [0, edges[-1]]). A period over which the function is constant has that value as its
    mean exactly (no rounding from integrating it): an estimator of a constant link returns
    its rate."""
    inner = edges[(edges > bounds_s[0]) & (edges < bounds_s[-1])]
    points = np.union1d(inner, bounds_s)
    piece_start, length = points[:-1], np.diff(points)
    # past the last edge only by rounding: the last segment's value
    at = np.searchsorted(edges, piece_start, "right") - 1
    piece_value = values[np.clip(at, 0, len(values) - 1)]
    period = np.searchsorted(bounds_s, piece_start, "right") - 1
    first = np.searchsorted(period, np.arange(len(bounds_s)))
    total = np.add.reduceat(piece_value * length, first[:-1])
    low = np.minimum.reduceat(piece_value, first[:-1])
    high = np.maximum.reduceat(piece_value, first[:-1])
    mean = np.where(low == high, low, total / np.diff(bounds_s))
    local = piece_start - bounds_s[period]
    local[first[:-1]] = 0.0
    return PeriodCut(local, piece_value, first, mean, low)
