"""The one place the evaluator touches the toolkit's file formats (the `formats` layer): the
accuracy table the compiler reads, and the evaluator's own per-frame and shard files, which
carry the same header and metadata key."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from evaluator.errors import EvalInputError
from formats.atomic import atomic_output
from formats.digest import file_sha256
from formats.errors import FormatError
from formats.header import header
from formats.metadata import read_metadata, with_metadata
from formats.tables import (
    ACCURACY_SCHEMA,
    ACCURACY_TABLE_KIND,
    AccuracyRow,
    codec_is_lossless,
    read_accuracy_table,
)
from formats.tables import SCHEMA_VERSION as TABLES_SCHEMA_VERSION
from formats.windows import WINDOWS_SCHEMA, write_window_table

SCHEMA_VERSION = "1.0.0"
"""The evaluator's own files (per-frame accuracy, shards); accuracy tables carry the tables'."""

__all__ = [
    "ACCURACY_SCHEMA",
    "ACCURACY_TABLE_KIND",
    "WINDOWS_SCHEMA",
    "AccuracyRow",
    "atomic_dir",
    "atomic_output",
    "check_accuracy_table",
    "codec_is_lossless",
    "file_sha256",
    "read_meta",
    "write_parquet",
    "write_window_table",
]


def write_parquet(path: str | Path, table: pa.Table, kind: str, meta: Mapping[str, Any]) -> None:
    """Write `table` atomically with the `turbo` header of `kind` plus `meta`."""
    version = TABLES_SCHEMA_VERSION if kind == ACCURACY_TABLE_KIND else SCHEMA_VERSION
    with atomic_output(path) as tmp:
        pq.write_table(with_metadata(table, {**meta, **header(kind, version)}), tmp)


def read_meta(path: str | Path, kind: str) -> dict[str, Any]:
    """The `turbo` metadata of a Parquet file this package wrote, checked to be of `kind`."""
    try:
        return read_metadata(path, kind, SCHEMA_VERSION)
    except FormatError as exc:
        raise EvalInputError(str(exc)) from None


@contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a temporary folder beside `path`; on success rename it into place, so a reader
    sees either no folder or a complete one (an interrupted shard leaves nothing). What
    appeared at `path` meanwhile is never deleted: the rename then fails (not empty)."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    try:
        yield tmp
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


def check_accuracy_table(path: str | Path) -> tuple[AccuracyRow, ...]:
    """Read back a written accuracy table as the compiler does (`turbo-curves build`)."""
    try:
        return read_accuracy_table(path)
    except FormatError as exc:
        raise EvalInputError(str(exc)) from None
