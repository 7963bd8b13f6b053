"""Configuration and accuracy tables: the compiler's inputs, the profiler's and evaluator's
outputs (docs/catalog-format.md, docs/bundle-format.md).

A configuration table is Parquet with a `turbo` metadata key, like profiles. An accuracy
table is CSV or Parquet, written by people or by an evaluator. Both are read into frozen
records that validate themselves, so every later stage can trust them. This module is also
the one place that knows codec formats and which of them are lossless.
"""

from __future__ import annotations

import csv
import math
import re
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from formats.atomic import atomic_output
from formats.columns import check_types, read_csv, read_table
from formats.digest import file_sha256
from formats.errors import FormatError
from formats.header import header
from formats.metadata import read_metadata, with_metadata

SCHEMA_VERSION = "1.1.0"
"""1.1.0 added the header's `machine` field; readers of 1.x accept every 1.y."""
CONFIG_TABLE_KIND = "config-table"
ACCURACY_TABLE_KIND = "accuracy-table"
SIDES = ("vehicle", "cloud")
ACCURACY_SOURCES = ("measured", "published", "assumed")
INHERITED = "inherited"
"""Source recorded for a lossless configuration that takes its model's accuracy."""

CODEC_FORMATS = ("raw", "png", "jpeg", "float16", "zstd")
"""Codec formats the toolkit knows (a codec id is a format and an optional number: `jpeg90`):
images raw, PNG or JPEG; motion tracks raw (float32), float16 (lossy: ~1 cm at 100 m) or zstd
of the float32 bytes (lossless)."""
LOSSLESS_FORMATS = ("raw", "png", "zstd")
"""Formats that deliver the model's exact input; a row's `lossless` must agree with them."""

CONFIG_SCHEMA = pa.schema(
    [
        ("service", pa.string()),
        ("task", pa.string()),
        ("config", pa.string()),
        ("model", pa.string()),
        ("side", pa.string()),
        ("placement", pa.string()),
        ("codec", pa.string()),
        ("lossless", pa.bool_()),
        ("size_bits", pa.float64()),
        ("t_exec_ms", pa.float64()),
        ("t_vehicle_ms", pa.float64()),
        ("t_cloud_ms", pa.float64()),
        ("output_bits", pa.float64()),
        ("statistic", pa.string()),
        ("source", pa.string()),
    ]
)
_REQUIRED_CONFIG = (
    "task",
    "config",
    "model",
    "side",
    "size_bits",
    "t_exec_ms",
    "statistic",
    "source",
)
ACCURACY_COLUMNS = ("service", "config", "accuracy", "source")
ACCURACY_SCHEMA = pa.schema(
    [
        ("service", pa.string()),
        ("config", pa.string()),
        ("accuracy", pa.float64()),
        ("source", pa.string()),
        ("note", pa.string()),
    ]
)


def codec_is_lossless(codec_format: str | None) -> bool:
    """On-vehicle (no codec), raw, PNG and zstd deliver the model's exact input; anything else
    may not.

    Unknown formats count as lossy, so they need an accuracy of their own.
    """
    return codec_format is None or codec_format in LOSSLESS_FORMATS


def codec_format(codec: str | None) -> str | None:
    """The format of a codec id: `jpeg90` -> `jpeg`, `png` -> `png`, `float16` -> `float16`
    (a known format is its own id; None: no codec)."""
    if codec is None or codec in CODEC_FORMATS:
        return codec
    return re.sub(r"\d+$", "", codec)


def check_name(name: object, what: str) -> None:
    """A service, configuration or model name: printable text without whitespace or `/`,
    since bundles and notes write `service/config` and `verify` reads it back (a service
    holding a newline would make a bundle `build` writes and `verify` refuses)."""
    if not (
        isinstance(name, str)
        and name
        and name.isprintable()
        and not any(c.isspace() or c == "/" for c in name)
    ):
        raise FormatError(f"{what} {name!r} is not a name (printable, no spaces or '/')")


