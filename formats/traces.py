"""Network traces for replay (docs/trace-format.md): the one loader of Mahimahi link traces and
of capacity and RTT tables (CSV or Parquet).

Every format becomes the same record: a piecewise-constant function of time, `edges_s` (the
n + 1 boundaries, from 0) and per segment the uplink capacity in bits/s and/or the RTT in ms.
A trace is periodic: past its end it starts again, as Mahimahi replays its link traces
(`curves.replay.link` applies that rule). Readers refuse what they cannot replay with one line
(FormatError naming the file): unsorted or negative times, NaN or negative values, empty
files, and files too large to load in bounded memory.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from formats.columns import check_types, read_csv, read_table
from formats.digest import file_sha256
from formats.errors import FormatError

TRACE_FORMATS = ("mahimahi", "csv", "parquet")
PACKET_BITS = 1500 * 8
"""A Mahimahi delivery opportunity carries one 1,500-byte packet."""
MAHIMAHI_BIN_S = 1e-3
"""Mahimahi's timestamps are milliseconds: each opportunity is spread over its millisecond."""
MAX_TRACE_BYTES = 256 * 2**20
"""The largest trace file read (a Mahimahi trace of an hour at 70 Mbps is about 200 MB; a
table at 10 ms is a few MB): a crafted file cannot make the reader take gigabytes (a 247 MB
Mahimahi file, 35.6 million lines, peaks at 0.6 GB resident)."""
MAX_TABLE_BYTES = 64 * 2**20
MAX_TRACE_ROWS = 5_000_000
"""The largest table trace and the most rows it may hold (a Parquet file's from its footer,
before the data): a table costs about 40 bytes a row while read (a crafted 256 MB CSV of 25
million short rows peaked at 1.6 GB), Mahimahi about 17 bytes a line. An hour at 1 ms is 3.6
million rows: 46 MB of Parquet."""
MAX_TRACE_S = 7 * 86_400.0
"""The longest trace read (a week); a replay is bounded separately (curves.replay)."""
TIME, UPLINK, RTT = "time_s", "uplink_mbps", "rtt_ms"
TABLE_SCHEMA = pa.schema([(TIME, pa.float64()), (UPLINK, pa.float64()), (RTT, pa.float64())])
"""The table columns a trace reader uses; any other column is ignored."""
_PARQUET_MAGIC = b"PAR1"
_DIGITS = re.compile(rb"\s*[-+]?\d+\s*")


@dataclass(frozen=True, eq=False)
class Trace:
    """A trace file as piecewise-constant functions over [0, duration): segment i covers
    [edges_s[i], edges_s[i + 1]). `uplink_bps` (capacity, bits/s) is None for an RTT-only
    table, `rtt_ms` None where the file has no RTT."""

    path: str
    format: str
    sha256: str
    edges_s: npt.NDArray[np.float64]
    uplink_bps: npt.NDArray[np.float64] | None
    rtt_ms: npt.NDArray[np.float64] | None

    @property
    def duration_s(self) -> float:
        return float(self.edges_s[-1])

    @property
    def segments(self) -> int:
        return len(self.edges_s) - 1


def detect_format(path: str | Path) -> str:
    """The trace format a file's content names: Parquet by its magic bytes, Mahimahi when the
    first line is a bare integer (a millisecond timestamp), else a CSV table."""
    with open(path, "rb") as f:
        head = f.read(4096)
    if head.startswith(_PARQUET_MAGIC):
        return "parquet"
    first = head.split(b"\n", 1)[0]
    return "mahimahi" if _DIGITS.fullmatch(first) else "csv"


def read_trace(path: str | Path, trace_format: str | None = None, *, uplink: bool = True) -> Trace:
    """Read a trace, in `trace_format` or the one its content names (`detect_format`).

    With `uplink` (a capacity trace) the file must give the capacity: a Mahimahi trace, or a
    table with `uplink_mbps`; without it (an RTT trace, `--rtt-trace`) a table with `rtt_ms`.
    FormatError names the file and the first problem.
    """
    file = Path(path)
    if trace_format is not None and trace_format not in TRACE_FORMATS:
        raise FormatError(f"unknown trace format {trace_format!r}: use {', '.join(TRACE_FORMATS)}")
    if not file.is_file():
        raise FormatError(f"{file}: no such trace file")
    size = os.stat(file).st_size
    if size == 0:
        raise FormatError(f"{file}: empty trace")
    if size > MAX_TRACE_BYTES:
        raise FormatError(
            f"{file}: {size:,} bytes, more than the {MAX_TRACE_BYTES:,} a trace may have"
        )
    fmt = trace_format or detect_format(file)
    if fmt != "mahimahi" and size > MAX_TABLE_BYTES:
        raise FormatError(
            f"{file}: {size:,} bytes, more than the {MAX_TABLE_BYTES:,} a trace table may have"
        )
    capacity: npt.NDArray[np.float64] | None
    if fmt == "mahimahi":
        if not uplink:
            raise FormatError(f"{file}: a Mahimahi trace has no RTT; give a table with {RTT}")
        edges, capacity = _mahimahi(file)
        rtt = None
    else:
        edges, capacity, rtt = _table(file, fmt, uplink)
    if edges[-1] > MAX_TRACE_S:
        raise FormatError(f"{file}: lasts {edges[-1]:,.0f} s, more than {MAX_TRACE_S:,.0f} s")
    return Trace(str(file), fmt, file_sha256(file), edges, capacity, rtt)


