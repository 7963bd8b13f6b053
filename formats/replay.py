"""Replay results (docs/replay-format.md): one Parquet file holding the per-frame and the
per-period log of `turbo-curves replay`, told apart by the `record` column, with the bundle ID,
every trace's digest, every setting and the summary in its `turbo` metadata (kind `replay`).

Frame rows leave the period columns null and period rows the frame columns; the columns they
share come first. A report reads the summary back (`read_replay(...)[2]["summary"]`) without
re-running the replay.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from formats.atomic import atomic_output
from formats.columns import check_types, read_table
from formats.errors import FormatError
from formats.header import header
from formats.metadata import read_metadata, with_metadata

KIND = "replay"
SCHEMA_VERSION = "1.0.0"
RECORDS = ("frame", "period")
_TEXT = pa.dictionary(pa.int32(), pa.string())
SHARED = [
    ("trace", _TEXT),
    ("policy", _TEXT),
    ("service", _TEXT),
    ("period", pa.int32()),
    ("config", _TEXT),
    ("rate_bps", pa.float64()),
    ("rtt_ms", pa.float64()),
    ("window", pa.int32()),
]
"""Columns of both records: which replay (trace, policy), the service, the allocation period
(for a frame: the one it was captured in) and its configuration, allocated rate, RTT and
accuracy window."""
FRAME_ONLY = [
    ("frame", pa.int32()),
    ("capture_s", pa.float64()),
    ("offloaded", pa.bool_()),
    ("size_bits", pa.float64()),
    ("send_s", pa.float64()),
    ("deadline_s", pa.float64()),
    ("delivered_bits", pa.float64()),
    ("done_s", pa.float64()),
    ("late", pa.bool_()),
    ("dropped", pa.bool_()),
    ("accuracy", pa.float64()),
]
PERIOD_ONLY = [
    ("start_s", pa.float64()),
    ("end_s", pa.float64()),
    ("capacity_bps", pa.float64()),
    ("estimate_bps", pa.float64()),
    ("sent_bits", pa.float64()),
    ("fallback", _TEXT),
    ("note", _TEXT),
]
FRAME_SCHEMA = pa.schema(SHARED + FRAME_ONLY)
PERIOD_SCHEMA = pa.schema(SHARED + PERIOD_ONLY)
SCHEMA = pa.schema([("record", _TEXT), *SHARED, *FRAME_ONLY, *PERIOD_ONLY])


def _padded(table: pa.Table, record: str) -> pa.Table:
    """`table` in SCHEMA's columns: its record name, the other record's columns null."""
    columns = {
        "record": pa.DictionaryArray.from_arrays(
            pa.array([0] * table.num_rows, pa.int32()), pa.array([record])
        )
    }
    for field in SCHEMA:
        if field.name == "record":
            continue
        if field.name in table.column_names:
            columns[field.name] = table.column(field.name).cast(field.type)
        else:
            columns[field.name] = pa.nulls(table.num_rows, field.type)
    return pa.table(columns, schema=SCHEMA)


def write_replay(
    path: str | Path, frames: pa.Table, periods: pa.Table, meta: Mapping[str, Any]
) -> None:
    """Write both logs atomically (formats.atomic) as one table, frames first, with the
    header and `meta` under the `turbo` metadata key."""
    table = pa.concat_tables([_padded(frames, "frame"), _padded(periods, "period")])
    table = with_metadata(table.unify_dictionaries(), {**meta, **header(KIND, SCHEMA_VERSION)})
    with atomic_output(path) as tmp:
        pq.write_table(table, tmp)


def read_replay(path: str | Path) -> tuple[pa.Table, pa.Table, dict[str, Any]]:
    """(frames, periods, metadata) of a replay file; FormatError if it is not one."""
    file = Path(path)
    if not file.is_file():
        raise FormatError(f"{file}: no such replay file")
    meta = read_metadata(file, KIND, SCHEMA_VERSION)
    table = read_table(file)
    check_types(file, table, SCHEMA)
    missing = [n for n in SCHEMA.names if n not in table.column_names]
    if missing:
        raise FormatError(f"{file}: lacks columns {', '.join(missing)}")
    record = table.column("record").cast(pa.string())
    unknown = set(pc.unique(record).to_pylist()) - set(RECORDS)
    if unknown:
        raise FormatError(f"{file}: unknown records {sorted(map(str, unknown))}")
    frames = table.filter(pc.equal(record, "frame")).select(FRAME_SCHEMA.names)
    periods = table.filter(pc.equal(record, "period")).select(PERIOD_SCHEMA.names)
    return frames, periods, meta
