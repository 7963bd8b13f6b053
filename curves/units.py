"""Readings and ranges with units, as the CLI takes them: '150ms', '0.02s', '150Mbps',
'0:1Gbps:250Mbps'. Bandwidths are in bits per second, never bytes."""

from __future__ import annotations

import math
import re
from collections.abc import Callable

from curves.errors import CurvesInputError

_UNITS_MS = {"ms": 1.0, "s": 1e3, "us": 1e-3}
_DURATION = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(ms|s|us)?\s*$")


def parse_duration_ms(text: str) -> float:
    """'150ms', '0.15s', '150' (ms) -> milliseconds."""
    match = _DURATION.match(text)
    if match is None:
        raise CurvesInputError(f"{text!r} is not a duration (e.g. 150ms, 0.15s)")
    return float(match[1]) * _UNITS_MS[match[2] or "ms"]


_UNITS_MBPS = {
    "bps": 1e-6,
    "bit/s": 1e-6,
    "kbps": 1e-3,
    "Kbps": 1e-3,
    "kbit/s": 1e-3,
    "Mbps": 1.0,
    "Mbit/s": 1.0,
    "Gbps": 1e3,
    "Gbit/s": 1e3,
}
_BANDWIDTH = re.compile(
    r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*("
    + "|".join(re.escape(u) for u in _UNITS_MBPS)
    + r")?\s*$"
)
DEFAULT_BANDWIDTHS = "0:1000:5"
"""Mbps: the total bandwidths `diff` and `report` compare and draw when none are given."""
MAX_RANGE_POINTS = 1_000_000
"""The most values a START:STOP:STEP option may expand to."""


def parse_bandwidth_mbps(text: str) -> float:
    """'150', '150Mbps', '1.5Gbps', '800kbps', '2e8bps' (bits, not bytes) -> Mbps."""
    match = _BANDWIDTH.match(text)
    if match is None:
        raise CurvesInputError(f"{text!r} is not a bandwidth (e.g. 150, 150Mbps, 1.5Gbps)")
    return float(match[1]) * _UNITS_MBPS[match[2] or "Mbps"]


def _parse_part(text: str, parse: Callable[[str], float], what: str) -> float:
    try:
        return parse(text)
    except CurvesInputError as exc:
        raise CurvesInputError(f"{what}: {exc}") from None


def parse_reading(text: str, parse: Callable[[str], float], what: str, unit: str) -> float:
    """One finite, non-negative value of `what` (the CLI refuses what the API falls back on)."""
    value = _parse_part(text, parse, what)
    if not math.isfinite(value):
        raise CurvesInputError(f"{what} {text!r} is not a finite number")
    if value < 0.0:
        raise CurvesInputError(f"{what} {text!r} is negative ({value:g} {unit})")
    return value


def parse_range(
    text: str, parse: Callable[[str], float], what: str, unit: str
) -> tuple[float, ...]:
    """'START:STOP:STEP' (stop inclusive, each part with an optional unit) or one value."""
    parts = text.split(":")
    if len(parts) == 1:
        return (parse_reading(text, parse, what, unit),)
    if len(parts) != 3:
        raise CurvesInputError(f"{what} {text!r} is neither a value nor START:STOP:STEP")
    start, stop, step = (_parse_part(p, parse, what) for p in parts)
    return inclusive_range(start, stop, step, f"{what} {text!r}", unit)


def inclusive_range(
    start: float, stop: float, step: float, what: str, unit: str
) -> tuple[float, ...]:
    """start, start + step, ... up to stop inclusive; exact multiples, no accumulated drift.

    The one rule for ranges (the CLI's START:STOP:STEP options, `curves.compile.rtt_grid`):
    CurvesInputError naming `what` unless bounds and step are finite, start >= 0, step > 0,
    stop >= start and the range has at most MAX_RANGE_POINTS values.
    """
    if not all(math.isfinite(v) for v in (start, stop, step)):
        raise CurvesInputError(f"{what}: bounds and step must be finite")
    if start < 0.0:
        raise CurvesInputError(f"{what} starts below 0 {unit}")
    if step <= 0.0:
        raise CurvesInputError(f"{what}: step must be positive")
    if stop < start:
        raise CurvesInputError(f"{what} is empty (stop below start)")
    if (stop - start) / step >= MAX_RANGE_POINTS:
        raise CurvesInputError(f"{what} has more than {MAX_RANGE_POINTS:,} points")
    n = math.floor((stop - start) / step * (1 + 1e-12)) + 1
    return tuple(round(start + i * step, 9) for i in range(n))


def parse_ranges(
    text: str, parse: Callable[[str], float], what: str, unit: str
) -> tuple[float, ...]:
    """Comma-separated values and START:STOP:STEP ranges ('20,50,100', '0:100:5,150'), each
    as `parse_range` takes it, in the order given, repeats dropped."""
    values = [v for part in text.split(",") for v in parse_range(part, parse, what, unit)]
    return tuple(dict.fromkeys(values))
