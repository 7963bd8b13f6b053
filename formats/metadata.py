"""The one reader and writer of the `turbo` key of Parquet schema metadata.

Every TURBO Parquet file carries a JSON object under that key: the artifact header
(formats.header) and the format's own fields. Readers check kind and schema major here.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from formats.documents import load_json
from formats.errors import FormatError

METADATA_KEY = b"turbo"


def with_metadata(table: pa.Table, meta: Mapping[str, Any]) -> pa.Table:
    """`table` with `meta` as its `turbo` metadata (JSON, sorted keys), ready to write."""
    return table.replace_schema_metadata({METADATA_KEY: json.dumps(meta, sort_keys=True)})


def read_metadata(
    path: str | Path,
    kind: str | None = None,
    schema_version: str | None = None,
    required: bool = True,
) -> dict[str, Any]:
    """The `turbo` metadata of a Parquet file.

    With `kind`, the file must say that kind; with `schema_version`, its major must be that
    one's (any minor is read). A file without the key gives {} unless `required`.
    """
    try:
        raw = pq.read_schema(path).metadata or {}
    except (OSError, pa.ArrowException, UnicodeDecodeError) as exc:  # names not UTF-8 too
        raise FormatError(f"{path}: not a readable Parquet file ({exc})") from None
    if METADATA_KEY not in raw:
        if required:
            raise FormatError(f"{path}: no 'turbo' metadata: not a TURBO {kind or 'file'}")
        return {}
    meta = load_json(raw[METADATA_KEY], f"{path}: 'turbo' metadata")
    if not isinstance(meta, dict):
        raise FormatError(
            f"{path}: 'turbo' metadata is a JSON {type(meta).__name__}, not an object"
        )
    if kind is not None and meta.get("kind") != kind:
        raise FormatError(f"{path}: kind is {meta.get('kind')!r}, expected {kind!r}")
    if schema_version is not None:
        check_schema_version(str(path), meta.get("schema_version"), schema_version)
    return meta


def check_schema_version(where: str, found: Any, supported: str) -> None:
    """Accept any minor/patch of the supported major version, refuse the rest."""
    major = supported.split(".")[0]
    if not isinstance(found, str) or found.split(".")[0] != major:
        raise FormatError(
            f"{where}: schema version {found!r} has an unknown major (this toolkit reads {major}.x)"
        )


def minor_version(version: object) -> int | None:
    """The minor version of a semver string, None when it has none."""
    parts = str(version).split(".")
    return int(parts[1]) if len(parts) > 1 and parts[1].isdigit() else None
