"""The bundle archive: one ZIP of Parquet tables and a JSON manifest (docs/bundle-format.md).

This module writes the archive atomically and reads it back refusing, before it decompresses
anything, what a crafted archive could use to fool a reader: duplicate entry names (readers
disagree on which copy counts), members the manifest does not list, members larger than the
manifest records, and archives over a size cap. The bundle ID is the SHA-256 of the manifest
bytes: the manifest records every member's digest, so the ID covers the whole bundle.
"""

from __future__ import annotations

import io
import itertools
import json
import zipfile
import zlib
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from formats.atomic import atomic_output
from formats.digest import bytes_sha256
from formats.documents import NUMBER, Each, Maybe, OrNull, Shape, check_shape, load_json
from formats.errors import FormatError
from formats.header import header
from formats.metadata import check_schema_version, minor_version
from formats.tables import CONFIG_SCHEMA
from formats.windows import WINDOWS_SCHEMA

SCHEMA_VERSION = "2.0.0"
"""2.0.0 stores a frontier only at the grid RTTs where it is small (one row group each, the
manifest's `frontier.epsilon_per_rtt` null elsewhere: the vehicle solves exactly there), and
critical bandwidths as whole bits/s; a 1.x reader cannot allocate at an RTT without a frontier,
so the major changed. It also records `table_statistics` and `unused_rows` (configuration-table
rows at another statistic beside measured ones, and measured profile rows no configuration
uses). Readers of 2.x read every 2.y and refuse 1.x bundles (rebuild them)."""
KIND = "bundle"
FORMAT = "turbo-curves-bundle"
MANIFEST = "manifest.json"
MAX_BUNDLE_BYTES = 256 * 2**20
"""Default cap on the archive's size and on its members' total uncompressed size."""
MAX_MANIFEST_BYTES = 16 * 2**20
UNITS = {"bandwidth": "bits/s", "size": "bits", "time": "ms", "rtt": "ms"}

CONFIGURATIONS_SCHEMA = pa.schema(
    [
        *[f for f in CONFIG_SCHEMA if f.name != "service"],
        ("service", pa.string()),
        ("accuracy", pa.float64()),
        ("accuracy_source", pa.string()),
        ("accuracy_note", pa.string()),
    ]
)
STEPS_SCHEMA = pa.schema(
    [
        ("rtt_ms", pa.float64()),
        ("service", pa.string()),
        ("step", pa.int32()),
        ("config", pa.string()),
        ("bandwidth_bps", pa.float64()),
        ("utility", pa.float64()),
        ("accuracy", pa.float64()),
    ]
)
DROPPED_SCHEMA = pa.schema(
    [
        ("rtt_ms", pa.float64()),
        ("service", pa.string()),
        ("config", pa.string()),
        ("reason", pa.string()),
    ]
)
FRONTIER_SCHEMA = pa.schema(
    [
        ("rtt_ms", pa.float64()),
        ("point", pa.int32()),
        ("bandwidth_bps", pa.float64()),
        ("utility", pa.float64()),
        ("choice", pa.list_(pa.int32())),
    ]
)
MEMBERS: Mapping[str, pa.Schema] = {
    "configurations.parquet": CONFIGURATIONS_SCHEMA,
    "steps.parquet": STEPS_SCHEMA,
    "dropped.parquet": DROPPED_SCHEMA,
    "frontier.parquet": FRONTIER_SCHEMA,
}
OPTIONAL_MEMBERS: Mapping[str, pa.Schema] = {"windows.parquet": WINDOWS_SCHEMA}
"""Members a bundle may have (since 1.2.0): per-window accuracies (formats.windows)."""


@dataclass(frozen=True)
class InputFile:
    """A file a bundle was built from, recorded with its digest."""

    role: str
    path: str
    sha256: str


@dataclass(frozen=True)
class BundleArchive:
    """A read archive: the manifest, the known member tables, and the bundle ID.

    Members asked for lazily are in `files` instead of `tables`: digest, columns and row count
    checked, their row groups not yet decoded (`pyarrow.parquet.ParquetFile.read_row_group`).
    """

    manifest: dict[str, Any]
    tables: dict[str, pa.Table]
    bundle_id: str
    files: dict[str, pq.ParquetFile] = field(default_factory=dict)