def _finite_nonnegative(value: float | None) -> bool:
    return value is not None and math.isfinite(value) and value >= 0.0


@dataclass(frozen=True)
class ConfigRow:
    """One configuration: P99 transport size (bits) and execution time at `statistic` (ms).

    `service` None applies the row to every service of the accuracy table that names its
    model or configuration. `t_vehicle_ms` / `t_cloud_ms` split `t_exec_ms` by side where the
    source gives a split (profiles do; the authors' table does not). `lossless` None is derived
    from the codec (on-vehicle without a codec, raw and PNG are lossless; JPEG, an unknown
    codec, or a cloud row without one are not); a given value must agree with a known codec.
    `source` (the provenance of the sizes and times) must not be empty.
    """

    task: str
    config: str
    model: str
    side: str
    size_bits: float
    t_exec_ms: float
    statistic: str
    service: str | None = None
    placement: str | None = None
    codec: str | None = None
    lossless: bool | None = None
    t_vehicle_ms: float | None = None
    t_cloud_ms: float | None = None
    output_bits: float | None = None
    source: str = ""

    def __post_init__(self) -> None:
        name = self.key_name
        for column in ("task", "config", "model", "statistic", "source"):
            if not getattr(self, column):
                raise FormatError(f"{name}: {column} is empty")
        for column in ("service", "config", "model"):
            if column != "service" or self.service is not None:
                try:
                    check_name(getattr(self, column), column)
                except FormatError as exc:
                    raise FormatError(f"{name!r}: {exc}") from None
        if self.side not in SIDES:
            raise FormatError(f"{name}: side {self.side!r} is not one of {', '.join(SIDES)}")
        self._resolve_lossless(name)
        for column in ("size_bits", "t_exec_ms"):
            if not _finite_nonnegative(getattr(self, column)):
                raise FormatError(f"{name}: {column} is {getattr(self, column)!r}")
        for column in ("t_vehicle_ms", "t_cloud_ms", "output_bits"):
            value = getattr(self, column)
            if value is not None and not _finite_nonnegative(value):
                raise FormatError(f"{name}: {column} is {value!r}")
        if (self.side == "vehicle") != (self.size_bits == 0.0):
            raise FormatError(
                f"{name}: an on-vehicle configuration sends 0 bits and a cloud one more than 0 "
                f"(side {self.side}, size_bits {self.size_bits})"
            )
        if self.t_vehicle_ms is not None and self.t_cloud_ms is not None:
            split = self.t_vehicle_ms + self.t_cloud_ms
            if not math.isclose(split, self.t_exec_ms, rel_tol=1e-9, abs_tol=1e-9):
                raise FormatError(
                    f"{name}: t_vehicle_ms + t_cloud_ms = {split} is not t_exec_ms {self.t_exec_ms}"
                )

    def _resolve_lossless(self, name: str) -> None:
        fmt = codec_format(self.codec)
        derived = self.side == "vehicle" if fmt is None else codec_is_lossless(fmt)
        if self.lossless is None:
            object.__setattr__(self, "lossless", derived)
        elif self.lossless != derived and (
            fmt in CODEC_FORMATS or (fmt is None and self.side == "vehicle")
        ):
            what = f"codec {self.codec}" if fmt is not None else "an on-vehicle row"
            raise FormatError(
                f"{name}: lossless {self.lossless} contradicts {what} (lossless {derived})"
            )

    @property
    def key_name(self) -> str:
        return f"{self.service}/{self.config}" if self.service else self.config


@dataclass(frozen=True)
class ConfigTable:
    """Configuration rows plus the provenance that travels with them (`turbo` metadata)."""

    rows: tuple[ConfigRow, ...]
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        counts = Counter((row.service, row.config) for row in self.rows)
        duplicates = sorted(f"{s}/{c}" if s else c for (s, c), n in counts.items() if n > 1)
        if duplicates:
            raise FormatError(f"duplicate configuration rows: {', '.join(duplicates)}")


