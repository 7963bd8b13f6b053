"""Profiles: the stage table, its samples sidecar and the resume checkpoint's path
(docs/profile-format.md). Pure pyarrow: the curve compiler reads profiles without torch."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from formats.atomic import atomic_output
from formats.digest import file_sha256
from formats.errors import FormatError
from formats.header import header
from formats.metadata import read_metadata, with_metadata

SCHEMA_VERSION = "1.3.0"
"""1.1.0 added the samples file's `source` column; 1.2.0 the header's `machine` field; 1.3.0
the stage table's `interfered` column, the samples' `cpu_ns` and metadata `interference` and
`device.state`. Readers of 1.x accept every 1.y (a column added since reads as null)."""
PROFILE_KIND = "profile"
SAMPLES_KIND = "profile-samples"

STAGE_SCHEMA = pa.schema(
    [
        ("stage_id", pa.string()),
        ("op", pa.string()),
        ("source", pa.string()),
        ("params", pa.string()),
        ("device", pa.string()),
        ("requested", pa.int64()),
        ("n", pa.int64()),
        ("warmup", pa.int64()),
        *[
            (f"{s}_ms", pa.float64())
            for s in ("mean", "std", "min", "p50", "p90", "p99", "max", "p99_upper")
        ],
        ("enough_for_p99", pa.bool_()),
        ("noisy", pa.bool_()),
        ("interfered", pa.bool_()),
        *[(f"bits_{s}", pa.float64()) for s in ("mean", "p50", "p99", "max")],
    ]
)
SAMPLE_SCHEMA = pa.schema(
    [
        ("stage_id", pa.string()),
        ("index", pa.int64()),
        ("source", pa.string()),
        ("frame", pa.int64()),
        ("time_ns", pa.int64()),
        ("bits", pa.int64()),
        ("cpu_ns", pa.int64()),
    ]
)
ADDED_COLUMNS = frozenset({"interfered", "cpu_ns"})
"""Columns added in a 1.y: a file from before them reads them as null."""
TIME_COLUMNS = ("mean_ms", "min_ms", "p50_ms", "p90_ms", "p99_ms", "max_ms")
BITS_COLUMNS = ("bits_mean", "bits_p50", "bits_p99", "bits_max")


def _sibling(profile_path: str | Path, kind: str) -> Path:
    """`x.parquet` -> `x.{kind}.parquet`, beside it."""
    p = Path(profile_path)
    return p.with_name(f"{p.name.removesuffix('.parquet')}.{kind}.parquet")


def samples_path(profile_path: str | Path) -> Path:
    """The sidecar of `x.parquet` is `x.samples.parquet`."""
    return _sibling(profile_path, "samples")


def checkpoint_path(profile_path: str | Path) -> Path:
    """The resume checkpoint of `x.parquet` is `x.checkpoint.parquet`."""
    return _sibling(profile_path, "checkpoint")


def write_profile(
    path: str | Path, stages: pa.Table, samples: pa.Table, meta: Mapping[str, Any]
) -> None:
    """Write the sidecar, then the profile that records the sidecar's digest."""
    sidecar = samples_path(path)
    with atomic_output(sidecar) as tmp:
        samples_meta = {**header(SAMPLES_KIND, SCHEMA_VERSION), **meta}
        pq.write_table(with_metadata(samples.cast(SAMPLE_SCHEMA), samples_meta), tmp)
    meta = {**meta, "samples": {"file": sidecar.name, "sha256": file_sha256(sidecar)}}
    with atomic_output(path) as tmp:
        profile_meta = {**meta, **header(PROFILE_KIND, SCHEMA_VERSION)}
        pq.write_table(with_metadata(stages.cast(STAGE_SCHEMA), profile_meta), tmp)


@dataclass(frozen=True)
class Profile:
    """A read profile: the stage rows keyed by id, and the metadata."""

    path: str
    meta: dict[str, Any]
    stages: dict[str, dict[str, Any]]

    @property
    def configurations(self) -> list[dict[str, Any]]:
        return list(self.meta.get("configurations", []))

    def samples(self) -> pa.Table:
        """The raw samples, after checking the sidecar's digest."""
        sidecar = Path(self.path).with_name(self.meta["samples"]["file"])
        if not sidecar.is_file():
            raise FormatError(f"{self.path}: samples file {sidecar} is missing")
        if file_sha256(sidecar) != self.meta["samples"]["sha256"]:
            raise FormatError(f"{sidecar}: digest does not match its profile")
        read_metadata(sidecar, SAMPLES_KIND, SCHEMA_VERSION)
        return pq.read_table(sidecar)


def read_profile(path: str | Path) -> Profile:
    """Read and validate a profile: kind, schema major, columns, finite non-negative values."""
    if not Path(path).is_file():
        raise FormatError(f"{path}: no such profile file")
    meta = read_metadata(path, PROFILE_KIND, SCHEMA_VERSION)
    table = pq.read_table(path)
    missing = [
        c for c in STAGE_SCHEMA.names if c not in table.column_names and c not in ADDED_COLUMNS
    ]
    if missing:
        raise FormatError(f"{path}: missing columns {', '.join(missing)}")
    added = {c: None for c in ADDED_COLUMNS & set(STAGE_SCHEMA.names)}
    rows = {r["stage_id"]: {**added, **r} for r in table.to_pylist()}
    if len(rows) != table.num_rows:
        raise FormatError(f"{path}: duplicate stage_id rows")
    for sid, row in rows.items():
        columns = BITS_COLUMNS if row["op"] == "payload" else TIME_COLUMNS
        for col in columns:
            value = row[col]
            if value is None or not math.isfinite(value) or value < 0:
                raise FormatError(f"{path}: stage {sid}: {col} is {value!r}")
    return Profile(path=str(path), meta=meta, stages=rows)
