"""The one place the evaluator touches the toolkit's file formats.

Today they live in `curves.tables` and `profiler.storage`; when they move to `formats/`, only
the imports below change.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from curves.errors import CurvesInputError
from curves.tables import (
    ACCURACY_SCHEMA,
    ACCURACY_TABLE_KIND,
    AccuracyRow,
    codec_is_lossless,
    header,
    read_accuracy_table,
)
from evaluator.errors import EvalInputError
from profiler.storage import METADATA_KEY, atomic_output, file_sha256

__all__ = [
    "ACCURACY_SCHEMA",
    "ACCURACY_TABLE_KIND",
    "AccuracyRow",
    "atomic_dir",
    "atomic_output",
    "check_accuracy_table",
    "codec_is_lossless",
    "file_sha256",
    "header",
    "read_meta",
    "write_parquet",
]


def write_parquet(path: str | Path, table: pa.Table, kind: str, meta: Mapping[str, Any]) -> None:
    """Write `table` atomically with the `turbo` header of `kind` plus `meta`."""
    full = {**meta, **header(kind)}
    arrow = table.replace_schema_metadata({METADATA_KEY: json.dumps(full, sort_keys=True)})
    with atomic_output(path) as tmp:
        pq.write_table(arrow, tmp)


def read_meta(path: str | Path, kind: str) -> dict[str, Any]:
    """The `turbo` metadata of a Parquet file this package wrote, checked to be of `kind`."""
    try:
        raw = pq.read_schema(path).metadata or {}
        meta = json.loads(raw[METADATA_KEY])
    except (OSError, pa.ArrowException, KeyError, ValueError) as exc:
        raise EvalInputError(f"{path}: not a TURBO {kind} file ({exc})") from None
    if not isinstance(meta, dict) or meta.get("kind") != kind:
        raise EvalInputError(f"{path}: not a TURBO {kind} file")
    return meta


@contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a temporary folder beside `path`; on success rename it into place, so a reader
    sees either no folder or a complete one (an interrupted shard leaves nothing)."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    try:
        yield tmp
        if target.exists():
            shutil.rmtree(target)
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


def check_accuracy_table(path: str | Path) -> tuple[AccuracyRow, ...]:
    """Read back a written accuracy table as the compiler does (`turbo-curves build`)."""
    try:
        return read_accuracy_table(path)
    except CurvesInputError as exc:
        raise EvalInputError(str(exc)) from None
