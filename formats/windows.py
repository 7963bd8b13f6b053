"""Per-window accuracy (paper section 5.1.1, the N-windowed policy): one accuracy per (window,
service, configuration), for the allocator to use in that window instead of the bundle's.

The same columns are a standalone table (kind `window-accuracy`, written by `turbo-eval
windows`, read by `turbo-curves build --window-accuracy`) and the optional `windows.parquet`
member of a bundle (docs/bundle-format.md). Windows are numbered 0, 1, ... in (segment, time)
order; `start` is the index of the window's first moment within its segment.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from formats.atomic import atomic_output
from formats.errors import FormatError
from formats.header import header
from formats.metadata import read_metadata, with_metadata

SCHEMA_VERSION = "1.0.0"
KIND = "window-accuracy"
WINDOWS_SCHEMA = pa.schema(
    [
        ("window", pa.int32()),
        ("segment", pa.string()),
        ("start", pa.int32()),
        ("service", pa.string()),
        ("config", pa.string()),
        ("accuracy", pa.float64()),
    ]
)


def check_windows(origin: str, table: pa.Table) -> pa.Table:
    """`table` with exactly the schema's columns (cast), checked: no nulls, accuracies in
    [0, 1], window numbers >= 0 (a number without rows keeps every accuracy), one row per
    (window, service, configuration), and one segment and start per window. FormatError
    names the first problem."""
    missing = [n for n in WINDOWS_SCHEMA.names if n not in table.column_names]
    if missing:
        raise FormatError(f"{origin}: lacks columns {', '.join(missing)}")
    try:
        table = table.select(WINDOWS_SCHEMA.names).cast(WINDOWS_SCHEMA)
    except (pa.ArrowException, ValueError) as exc:
        raise FormatError(f"{origin}: columns of the wrong type ({exc})") from None
    if nulls := [c for c in WINDOWS_SCHEMA.names if table.column(c).null_count]:
        raise FormatError(f"{origin}: missing values in {', '.join(nulls)}")
    accuracy = table.column("accuracy").to_numpy()
    if not (np.isfinite(accuracy) & (accuracy >= 0) & (accuracy <= 1)).all():
        raise FormatError(f"{origin}: accuracies must be numbers in [0, 1]")
    if table.num_rows and pc.min(table.column("window")).as_py() < 0:
        raise FormatError(f"{origin}: window numbers must not be negative")
    rows = table.select(["window", "segment", "start", "service", "config"]).to_pylist()
    if len({(r["window"], r["service"], r["config"]) for r in rows}) != len(rows):
        raise FormatError(f"{origin}: more than one row per (window, service, config)")
    where = {(r["window"], r["segment"], r["start"]) for r in rows}
    if len(where) != len({w for w, _, _ in where}):
        raise FormatError(f"{origin}: a window with more than one segment or start")
    return table


def write_window_table(path: str | Path, table: pa.Table, meta: Mapping[str, Any]) -> None:
    """Write atomically, with the header and `meta` under the `turbo` metadata key."""
    checked = check_windows(str(path), table)
    with atomic_output(path) as tmp:
        pq.write_table(with_metadata(checked, {**meta, **header(KIND, SCHEMA_VERSION)}), tmp)


def read_window_table(path: str | Path) -> tuple[pa.Table, dict[str, Any]]:
    """A window-accuracy table and its metadata; FormatError if it is not one."""
    file = Path(path)
    if not file.is_file():
        raise FormatError(f"{file}: no such window-accuracy table")
    meta = read_metadata(file, KIND, SCHEMA_VERSION)
    try:
        table = pq.read_table(file)
    except (OSError, pa.ArrowException) as exc:
        raise FormatError(f"{file}: not a readable Parquet file ({exc})") from None
    return check_windows(str(file), table), meta


def window_accuracies(table: pa.Table, window: int) -> dict[tuple[str, str], float]:
    """(service, config) -> accuracy in `window` of a checked table."""
    rows = table.filter(pc.equal(table.column("window"), window))
    return {
        (s, c): float(a)
        for s, c, a in zip(
            rows.column("service").to_pylist(),
            rows.column("config").to_pylist(),
            rows.column("accuracy").to_pylist(),
            strict=True,
        )
    }
