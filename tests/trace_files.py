"""Synthetic network traces for the replay tests, in every format the reader takes: the tests
generate their traces (no third-party trace data is in the repository).

A trace here is (edges_s, mbps): segment i holds mbps[i] from edges_s[i] to edges_s[i + 1].
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

Steps = tuple[np.ndarray, np.ndarray]
PACKET_MBPS = 12.0
"""One Mahimahi opportunity per millisecond is 1,500 bytes per ms: 12 Mbps."""


def constant(mbps: float, seconds: float) -> Steps:
    return np.array([0.0, seconds]), np.array([mbps])


def step(before: float, after: float, at_s: float, seconds: float) -> Steps:
    return np.array([0.0, at_s, seconds]), np.array([before, after])


def on_off(on_mbps: float, on_s: float, off_s: float, seconds: float) -> Steps:
    """`on_mbps` for `on_s`, nothing for `off_s`, again (a car under bridges)."""
    cycle = on_s + off_s
    starts = np.arange(0.0, seconds, cycle)
    edges = np.sort(np.concatenate([starts, starts + on_s, [seconds]]))
    edges = edges[edges <= seconds]
    values = np.tile([on_mbps, 0.0], len(edges))[: len(edges) - 1]
    return edges, values


def random_walk(seed: int, mean_mbps: float, step_s: float, seconds: float) -> Steps:
    """A reflected random walk around `mean_mbps` (steps of 10% of it), never below 0."""
    rng = np.random.default_rng(seed)
    n = round(seconds / step_s)
    walk = mean_mbps + np.cumsum(rng.normal(0.0, 0.1 * mean_mbps, n))
    return np.arange(n + 1) * step_s, np.abs(walk)


def write_table(path: Path, trace: Steps, rtt_ms: Sequence[float] | None = None) -> Path:
    """As a table (CSV or Parquet by suffix): one row per segment, the last segment split in
    two equal rows (the reader holds the last row for as long as the interval before it)."""
    edges, mbps = trace
    times = [*edges[:-1], (edges[-2] + edges[-1]) / 2]
    columns = {"time_s": times, "uplink_mbps": [*mbps, mbps[-1]]}
    if rtt_ms is not None:
        columns["rtt_ms"] = [*rtt_ms, rtt_ms[-1]]
    table = pa.table(columns)
    if path.suffix == ".parquet":
        pq.write_table(table, path)
    else:
        pa.csv.write_csv(table, path)
    return path


def write_mahimahi(path: Path, trace: Steps) -> Path:
    """As Mahimahi opportunities: per millisecond, the packets the capacity allows, rounding
    the running total (so a rate that is a multiple of 12 Mbps is exact). The trace's length
    is its last timestamp, an opportunity of the next repetition's millisecond 0: one of
    millisecond 0's moves there (a trace without one at 0 gains one packet there)."""
    edges, mbps = trace
    ms = round(edges[-1] * 1e3)
    start = np.arange(ms) / 1e3
    rate = mbps[np.searchsorted(edges, start, side="right") - 1]
    total = np.floor(np.cumsum(rate / PACKET_MBPS) + 1e-9)
    counts = np.diff(np.concatenate([[0.0], total])).astype(int)
    stamps = np.repeat(np.arange(ms), counts)
    # Mahimahi's period is the last timestamp: one of ms 0's moves there
    stamps = np.append(stamps[1:] if counts[0] else stamps, ms)
    path.write_text("".join(f"{s}\n" for s in stamps))
    return path
