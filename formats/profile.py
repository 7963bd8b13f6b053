"""Profiles: the stage table, its samples sidecar and the resume checkpoint's path
(docs/profile-format.md). Pure pyarrow: the curve compiler reads profiles without torch."""

from __future__ import annotations

import glob
import math
import re
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from formats.atomic import atomic_output, remove_stale_temporaries
from formats.columns import check_types, read_table
from formats.digest import bytes_sha256, file_sha256
from formats.documents import load_json
from formats.errors import FormatError
from formats.header import header
from formats.metadata import read_metadata, with_metadata

SCHEMA_VERSION = "1.4.0"
"""1.1.0 added the samples file's `source` column; 1.2.0 the header's `machine` field; 1.3.0
`result` rows (bits that travel back per frame, like payload rows), each configuration's
`result` and each source's `kind` (frames or scenes), the stage table's `interfered` column,
the samples' `cpu_ns` and metadata `interference` and `device.state`; 1.4.0 interleaved
rounds (the samples' `round`), the stage table's `n_effective`, `lag1_autocorr`,
`distinct_frames`, `content_dependent`, `others_cpu_share`, `slowdown`, `peak_memory_bytes`,
`energy_j` and `bits_p99_upper`, metadata `resources` and `harness.adaptive`. Readers of 1.x
accept every 1.y (a column added since reads as null)."""
SIZE_OPS = ("payload", "result")
"""Rows of these ops hold sizes (bits columns), not times."""
PROFILE_KIND = "profile"
SIDES = ("vehicle", "cloud")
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
        ("n_effective", pa.int64()),
        ("lag1_autocorr", pa.float64()),
        ("distinct_frames", pa.int64()),
        ("content_dependent", pa.bool_()),
        ("others_cpu_share", pa.float64()),
        ("slowdown", pa.float64()),
        ("peak_memory_bytes", pa.int64()),
        ("energy_j", pa.float64()),
        ("bits_p99_upper", pa.float64()),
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
        ("round", pa.int64()),
    ]
)
ADDED_COLUMNS = frozenset(
    {
        "interfered",
        "cpu_ns",
        "round",
        "n_effective",
        "lag1_autocorr",
        "distinct_frames",
        "content_dependent",
        "others_cpu_share",
        "slowdown",
        "peak_memory_bytes",
        "energy_j",
        "bits_p99_upper",
    }
)
"""Columns added in a 1.y: a file from before them reads them as null."""
TIME_COLUMNS = ("mean_ms", "min_ms", "p50_ms", "p90_ms", "p99_ms", "max_ms")
OPTIONAL_TIME_COLUMNS = ("std_ms", "p99_upper_ms")
"""Null where they do not exist (one sample's spread, a bound from too few samples)."""
BITS_COLUMNS = ("bits_mean", "bits_p50", "bits_p99", "bits_max")
COUNT_COLUMNS = ("requested", "n", "warmup")

STATISTICS: Mapping[str, tuple[str, str]] = {
    "p99_upper": ("p99_upper_ms", "bits_p99_upper"),
    "p99": ("p99_ms", "bits_p99"),
    "p50": ("p50_ms", "bits_p50"),
}
"""A statistic's name -> (its column of timed rows, of size rows)."""
DEFAULT_STATISTIC = "p99_upper"
"""What `turbo-curves build` uses from profiles and the profile summary shows: the
distribution-free upper confidence bound of each stage's P99 and of each size's P99, at 99%
confidence (docs/bundle-format.md); `p99` names the point estimates, which lie below the true
P99 about half the time."""
P99_STATISTICS = ("p99", "p99_upper")
"""Statistics that claim a P99, and so need the sample rules met."""
STANDS_IN = {"p99_upper_ms": "max_ms", "bits_p99_upper": "bits_max"}
"""Where a bound is null (too few effective samples or frames), the largest sample stands in,
and the row is weak."""
CONTENT_DEPENDENT_OPS = ("encode", "decode", "rasterize", "serialize", "deserialize", "mtr_inputs")
"""Ops whose time depends on the frame or scene, for profiles before `content_dependent`."""
DEFAULT_MIN_SAMPLES = 459
"""MLPerf's samples for a P99 claim at 99% confidence, for profiles that do not record
`harness.min_samples_p99`."""


def _sibling(profile_path: str | Path, kind: str) -> Path:
    """`x.parquet` -> `x.{kind}.parquet`, beside it."""
    p = Path(profile_path)
    return p.with_name(f"{p.name.removesuffix('.parquet')}.{kind}.parquet")


def _sidecar_names(profile_path: Path) -> str:
    """A regular expression of the sidecar names of `x.parquet`."""
    stem = re.escape(profile_path.name.removesuffix(".parquet"))
    return rf"{stem}\.samples(?:\.[0-9a-f]{{16}})?\.parquet"