def config_table_to_arrow(table: ConfigTable) -> pa.Table:
    return pa.Table.from_pylist([asdict(row) for row in table.rows], schema=CONFIG_SCHEMA)


def write_config_table(path: str | Path, table: ConfigTable) -> None:
    """Write atomically, with the table's provenance under the `turbo` metadata key."""
    meta = {**table.meta, **header(CONFIG_TABLE_KIND, SCHEMA_VERSION)}
    arrow = with_metadata(config_table_to_arrow(table), meta)
    with atomic_output(path) as tmp:
        pq.write_table(arrow, tmp)


def _require_file(path: Path) -> None:
    if not path.is_file():
        raise FormatError(f"{path}: no such file")


def _check_columns(path: Path, present: Iterable[str], required: Iterable[str]) -> None:
    missing = [c for c in required if c not in set(present)]
    if missing:
        raise FormatError(f"{path}: missing columns {', '.join(missing)}")


def read_config_table(path: str | Path) -> ConfigTable:
    """Read and validate a configuration table: kind, schema major, columns, values."""
    file = Path(path)
    _require_file(file)
    meta = read_metadata(file, CONFIG_TABLE_KIND, SCHEMA_VERSION)
    arrow = read_table(file)
    _check_columns(file, arrow.column_names, _REQUIRED_CONFIG)
    check_types(file, arrow, CONFIG_SCHEMA)
    known = {f.name for f in fields(ConfigRow)}
    try:
        rows = tuple(
            ConfigRow(**{k: v for k, v in row.items() if k in known and v is not None})
            for row in arrow.to_pylist()
        )
        return ConfigTable(rows, meta)
    except FormatError as exc:
        raise FormatError(f"{file}: {exc}") from None
    except TypeError as exc:  # a null in a required column
        raise FormatError(f"{file}: {exc}") from None


# --- the TURBO authors' table -------------------------------------------------------------

_AUTHORS_NAME = re.compile(r"^edd(?P<model>\w+?)-imgcomp(?P<image>\w+)-inpcomp(?P<input>\w+)$")
_AUTHORS_COLUMNS = ("Model", "Network Transport Size [Mb]", "Runtime [ms]")
AUTHORS_SOURCE = (
    "TURBO authors' experiment_model_info.csv (P99 size and total P99 runtime, Jetson Orin + "
    "H100; runtime not split by side)"
)


def _authors_codec(name: str) -> str:
    return "png" if name == "PNG" else f"jpeg{int(name)}"


def _authors_config(
    name: str, line: int, size_bits: float, raw_rows: dict[str, list[tuple[int, float]]]
) -> tuple[str, dict[str, Any], str]:
    """Map an authors' model name to our configuration id, its fields, and the row's place.

    Their two uncompressed cloud variants share a name: the first row is the original image,
    the second the preprocessed input (shared/reference/README.md). The original 1920x1280
    image (58.98 Mb) is larger than any preprocessed input, so a first row that is not the
    larger of the two is refused rather than mapped silently. `raw_rows` collects the
    uncompressed rows of each name seen so far (line, bits).
    """
    match = _AUTHORS_NAME.match(name)
    if match is None:
        raise FormatError(f"unknown configuration name {name!r}")
    model = f"ed{match['model']}"
    image, model_input = match["image"], match["input"]
    where = f"line {line}, {name!r}"
    if size_bits == 0.0:
        if (image, model_input) != ("None", "None"):
            raise FormatError(f"{name}: a compressed configuration cannot send 0 bits")
        return f"{model}-vehicle", {"model": model, "side": "vehicle"}, where
    if image != "None" and model_input != "None":
        raise FormatError(f"{name}: compresses both the image and the input")
    if image == model_input == "None":
        codec = "raw"
        pair = raw_rows.setdefault(name, [])
        if len(pair) == 2:
            raise FormatError(f"{name}: more than two uncompressed rows")
        if pair and not pair[0][1] > size_bits:
            first_line, first_bits = pair[0]
            raise FormatError(
                f"{name}: the first uncompressed row (line {first_line}, {first_bits / 1e6:g} Mb) "
                f"must be the original image, larger than the second (line {line}, "
                f"{size_bits / 1e6:g} Mb), the preprocessed input"
            )
        pair.append((line, size_bits))
        if len(pair) == 1:
            placement = "image"
            where = f"line {line}, first of two rows named {name!r}: the original image"
        else:
            placement = "input"
            where = f"line {line}, second of two rows named {name!r}: the preprocessed input"
    else:
        placement = "image" if image != "None" else "input"
        try:
            codec = _authors_codec(image if image != "None" else model_input)
        except ValueError:
            raise FormatError(f"unknown compression in {name!r}") from None
    return (
        f"{model}-{placement}-{codec}",
        {"model": model, "side": "cloud", "placement": placement, "codec": codec},
        where,
    )