ACCURACY_PROVENANCE: Shape = {
    "source": Maybe(OrNull(str)),
    "dataset": Maybe(
        {
            "kind": Maybe(str),
            "digest": Maybe(str),
            "frames": Maybe(int),
            "boxes": Maybe(int),
            "random_weights": Maybe([str]),
        }
    ),
    "metric": Maybe(OrNull(str)),
    "library": Maybe(OrNull(Each(str))),
}
"""The manifest's `accuracy_provenance`: what a measured accuracy table's metadata says of
its data (`build` copies it, and refuses a table whose metadata says it otherwise)."""
WINDOWS_ENTRY: Shape = {"size": OrNull(int), "count": int, "policy": OrNull(str)}
"""The manifest's `windows`: the window-accuracy table's size, count and policy."""
MANIFEST_TYPES: Mapping[str, Shape] = {
    "services": [
        {"name": str, "task": str, "slo_ms": NUMBER, "weight": {"a": NUMBER, "b": NUMBER}}
    ],
    "rtt_ms": [NUMBER],
    "statistic": str,
    "charge_download": bool,
    "weak_rows": [{"service": str, "config": str, "stage": str, "why": str}],
    "table_statistics": [{"input": str, "statistic": str, "configurations": int}],
    "unused_rows": [{"profile": str, "stage": str, "why": str, "configurations": [str]}],
    "slo_ms": Each(NUMBER),
    "late_fallback": str,
    "late_on_vehicle": [{"service": str, "config": str, "t_exec_ms": NUMBER, "slo_ms": NUMBER}],
    "frontier": {
        "epsilon": Maybe(NUMBER),
        "relative": Maybe(bool),
        "max_points": Maybe(OrNull(int)),
        "epsilon_per_rtt": Maybe([OrNull(NUMBER)]),
    },
    "excluded": [{"service": str, "config": str, "reason": str}],
    "warnings": [str],
    "inputs": [{"role": str, "path": str, "sha256": str}],
    "accuracy_provenance": ACCURACY_PROVENANCE,
    "windows": WINDOWS_ENTRY,
    "units": Each(str),
    "device_classes": Each(str),
}
"""The shape (formats.documents) of each manifest key a command reads, down to the values
it reads (docs/bundle-format.md): `services` and `rtt_ms` are required, the others may be
absent (older minors) but not of another shape, so what loads, `show`, `plot`, `verify`,
`publish` (`device_classes`, side -> class, where a manifest records them) and the vehicle
can read."""
REQUIRED_MANIFEST_KEYS = ("services", "rtt_ms")


# --- writing ------------------------------------------------------------------------------


ROW_GROUPED = {"frontier.parquet": "rtt_ms"}
"""Members written with one row group per run of equal values of a column (its rows are
grouped by it): a reader reads one grid RTT's frontier without decoding the others."""


def _parquet_bytes(table: pa.Table, group_by: str | None = None) -> bytes:
    buffer = io.BytesIO()
    if group_by is None or table.num_rows == 0:
        pq.write_table(table, buffer)
        return buffer.getvalue()
    values = table[group_by].to_numpy()
    bounds = [0, *(np.flatnonzero(values[1:] != values[:-1]) + 1).tolist(), len(values)]
    with pq.ParquetWriter(buffer, table.schema) as writer:
        for start, stop in itertools.pairwise(bounds):
            writer.write_table(table.slice(start, stop - start))
    return buffer.getvalue()


def write_archive(
    path: str | Path, tables: Mapping[str, pa.Table], fields: Mapping[str, Any]
) -> None:
    """Write atomically each table of MEMBERS (and of OPTIONAL_MEMBERS given), then the
    manifest (the header, `fields`, and every member's digest, size and row count): a reader
    sees the old file or the whole new one, never a part."""
    names = [*MEMBERS, *(n for n in OPTIONAL_MEMBERS if n in tables)]
    blobs = {name: _parquet_bytes(tables[name], ROW_GROUPED.get(name)) for name in names}
    digests = {
        name: {"sha256": bytes_sha256(blob), "bytes": len(blob), "rows": tables[name].num_rows}
        for name, blob in blobs.items()
    }
    manifest = {
        **header(KIND, SCHEMA_VERSION),
        "format": FORMAT,
        **fields,
        "members": digests,
        "units": UNITS,
    }
    members = {**blobs, MANIFEST: json.dumps(manifest, indent=1, sort_keys=True).encode()}
    with atomic_output(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as archive:
        for name, blob in members.items():
            archive.writestr(zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0)), blob)


# --- reading ------------------------------------------------------------------------------


def _entries(path: Path, archive: zipfile.ZipFile, max_bytes: int) -> dict[str, zipfile.ZipInfo]:
    """The archive's entries by name, refusing duplicates, encrypted entries, compressions
    other than stored and deflated, and an oversized total, read from the central directory
    only."""
    infos = archive.infolist()
    odd = [
        i.filename
        for i in infos
        if i.flag_bits & 0x1 or i.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED)
    ]
    if odd:  # zipfile would raise RuntimeError / NotImplementedError on reading them
        raise FormatError(f"{path}: entries encrypted or of an unknown compression: {odd[0]}")
    doubled = sorted(name for name, n in Counter(i.filename for i in infos).items() if n > 1)
    if doubled:
        raise FormatError(f"{path}: duplicate entry names {', '.join(doubled)}")
    total = sum(i.file_size for i in infos)
    if total > max_bytes:
        raise FormatError(
            f"{path}: members hold {total} bytes uncompressed, over the cap of {max_bytes}"
        )
    return {i.filename: i for i in infos}