def sidecar_files(profile_path: str | Path) -> list[Path]:
    """Every samples sidecar beside `x.parquet` (`x.samples.GENERATION.parquet`, or the
    `x.samples.parquet` of profiles before generations), current or left over by a run
    killed between writing a new one and its profile."""
    p = Path(profile_path)
    stem = p.name.removesuffix(".parquet")
    name = re.compile(_sidecar_names(p))
    return sorted(
        f for f in p.parent.glob(f"{glob.escape(stem)}.samples*.parquet") if name.fullmatch(f.name)
    )


def samples_path(profile_path: str | Path) -> Path:
    """The samples sidecar the profile at `profile_path` records; FormatError if unreadable."""
    return Path(profile_path).with_name(_samples_record(profile_path, _read_meta(profile_path))[0])


def checkpoint_path(profile_path: str | Path) -> Path:
    """The resume checkpoint of `x.parquet` is `x.checkpoint.parquet`."""
    return _sibling(profile_path, "checkpoint")


def profile_outputs(profile_path: str | Path) -> tuple[Path, ...]:
    """The files a run writing `profile_path` may create (the sidecar's generation aside):
    what must not be an input."""
    return (Path(profile_path), _sibling(profile_path, "samples"), checkpoint_path(profile_path))


def write_profile(
    path: str | Path, stages: pa.Table, samples: pa.Table, meta: Mapping[str, Any]
) -> None:
    """Write the pair so that a reader sees the old pair or the new one, never a mix: the
    sidecar under a new name (its digest's start), then the profile that records its name
    and digest, then the old sidecars are removed."""
    samples_meta = {**header(SAMPLES_KIND, SCHEMA_VERSION), **meta}
    buffer = pa.BufferOutputStream()
    pq.write_table(with_metadata(samples.cast(SAMPLE_SCHEMA), samples_meta), buffer)
    data = buffer.getvalue().to_pybytes()
    digest = bytes_sha256(data)
    sidecar = _sibling(path, f"samples.{digest[:16]}")
    existed = sidecar.exists()  # the same samples as the current profile's
    with atomic_output(sidecar) as tmp:
        tmp.write_bytes(data)
    meta = {**meta, "samples": {"file": sidecar.name, "sha256": digest}}
    try:
        with atomic_output(path) as tmp:
            profile_meta = {**meta, **header(PROFILE_KIND, SCHEMA_VERSION)}
            pq.write_table(with_metadata(stages.cast(STAGE_SCHEMA), profile_meta), tmp)
    except BaseException:  # a full disk: no new sidecar is left without its profile
        if not existed:
            sidecar.unlink(missing_ok=True)
        raise
    for old in sidecar_files(path):
        if old != sidecar:
            old.unlink(missing_ok=True)
    remove_stale_temporaries(sidecar, _sidecar_names(Path(path)))


@dataclass(frozen=True)
class Profile:
    """A read profile: the stage rows keyed by id, and the metadata."""

    path: str
    meta: dict[str, Any]
    stages: dict[str, dict[str, Any]]

    @property
    def configurations(self) -> list[dict[str, Any]]:
        return list(self.meta.get("configurations", []))

    @property
    def min_samples(self) -> int:
        """Samples (and frames) a P99 claim needs, as the profiler recorded it."""
        return min_samples_of(self.meta)

    @property
    def stand_ins(self) -> set[str]:
        """Frame sources that are built-in stand-ins, not driving frames."""
        return stand_in_sources(self.meta)

    def samples(self) -> pa.Table:
        """The raw samples, after checking the sidecar's digest."""
        name, digest = _samples_record(self.path, self.meta)
        sidecar = Path(self.path).with_name(name)
        if not sidecar.is_file():
            raise FormatError(f"{self.path}: samples file {sidecar} is missing")
        if file_sha256(sidecar) != digest:
            raise FormatError(f"{sidecar}: digest does not match its profile")
        read_metadata(sidecar, SAMPLES_KIND, SCHEMA_VERSION)
        table = read_table(sidecar)
        check_types(sidecar, table, SAMPLE_SCHEMA)
        return table


def side_totals(
    rows: Mapping[str, Mapping[str, Any]], configuration: Mapping[str, Any], column: str
) -> dict[str, float | None]:
    """A configuration's `column` summed over its stages on each side (how t_exec adds up):
    null where a stage has no row or a null value (a side the profile's role did not measure)."""
    totals: dict[str, float | None] = dict.fromkeys(SIDES, 0.0)
    for ref in configuration["stages"]:
        row, current = rows.get(ref["stage_id"]), totals[ref["side"]]
        value = None if row is None else row.get(column)
        totals[ref["side"]] = None if value is None or current is None else current + value
    return totals