def import_turbo_csv(path: str | Path) -> ConfigTable:
    """The authors' per-configuration table as a configuration table under our ids.

    Mb are megabits (1e6 bits); runtime is the total P99 t_exec, vehicle + cloud. Each row's
    `source` names its line in the CSV (and, for the two rows sharing a name, which of the
    pair it is).
    """
    file = Path(path)
    _require_file(file)
    size_col, time_col = _AUTHORS_COLUMNS[1:]
    arrow = read_csv(file, {"Model": pa.string(), size_col: pa.float64(), time_col: pa.float64()})
    _check_columns(file, arrow.column_names, _AUTHORS_COLUMNS)
    raw_rows: dict[str, list[tuple[int, float]]] = {}
    rows = []
    for line, record in enumerate(arrow.to_pylist(), start=2):
        name, size_mb, t_ms = record["Model"], record[size_col], record[time_col]
        bits = None if size_mb is None else float(size_mb) * 1e6  # 1e308 Mb: inf bits
        size_bits = float(round(bits)) if bits is not None and _finite_nonnegative(bits) else None
        if name is None or size_bits is None or not _finite_nonnegative(t_ms):
            raise FormatError(f"{file}:{line}: bad row {record}")
        try:
            config, extra, where = _authors_config(name, line, size_bits, raw_rows)
            if extra["side"] == "vehicle":  # every stage of an on-vehicle model is vehicle-side
                extra |= {"t_vehicle_ms": t_ms, "t_cloud_ms": 0.0}
            rows.append(
                ConfigRow(
                    task="detection",
                    config=config,
                    size_bits=size_bits,
                    t_exec_ms=t_ms,
                    statistic="p99",
                    source=f"{AUTHORS_SOURCE}: {where}",
                    **extra,
                )
            )
        except FormatError as exc:
            raise FormatError(f"{file}:{line}: {exc}") from None
    if lone := [name for name, pair in raw_rows.items() if len(pair) == 1]:
        line = raw_rows[lone[0]][0][0]
        raise FormatError(
            f"{file}:{line}: {lone[0]}: one uncompressed row that sends bits; the authors' "
            "table has two (the original image, then the preprocessed input), or one of 0 Mb "
            "(the model on the vehicle)"
        )
    try:
        table = ConfigTable(tuple(rows))
    except FormatError as exc:
        raise FormatError(f"{file}: {exc}") from None
    origin = {"path": str(file), "sha256": file_sha256(file), "format": "turbo-authors-csv"}
    return ConfigTable(table.rows, {"origin": origin, "source": AUTHORS_SOURCE})


# --- accuracy -----------------------------------------------------------------------------


@dataclass(frozen=True)
class AccuracyRow:
    """The accuracy of `config` on `service`; `config` may also be a model key, which then
    gives the accuracy every lossless configuration of that model inherits."""

    service: str
    config: str
    accuracy: float
    source: str
    note: str = ""

    def __post_init__(self) -> None:
        name = f"{self.service}/{self.config}"
        if not self.service or not self.config:
            raise FormatError(f"{name}: service and config must not be empty")
        try:
            check_name(self.service, "service")
            check_name(self.config, "config")
        except FormatError as exc:
            raise FormatError(f"{name!r}: {exc}") from None
        if not _finite_nonnegative(self.accuracy):
            raise FormatError(f"{name}: accuracy is {self.accuracy!r}")
        if self.source not in (*ACCURACY_SOURCES, INHERITED):
            raise FormatError(
                f"{name}: source {self.source!r} is not one of {', '.join(ACCURACY_SOURCES)}"
            )