def _read_entry(path: Path, archive: zipfile.ZipFile, info: zipfile.ZipInfo, limit: int) -> bytes:
    """An entry's bytes, never more than `limit` (the size the reader was told to expect)."""
    with archive.open(info) as f:
        blob = f.read(limit + 1)
    if len(blob) > limit:
        raise FormatError(f"{path}: {info.filename} is larger than {limit} bytes")
    return blob


def _manifest_bytes(path: Path, archive: zipfile.ZipFile, entries: Mapping[str, Any]) -> bytes:
    info = entries.get(MANIFEST)
    if info is None:
        raise FormatError(f"{path}: no {MANIFEST}")
    if info.file_size > MAX_MANIFEST_BYTES:
        raise FormatError(f"{path}: {MANIFEST} is over {MAX_MANIFEST_BYTES} bytes")
    return _read_entry(path, archive, info, MAX_MANIFEST_BYTES)


ZIP_ERRORS = (
    OSError,
    EOFError,
    zlib.error,
    zipfile.BadZipFile,
    zipfile.LargeZipFile,
    NotImplementedError,
    RuntimeError,
)
"""What zipfile raises for a damaged or crafted archive: a short or corrupt deflate stream, an
unsupported compression method or "version needed to extract" (NotImplementedError), an entry
flagged as encrypted (RuntimeError: a password is required)."""


def _open(path: Path, max_bytes: int) -> zipfile.ZipFile:
    if not path.is_file():
        raise FormatError(f"{path}: no such bundle file")
    size = path.stat().st_size
    if size > max_bytes:
        raise FormatError(f"{path}: {size} bytes, over the bundle size cap of {max_bytes}")
    try:
        return zipfile.ZipFile(path)
    except ZIP_ERRORS as exc:
        raise FormatError(f"{path}: not a bundle archive ({exc})") from None


def bundle_id(path: str | Path, max_bytes: int = MAX_BUNDLE_BYTES) -> str:
    """The bundle's ID: the SHA-256 of its manifest bytes (the archive checks of
    `read_archive` that come before decompression included)."""
    file = Path(path)
    try:
        with _open(file, max_bytes) as archive:
            return bytes_sha256(_manifest_bytes(file, archive, _entries(file, archive, max_bytes)))
    except ZIP_ERRORS as exc:
        raise FormatError(f"{file}: not a bundle archive ({exc})") from None


def _parse_manifest(path: Path, blob: bytes) -> dict[str, Any]:
    manifest = load_json(blob, f"{path}: {MANIFEST}")
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        found = manifest.get("format") if isinstance(manifest, dict) else None
        raise FormatError(f"{path}: not a {FORMAT} (format {found!r})")
    check_schema_version(str(path), manifest.get("schema_version"), SCHEMA_VERSION)
    recorded = manifest.get("members")
    if not isinstance(recorded, dict) or not all(isinstance(v, dict) for v in recorded.values()):
        raise FormatError(f"{path}: manifest members is not an object of member objects")
    for key, shape in MANIFEST_TYPES.items():
        if key in manifest or key in REQUIRED_MANIFEST_KEYS:
            check_shape(manifest.get(key), shape, f"{path}: manifest {key}")
    return manifest


def _check_member_names(
    path: Path, manifest: Mapping[str, Any], recorded: set[str], present: set[str]
) -> None:
    """The four members (and any optional ones), each recorded in the manifest. Members this
    reader does not know are allowed only in a bundle of a newer minor version (a 1.x reader
    reads any 1.y): their sizes and digests are checked, their contents ignored."""
    if recorded != present or not set(MEMBERS) <= present:
        raise FormatError(
            f"{path}: members {sorted(present)} do not match the manifest's {sorted(recorded)}"
        )
    unknown = sorted(present - set(MEMBERS) - set(OPTIONAL_MEMBERS))
    found, ours = minor_version(manifest.get("schema_version")), minor_version(SCHEMA_VERSION)
    if unknown and not (found is not None and ours is not None and found > ours):
        raise FormatError(
            f"{path}: unknown members {', '.join(unknown)} in a bundle of schema "
            f"{manifest.get('schema_version')} (only a newer minor version may add members)"
        )


