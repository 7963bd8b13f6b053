"""Writing, reading and validating versioned profile files (docs/profile-format.md).

Pure pyarrow: the curve compiler reads profiles through this module without importing torch.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import tempfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

SCHEMA_VERSION = "1.1.0"
"""1.1.0 added the samples file's `source` column (1.0.0 files lack it; readers of 1.x accept
both: the stage table did not change)."""
METADATA_KEY = b"turbo"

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
    ]
)
TIME_COLUMNS = ("mean_ms", "min_ms", "p50_ms", "p90_ms", "p99_ms", "max_ms")
BITS_COLUMNS = ("bits_mean", "bits_p50", "bits_p99", "bits_max")


class ProfileFormatError(ValueError):
    """A file that is not a profile this toolkit reads; the message names the file."""


@contextlib.contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success fsync it and rename it into place.

    On any error the temporary file is removed and `path` is left as it was.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would make profiles private by accident
    try:
        yield Path(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    dir_fd = os.open(target.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes (`hashlib.file_digest`, as models.checkpoints uses it)."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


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


def _with_meta(table: pa.Table, meta: Mapping[str, Any]) -> pa.Table:
    return table.replace_schema_metadata({METADATA_KEY: json.dumps(meta, sort_keys=True)})


def write_profile(
    path: str | Path, stages: pa.Table, samples: pa.Table, meta: Mapping[str, Any]
) -> None:
    """Write the sidecar, then the profile that records the sidecar's digest."""
    sidecar = samples_path(path)
    with atomic_output(sidecar) as tmp:
        pq.write_table(
            _with_meta(samples.cast(SAMPLE_SCHEMA), {**_header("profile-samples"), **meta}), tmp
        )
    meta = {**meta, "samples": {"file": sidecar.name, "sha256": file_sha256(sidecar)}}
    with atomic_output(path) as tmp:
        pq.write_table(_with_meta(stages.cast(STAGE_SCHEMA), {**meta, **_header("profile")}), tmp)


def _header(kind: str) -> dict[str, str]:
    return {"schema_version": SCHEMA_VERSION, "kind": kind}


def read_metadata(path: str | Path, kind: str) -> dict[str, Any]:
    """The `turbo` metadata of a Parquet file, checked for kind and schema major version."""
    try:
        raw = pq.read_schema(path).metadata or {}
    except (OSError, pa.ArrowException) as exc:
        raise ProfileFormatError(f"{path}: not a readable Parquet file ({exc})") from None
    if METADATA_KEY not in raw:
        raise ProfileFormatError(f"{path}: no 'turbo' metadata: not a TURBO {kind}")
    meta: dict[str, Any] = json.loads(raw[METADATA_KEY])
    if meta.get("kind") != kind:
        raise ProfileFormatError(f"{path}: kind is {meta.get('kind')!r}, expected {kind!r}")
    check_schema_version(str(path), meta.get("schema_version"), SCHEMA_VERSION)
    return meta


def check_schema_version(where: str, found: Any, supported: str) -> None:
    """Accept any minor/patch of the supported major version, refuse the rest."""
    major = str(found).split(".")[0]
    if not isinstance(found, str) or major != supported.split(".")[0]:
        raise ProfileFormatError(
            f"{where}: schema version {found!r} has an unknown major (this toolkit reads "
            f"{supported.split('.')[0]}.x)"
        )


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
            raise ProfileFormatError(f"{self.path}: samples file {sidecar} is missing")
        if file_sha256(sidecar) != self.meta["samples"]["sha256"]:
            raise ProfileFormatError(f"{sidecar}: digest does not match its profile")
        read_metadata(sidecar, "profile-samples")
        return pq.read_table(sidecar)


def read_profile(path: str | Path) -> Profile:
    """Read and validate a profile: kind, schema major, columns, finite non-negative values."""
    if not Path(path).is_file():
        raise ProfileFormatError(f"{path}: no such profile file")
    meta = read_metadata(path, "profile")
    table = pq.read_table(path)
    missing = [c for c in STAGE_SCHEMA.names if c not in table.column_names]
    if missing:
        raise ProfileFormatError(f"{path}: missing columns {', '.join(missing)}")
    rows = {r["stage_id"]: r for r in table.to_pylist()}
    if len(rows) != table.num_rows:
        raise ProfileFormatError(f"{path}: duplicate stage_id rows")
    for sid, row in rows.items():
        columns = BITS_COLUMNS if row["op"] == "payload" else TIME_COLUMNS
        for col in columns:
            value = row[col]
            if value is None or not math.isfinite(value) or value < 0:
                raise ProfileFormatError(f"{path}: stage {sid}: {col} is {value!r}")
    return Profile(path=str(path), meta=meta, stages=rows)