ACCURACY_RANGE_KEY = "accuracy_range"
"""`turbo` metadata of an accuracy table: [low, high] of its metric, when not [0, 1]."""


def accuracy_range(path: str | Path, meta: Mapping[str, Any]) -> tuple[float, float]:
    """The range an accuracy table's values must lie in: a fraction unless it declares one."""
    declared = meta.get(ACCURACY_RANGE_KEY, [0.0, 1.0])
    if not (
        isinstance(declared, list)
        and len(declared) == 2
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in declared)
        and all(math.isfinite(v) for v in declared)
        and 0.0 <= declared[0] < declared[1]
    ):
        raise FormatError(f"{path}: {ACCURACY_RANGE_KEY} {declared!r} is not [low, high]")
    return float(declared[0]), float(declared[1])


def read_accuracy_table(path: str | Path) -> tuple[AccuracyRow, ...]:
    """Read a CSV or Parquet accuracy table: columns service, config, accuracy, source[, note].

    Rows must be unique per (service, config), name a source the reader accepts
    (measured, published, assumed: `inherited` is the compiler's to record, not an input) and
    hold an accuracy in [0, 1], or in the range a Parquet table's metadata declares.
    """
    file = Path(path)
    _require_file(file)
    meta: dict[str, Any] = {}
    if file.suffix.lower() == ".parquet":
        meta = read_metadata(file, ACCURACY_TABLE_KIND, SCHEMA_VERSION, required=False)
        arrow = read_table(file)
        check_types(file, arrow, ACCURACY_SCHEMA)
    else:
        types = {c: pa.string() for c in ("service", "config", "source", "note")}
        arrow = read_csv(file, {**types, "accuracy": pa.float64()})
    _check_columns(file, arrow.column_names, ACCURACY_COLUMNS)
    low, high = accuracy_range(file, meta)
    rows = []
    for line, record in enumerate(arrow.to_pylist(), start=2):
        try:
            if record["source"] == INHERITED:
                raise FormatError("source 'inherited' is set by the compiler, not given")
            if any(record[c] is None for c in ACCURACY_COLUMNS):
                raise FormatError(f"missing value (empty or NaN) in {record}")
            rows.append(
                AccuracyRow(
                    service=record["service"],
                    config=record["config"],
                    accuracy=float(record["accuracy"]),
                    source=record["source"],
                    note=record.get("note") or "",
                )
            )
            if not low <= rows[-1].accuracy <= high:
                raise FormatError(
                    f"accuracy {rows[-1].accuracy:g} is outside the metric's range [{low:g}, "
                    f"{high:g}] (a fraction unless the table's metadata declares "
                    f"'{ACCURACY_RANGE_KEY}')"
                )
        except FormatError as exc:
            raise FormatError(f"{file}: row {line}: {exc}") from None
    counts = Counter((r.service, r.config) for r in rows)
    duplicates = sorted(f"{s}/{c}" for (s, c), n in counts.items() if n > 1)
    if duplicates:
        raise FormatError(f"{file}: duplicate accuracy rows: {', '.join(duplicates)}")
    if not rows:
        raise FormatError(f"{file}: no accuracy rows")
    return tuple(rows)


def write_accuracy_csv(path: str | Path, rows: Sequence[AccuracyRow]) -> None:
    """Write an accuracy table as CSV, atomically (the format people edit)."""
    names = [f.name for f in fields(AccuracyRow)]
    with atomic_output(path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=names, lineterminator="\n")
        writer.writeheader()
        writer.writerows(asdict(row) for row in rows)