def min_samples_of(meta: Mapping[str, Any]) -> int:
    harness = meta.get("harness")
    value = harness.get("min_samples_p99") if isinstance(harness, dict) else None
    return value if isinstance(value, int) and value > 0 else DEFAULT_MIN_SAMPLES


def stand_in_sources(meta: Mapping[str, Any]) -> set[str]:
    frames = meta.get("frames")
    sources = frames.get("sources", []) if isinstance(frames, dict) else []
    return {
        s["name"]
        for s in sources
        if isinstance(s, dict) and (s.get("stand_in") or s.get("origin") == "builtin")
    }


def statistic_column(row: Mapping[str, Any], statistic: str) -> str:
    """The column that holds `statistic` for this row (times or bits)."""
    times, bits = STATISTICS[statistic]
    return bits if row.get("op") in SIZE_OPS else times


def row_value(row: Mapping[str, Any], statistic: str) -> tuple[float | None, str | None]:
    """The row's value at `statistic`, and why another value stands in for it (None when it
    is the statistic's own): a null upper bound takes the row's largest sample (STANDS_IN)."""
    column = statistic_column(row, statistic)
    value = row.get(column)
    if value is not None or column not in STANDS_IN:
        return value, None
    fallback = STANDS_IN[column]
    return row.get(fallback), f"{column} is null (too few effective samples): {fallback} used"


def _is_content_dependent(row: Mapping[str, Any]) -> bool:
    recorded = row.get("content_dependent")
    return bool(recorded) if recorded is not None else row.get("op") in CONTENT_DEPENDENT_OPS


def weakness(
    row: Mapping[str, Any],
    statistic: str,
    *,
    min_samples: int,
    stand_ins: Collection[str] = (),
) -> list[str]:
    """Why a row cannot support `statistic` (empty when it can): for P99 statistics too few
    effective samples or frames, times of a content-dependent stage over too few distinct
    frames, sizes (and content-dependent times) from stand-in frames (`stand_ins`: the
    profile's stand-in sources); for any statistic, `noisy` or `interfered` times."""
    why: list[str] = []
    sizes = row.get("op") in SIZE_OPS
    stand_in = row.get("source") in stand_ins
    if statistic in P99_STATISTICS:
        n, n_eff = row.get("n"), row.get("n_effective")
        if not row.get("enough_for_p99"):  # null: not recorded
            what = "frames" if sizes else "samples"
            dependent = (
                f" (n_effective {n_eff}: the largest ones cluster)"
                if n_eff is not None and n is not None and n_eff < n
                else ""
            )
            why.append(
                f"n={n} {what}{dependent}, too few for a P99 at 99% confidence ({min_samples})"
            )
        frames = row.get("distinct_frames")
        if not sizes and _is_content_dependent(row) and (frames is None or frames < min_samples):
            what = "not recorded" if frames is None else str(frames)
            why.append(
                f"content-dependent times over {what} distinct frames, fewer than the "
                f"{min_samples} a P99 over frames needs"
            )
        if sizes and stand_in:
            why.append("sizes of built-in stand-in frames, not driving frames")
        elif stand_in and _is_content_dependent(row):
            why.append("content-dependent times over built-in stand-in frames, not driving frames")
    if not sizes and row.get("noisy"):
        why.append("noisy (IQR above the profile's noise threshold of the median)")
    if not sizes and row.get("interfered"):
        why.append("interfered (profile metadata interference.stages)")
    stood_in = row_value(row, statistic)[1]
    if stood_in is not None:
        why.append(stood_in)
    return why


@dataclass(frozen=True)
class SideTotal:
    """One side of a configuration from one profile: the sum of its stages at a statistic."""

    total_ms: float
    #: Stage ids summed.
    used: tuple[str, ...]
    #: What the profile lacks: "STAGE (SIDE COLUMN)".
    absent: tuple[str, ...]
    #: (stage id, why) of each stage that cannot support the statistic.
    weak: tuple[tuple[str, str], ...]


def side_total(
    rows: Mapping[str, Mapping[str, Any]],
    entry: Mapping[str, Any],
    side: str,
    statistic: str,
    *,
    min_samples: int,
    stand_ins: Collection[str] = (),
) -> SideTotal:
    """t of `side` of a configuration `entry` (a `configurations` record) from a profile's
    `rows`: the sum over its stages on that side of `row_value` at `statistic`, the one rule
    that `turbo-curves build` and the profile summary both apply."""
    total, used, absent, weak = 0.0, [], [], []
    for stage in entry["stages"]:
        if stage["side"] != side:
            continue
        sid = stage["stage_id"]
        row = rows.get(sid)
        value = row_value(row, statistic)[0] if row is not None else None
        if row is None or value is None:
            absent.append(f"{sid} ({side} {STATISTICS[statistic][0]})")
            continue
        total += value
        used.append(sid)
        weak += [
            (sid, w) for w in weakness(row, statistic, min_samples=min_samples, stand_ins=stand_ins)
        ]
    return SideTotal(total, tuple(used), tuple(absent), tuple(weak))