def _mahimahi(file: Path) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Opportunities per millisecond, periodic with the last timestamp as period (Mahimahi's
    rule: an opportunity at the last timestamp falls on 0 of the next repetition)."""
    try:
        table = pacsv.read_csv(
            file,
            read_options=pacsv.ReadOptions(column_names=["ms"]),
            parse_options=pacsv.ParseOptions(ignore_empty_lines=False),
            # int32 halves the memory: MAX_TRACE_S is far below 2**31 ms (24 days)
            convert_options=pacsv.ConvertOptions(column_types={"ms": pa.int32()}),
        )
    except (OSError, pa.ArrowException) as exc:
        raise FormatError(f"{file}: not a Mahimahi trace ({' '.join(str(exc).split())})") from None
    if table.column("ms").null_count:
        raise FormatError(f"{file}: an empty line (Mahimahi refuses them)")
    ms = table.column("ms").to_numpy()
    del table
    step = np.diff(ms)
    if (step < 0).any():
        raise FormatError(f"{file}: timestamps are not sorted (they must never decrease)")
    if ms[0] < 0:
        raise FormatError(f"{file}: a negative timestamp")
    period = int(ms[-1])
    if period == 0:
        raise FormatError(f"{file}: the trace must last more than 0 ms (its last timestamp)")
    # Runs of equal timestamps (sorted: no sort needed); the last timestamp's run is
    # millisecond 0 of the next repetition.
    first = np.concatenate([[0], np.flatnonzero(step) + 1])
    del step
    bins, counts = ms[first], np.diff(np.append(first, len(ms)))
    bins, counts, wrapped = bins[:-1], counts[:-1], counts[-1]
    if bins.size and bins[0] == 0:
        counts[0] += wrapped
    else:
        bins, counts = np.insert(bins, 0, 0), np.insert(counts, 0, wrapped)
    # Each occupied millisecond is a segment [m, m + 1), followed by a segment carrying
    # nothing up to the next occupied one where there is a gap (bins[0] is 0).
    gap = np.append(bins[1:], period) > bins + 1
    width = 1 + gap.astype(np.int64)
    at = np.cumsum(width) - width
    starts = np.empty(int(width.sum()), dtype=np.int64)
    rate = np.zeros(len(starts))
    starts[at], rate[at] = bins, counts * (PACKET_BITS / MAHIMAHI_BIN_S)
    starts[at[gap] + 1] = bins[gap] + 1
    keep = np.concatenate([[True], np.diff(rate) != 0.0])  # merge equal neighbours
    edges = np.append(starts[keep], period) * MAHIMAHI_BIN_S
    return edges, rate[keep]


def _table(
    file: Path, fmt: str, uplink: bool
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64] | None, npt.NDArray[np.float64] | None]:
    """A table's rows as segments: each row's values hold from its time to the next row's;
    the last row for as long as the interval before it. The trace starts at the first row."""
    if fmt == "parquet":
        try:
            rows = pq.ParquetFile(file).metadata.num_rows
        except (OSError, pa.ArrowException) as exc:
            raise FormatError(f"{file}: not a readable Parquet file ({exc})") from None
        if rows > MAX_TRACE_ROWS:
            raise FormatError(f"{file}: {rows:,} rows, more than {MAX_TRACE_ROWS:,}")
        table = read_table(file)
        check_types(file, table, TABLE_SCHEMA)
    else:
        table = read_csv(file, {field.name: field.type for field in TABLE_SCHEMA})
        if table.num_rows > MAX_TRACE_ROWS:
            raise FormatError(f"{file}: {table.num_rows:,} rows, more than {MAX_TRACE_ROWS:,}")
    wanted = (TIME, UPLINK) if uplink else (TIME, RTT)
    missing = [c for c in wanted if c not in table.column_names]
    if missing:
        raise FormatError(f"{file}: a trace table needs columns {', '.join(missing)}")
    values = {}
    for name in (TIME, UPLINK, RTT):
        if name not in table.column_names or (name == UPLINK and not uplink):
            continue
        column = table.column(name)
        if column.null_count:
            raise FormatError(f"{file}: missing or NaN values in {name}")
        try:
            values[name] = column.cast(pa.float64()).to_numpy()
        except (pa.ArrowException, ValueError) as exc:  # e.g. a dictionary of strings
            raise FormatError(f"{file}: {name} is not numbers ({exc})") from None
        if not np.isfinite(values[name]).all():
            raise FormatError(f"{file}: {name} holds NaN or infinite values")
        if (values[name] < 0).any():
            raise FormatError(f"{file}: {name} holds negative values")
    time = values[TIME]
    if len(time) < 2:
        raise FormatError(f"{file}: a trace table needs at least two rows (one interval)")
    if (np.diff(time) <= 0).any():
        raise FormatError(f"{file}: {TIME} must increase from row to row")
    start = time - time[0]
    edges = np.append(start, start[-1] + (start[-1] - start[-2]))
    capacity = values[UPLINK] * 1e6 if UPLINK in values else None
    return edges, capacity, values.get(RTT)