def _recorded_size(path: Path, name: str, entry: Mapping[str, Any], info: zipfile.ZipInfo) -> int:
    size = entry.get("bytes")
    if not isinstance(size, int) or isinstance(size, bool) or size < 0:
        raise FormatError(f"{path}: the manifest records no size for {name}")
    if info.file_size > size:
        raise FormatError(
            f"{path}: {name} holds {info.file_size} bytes, more than the {size} bytes the "
            "manifest records"
        )
    return size


def _same_type(found: pa.DataType, want: pa.DataType) -> bool:
    """A column's type is the schema's: strings may be dictionary-encoded (as read here), and a
    list's item field may have another name or nullability (other writers' conventions)."""
    if pa.types.is_dictionary(found):
        found = found.value_type
    if pa.types.is_list(found) and pa.types.is_list(want):
        return bool(found.value_type == want.value_type)
    return bool(found == want)


def _checked(
    path: Path, name: str, found_schema: pa.Schema, num_rows: int, schema: pa.Schema, rows: object
) -> None:
    """A known member's columns are of the schema's types and its row count is recorded."""
    missing = [c for c in schema.names if c not in found_schema.names]
    if missing:
        raise FormatError(f"{path}: {name} lacks columns {', '.join(missing)}")
    for field_ in schema:
        found = found_schema.field(field_.name).type
        if not _same_type(found, field_.type):
            raise FormatError(f"{path}: {name} column {field_.name} is {found}, not {field_.type}")
    if rows != num_rows:
        raise FormatError(f"{path}: {name} has {num_rows} rows, the manifest records {rows!r}")


def _table(path: Path, name: str, blob: bytes, schema: pa.Schema, rows: object) -> pa.Table:
    """A known member's table, its columns of the schema's types and its row count recorded."""
    strings = [f.name for f in schema if f.type == pa.string()]
    try:
        # ParquetFile, not read_table: read_table imports pyarrow.dataset (Acero, Substrait,
        # and pandas where installed), which reading one file on a vehicle does not need.
        # One thread: members are small, and a pool's wake-ups dominate on a busy machine.
        table = pq.ParquetFile(pa.BufferReader(blob), read_dictionary=strings).read(
            use_threads=False
        )
        table.validate(full=True)  # strings that are not UTF-8 pass Parquet's own checks
    except (OSError, pa.ArrowException) as exc:
        raise FormatError(f"{path}: {name} is not a readable Parquet table ({exc})") from None
    _checked(path, name, table.schema, table.num_rows, schema, rows)
    return table


def _file(path: Path, name: str, blob: bytes, schema: pa.Schema, rows: object) -> pq.ParquetFile:
    """A known member as an open Parquet file, checked from its footer as `_table` checks."""
    try:
        file = pq.ParquetFile(pa.BufferReader(blob))
        found = file.schema_arrow
    except (OSError, pa.ArrowException) as exc:
        raise FormatError(f"{path}: {name} is not a readable Parquet table ({exc})") from None
    _checked(path, name, found, file.metadata.num_rows, schema, rows)
    return file


def read_archive(
    path: str | Path, max_bytes: int = MAX_BUNDLE_BYTES, lazy: frozenset[str] = frozenset()
) -> BundleArchive:
    """Read and validate a bundle archive: the entry checks first (no duplicate names, sizes
    within the cap and the manifest's records, nothing the manifest does not list), then
    every member's digest, then the known members' columns and row counts. Members named in
    `lazy` come back as open Parquet files (`BundleArchive.files`), not decoded."""
    file = Path(path)
    try:
        with _open(file, max_bytes) as archive:
            entries = _entries(file, archive, max_bytes)
            manifest_blob = _manifest_bytes(file, archive, entries)
            manifest = _parse_manifest(file, manifest_blob)
            recorded: dict[str, dict[str, Any]] = manifest["members"]
            present = {name: info for name, info in entries.items() if name != MANIFEST}
            _check_member_names(file, manifest, set(recorded), set(present))
            sizes = {n: _recorded_size(file, n, recorded[n], i) for n, i in present.items()}
            blobs = {n: _read_entry(file, archive, i, sizes[n]) for n, i in present.items()}
    except ZIP_ERRORS as exc:
        raise FormatError(f"{file}: not a bundle archive ({exc})") from None
    for name in sorted(recorded):
        if bytes_sha256(blobs[name]) != recorded[name].get("sha256"):
            raise FormatError(f"{file}: {name} does not match its SHA-256 in the manifest")
    tables = {
        name: _table(file, name, blobs[name], schema, recorded[name].get("rows"))
        for name, schema in {**MEMBERS, **OPTIONAL_MEMBERS}.items()
        if name in blobs and name not in lazy
    }
    files = {
        name: _file(file, name, blobs[name], schema, recorded[name].get("rows"))
        for name, schema in MEMBERS.items()
        if name in lazy
    }
    return BundleArchive(manifest, tables, bytes_sha256(manifest_blob), files)