def _read_meta(path: str | Path) -> dict[str, Any]:
    if not Path(path).is_file():
        raise FormatError(f"{path}: no such profile file")
    return read_metadata(path, PROFILE_KIND, SCHEMA_VERSION)


def _samples_record(path: str | Path, meta: Mapping[str, Any]) -> tuple[str, str]:
    """The sidecar's file name (beside the profile, no folder) and digest."""
    record = meta.get("samples")
    name = record.get("file") if isinstance(record, dict) else None
    digest = record.get("sha256") if isinstance(record, dict) else None
    if not (isinstance(name, str) and name and Path(name).name == name):
        raise FormatError(f"{path}: 'samples' does not name a sidecar file beside it")
    if not isinstance(digest, str):
        raise FormatError(f"{path}: 'samples' has no sha256")
    return name, digest


_CONFIGURATION_TEXT = ("service", "config", "model", "side")
_CONFIGURATION_OPTIONAL = ("task", "placement", "codec", "payload")  # task: curves says


def _check_configurations(path: str | Path, meta: Mapping[str, Any]) -> None:
    """`configurations` must be a list of records as the profiler writes them."""
    entries = meta.get("configurations", [])
    if not isinstance(entries, list):
        raise FormatError(f"{path}: 'configurations' is a {type(entries).__name__}, not a list")
    for i, entry in enumerate(entries):
        where = f"{path}: configuration {i}"
        if not isinstance(entry, dict):
            raise FormatError(f"{where} is a {type(entry).__name__}, not an object")
        for key in _CONFIGURATION_TEXT:
            if not isinstance(entry.get(key), str):
                raise FormatError(f"{where}: {key} is {entry.get(key)!r}, not a string")
        for key in _CONFIGURATION_OPTIONAL:
            if not isinstance(entry.get(key), (str, type(None))):
                raise FormatError(f"{where}: {key} is {entry.get(key)!r}, not a string")
        stages = entry.get("stages")
        if not isinstance(stages, list) or not all(
            isinstance(s, dict) and isinstance(s.get("stage_id"), str) and s.get("side") in SIDES
            for s in stages
        ):
            raise FormatError(f"{where}: stages is not a list of {{stage_id, side}} records")


def read_profile(path: str | Path) -> Profile:
    """Read and validate a profile: kind, schema major, metadata shapes, column types,
    finite non-negative values."""
    meta = _read_meta(path)
    _samples_record(path, meta)
    _check_configurations(path, meta)
    if not isinstance(meta.get("role", ""), str):
        raise FormatError(f"{path}: role is {meta['role']!r}, not a string")
    table = read_table(path)
    missing = [
        c for c in STAGE_SCHEMA.names if c not in table.column_names and c not in ADDED_COLUMNS
    ]
    if missing:
        raise FormatError(f"{path}: missing columns {', '.join(missing)}")
    check_types(path, table, STAGE_SCHEMA)
    added = {c: None for c in ADDED_COLUMNS & set(STAGE_SCHEMA.names)}
    rows = {r["stage_id"]: {**added, **r} for r in table.to_pylist()}
    if len(rows) != table.num_rows:
        raise FormatError(f"{path}: duplicate stage_id rows")
    for sid, row in rows.items():
        if sid is None or row["op"] is None:
            raise FormatError(f"{path}: a stage row without stage_id or op")
        sizes = row["op"] in SIZE_OPS
        for col in BITS_COLUMNS if sizes else (*TIME_COLUMNS, *OPTIONAL_TIME_COLUMNS):
            value = row[col]
            if value is None and col in OPTIONAL_TIME_COLUMNS:
                continue
            if value is None or not math.isfinite(value) or value < 0:
                raise FormatError(f"{path}: stage {sid}: {col} is {value!r}")
        for col in COUNT_COLUMNS:  # a negative count would pass as "too few samples"
            if row[col] is not None and row[col] < 0:
                raise FormatError(f"{path}: stage {sid}: {col} is {row[col]!r}, not a count")
        params = load_json(row["params"] or "{}", f"{path}: stage {sid}: params")
        if not isinstance(params, dict):
            raise FormatError(f"{path}: stage {sid}: params is not a JSON object")
    return Profile(path=str(path), meta=meta, stages=rows)
