"""The TURBO authors' runtime fed from a bundle (`turbo-curves export --format turbo-runtime`).

Their runtime (repository hwei0/turbo) reads two things, through `read_parquet_data` and
`generate_filenames` in src/python/utility_curve_stream/utility_curve_utils.py: a table of
each configuration's P99 transport size and runtime (`experiment_model_info.csv`), and per
EfficientDet model a folder of accuracy Parquet files, one per compression of the image or
the model input, with per-camera and per-window mean average precision. docs/turbo-runtime-
export.md is the mapping from a bundle; what their layout cannot express (motion, services
that are not one of their five cameras, per-camera sizes, download charging, weights, ...) is
left out and said in `RuntimeExport.notes`, never guessed.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from curves.bundle import Bundle
from curves.errors import CurvesInputError
from formats.atomic import atomic_directory, atomic_output
from formats.digest import file_sha256
from formats.errors import FormatError
from formats.header import header
from formats.metadata import with_metadata
from formats.outputs import output_lock, refuse_replacing_inputs
from formats.windows import read_window_table

MODEL_INFO = "experiment_model_info.csv"
MODEL_INFO_COLUMNS = ("Model", "Network Transport Size [Mb]", "Runtime [ms]")
MANIFEST = "turbo-runtime-export.json"
"""What the export records about itself (ours; their runtime never reads it): the bundle,
the settings, every file's digest and the notes. Its presence marks a folder `export` may
replace."""
KIND = "turbo-runtime-export"
ACCURACY_KIND = "turbo-runtime-accuracy"
SCHEMA_VERSION = "1.0.0"
MODEL_DIRS = {
    "ed1": "efficientdet-d1",
    "ed2": "efficientdet-d2",
    "ed4": "efficientdet-d4",
    "ed6": "efficientdet-d6",
    "ed7x": "efficientdet-d7x",
}
"""Our model keys -> their model folders (their EDD_MODELS, in its order); their short name
is `edd` + the variant (`ed4` -> `edd4`)."""
VEHICLE_MODEL = "ed1"
"""Their only on-vehicle model: its one file has no compression."""
LEVELS = {
    "raw": "None",
    "png": "PNG",
    "jpeg50": "50",
    "jpeg75": "75",
    "jpeg90": "90",
    "jpeg95": "95",
}
"""Our codec ids -> their compression levels, in their table's order."""
PLACEMENTS = {"image": "image", "input": "inputs"}
"""Our placements -> the word in their file names (`compress-image-50`, `compress-inputs-90`),
image first as in their table."""
CAMERA_IDS = {"front": 1, "front_left": 2, "front_right": 3, "side_left": 4, "side_right": 5}
"""Our camera services (models/default_catalog.toml) -> their CameraName values."""
RUNTIME_WINDOW_SIZE = 1
"""The window size their BandwidthAllocator reads (`read_parquet_data(..., window_size=1)`)."""
READER_WINDOW_SIZES = (1, 10, 20, 30, 40, 50)
"""The window sizes `read_parquet_data` accepts."""
ACCURACY_SCHEMA = pa.schema(
    [
        ("context", pa.string()),
        ("camera_id", pa.int32()),
        ("window_start_idx", pa.int32()),
        ("window_end_idx", pa.int32()),
        ("window_start_us", pa.int64()),
        ("window_end_us", pa.int64()),
        ("mean_average_precision", pa.float64()),
    ]
)
"""The columns `read_parquet_data` selects, in its order."""


@dataclass(frozen=True)
class RuntimeConfig:
    """One of our configurations as their runtime names it."""

    config: str
    key: str
    """Our model key (a key of MODEL_DIRS)."""
    placement: str | None
    """`image` or `input`; None for their on-vehicle model."""
    level: str
    """Their compression level: `None` (raw), `PNG`, `50`, ..."""

    @property
    def model(self) -> str:
        """Their model name, e.g. `edd4-imgcomp50-inpcompNone` (`generate_model_name`)."""
        image, inputs = (self.level, "None") if self.placement == "image" else ("None", self.level)
        return f"edd{self.key.removeprefix('ed')}-imgcomp{image}-inpcomp{inputs}"

    def file(self, window_size: int) -> str:
        """The accuracy file, relative to the export folder (their `generate_filenames`):
        raw image and raw input share one file, as their reader keys both by one name."""
        folder = MODEL_DIRS[self.key]
        if self.placement is None or self.level == "None":
            name = f"{folder}-window_size={window_size}.parquet"
        else:
            kind = PLACEMENTS[self.placement]
            name = f"{folder}-compress-{kind}-{self.level}-window_size={window_size}.parquet"
        return f"{folder}/{name}"

    @property
    def order(self) -> tuple[int, int, int]:
        """Their table's order: model, then image before input, then the level."""
        return (
            list(MODEL_DIRS).index(self.key),
            list(PLACEMENTS).index(self.placement) if self.placement else -1,
            list(LEVELS.values()).index(self.level),
        )


def runtime_config(row: Mapping[str, Any]) -> RuntimeConfig | str:
    """A configuration row (`configurations.parquet`) as their runtime names it, or why it
    cannot be named."""
    model, side, config = row["model"], row["side"], row["config"]
    if model not in MODEL_DIRS:
        return f"{config} (model {model} is none of their EfficientDets)"
    if side == "vehicle":
        if model != VEHICLE_MODEL:
            return f"{config} (their only on-vehicle model is {VEHICLE_MODEL})"
        return RuntimeConfig(config, model, None, "None")
    if model == VEHICLE_MODEL:
        return f"{config} (their {VEHICLE_MODEL} runs on the vehicle only)"
    placement, codec = row["placement"], row["codec"]
    if placement not in PLACEMENTS or codec not in LEVELS:
        return f"{config} (they send the image or the input raw, PNG or JPEG 50/75/90/95)"
    return RuntimeConfig(config, model, placement, LEVELS[codec])


def reader_files(window_size: int) -> tuple[str, ...]:
    """Every file their `read_parquet_data` opens for `window_size` (it raises on a missing
    one): their on-vehicle model's one file, and per cloud model the raw file and each
    compression of image and input."""
    files = [RuntimeConfig("", VEHICLE_MODEL, None, "None").file(window_size)]
    files += [
        RuntimeConfig("", model, placement, level).file(window_size)
        for model in MODEL_DIRS
        if model != VEHICLE_MODEL
        for placement in PLACEMENTS
        for level in LEVELS.values()
    ]
    return tuple(dict.fromkeys(files))


@dataclass(frozen=True)
class Windows:
    """Per-window accuracies (formats.windows) and the size of their windows (moments)."""

    table: pa.Table
    size: int
    origin: str


@dataclass(frozen=True)
class AccuracyFile:
    """One accuracy file: its rows, the configurations it holds and its window size."""

    table: pa.Table
    configs: tuple[str, ...]
    window_size: int


@dataclass(frozen=True)
class RuntimeExport:
    """What `write_export` writes: the model table rows (their order), each accuracy file's
    table, and the notes on what their layout could not express."""

    bundle_id: str
    model_info: tuple[tuple[str, float, float], ...]
    files: Mapping[str, AccuracyFile]
    window_sizes: tuple[int, ...]
    cameras: tuple[str, ...]
    notes: tuple[str, ...]
    settings: Mapping[str, Any]


def bundle_windows(bundle: Bundle) -> Windows | None:
    """The bundle's own per-window accuracies, when it has them and records their size."""
    size = (bundle.manifest.get("windows") or {}).get("size")
    if bundle.window_table is None or not bundle.window_count:
        return None
    if not isinstance(size, int) or isinstance(size, bool) or size < 1:
        raise CurvesInputError(
            f"{bundle.path}: its windows record no window size ({size!r}): pass "
            "--window-accuracy with the `turbo-eval windows` table"
        )
    return Windows(bundle.window_table, size, "the bundle's windows.parquet")


def file_windows(path: str | Path) -> Windows:
    """The per-window accuracies of a `turbo-eval windows` table (formats.windows), with the
    window size its metadata records."""
    table, meta = read_window_table(path)
    size = meta.get("window_size")
    if not isinstance(size, int) or isinstance(size, bool) or size < 1:
        raise FormatError(f"{path}: its metadata records no window size ({size!r})")
    return Windows(table, size, str(path))


def _listed(items: Sequence[str], limit: int = 4) -> str:
    shown = ", ".join(items[:limit])
    return shown + (f", ... ({len(items)} in all)" if len(items) > limit else "")


def plan_export(bundle: Bundle, windows: Windows | None = None) -> RuntimeExport:
    """The files their runtime reads, from the bundle's configurations (sizes, runtimes and
    accuracies) and `windows` when given; CurvesInputError when nothing can be expressed."""
    rows = bundle.configurations.to_pylist()
    notes: list[str] = []
    left_services = sorted({r["service"] for r in rows if r["task"] != "detection"})
    if left_services:
        notes.append(
            f"left out {', '.join(left_services)}: their runtime hard-codes its motion curve "
            "(read_motion_prediction) and reads detection accuracies only"
        )
    unnamed = sorted(
        {r["service"] for r in rows if r["task"] == "detection" and r["service"] not in CAMERA_IDS}
    )
    if unnamed:
        notes.append(
            f"left out services {', '.join(unnamed)}: their camera ids are the five Waymo "
            f"cameras ({', '.join(CAMERA_IDS)})"
        )
    kept: list[tuple[dict[str, Any], RuntimeConfig]] = []
    cannot: dict[str, str] = {}
    for row in rows:
        if row["task"] != "detection" or row["service"] not in CAMERA_IDS:
            continue
        named = runtime_config(row)
        if isinstance(named, str):
            cannot[row["config"]] = named
        else:
            kept.append((row, named))
    if cannot:
        notes.append(
            "left out configurations their layout has no place for: "
            + _listed(list(cannot.values()))
        )
    if not kept:
        raise CurvesInputError(
            f"{bundle.path}: nothing their runtime can read (no configuration of their "
            "EfficientDets on their cameras)"
        )
    cameras = tuple(dict.fromkeys(row["service"] for row, _ in kept))
    model_info = _model_info(kept, notes)
    sizes = [RUNTIME_WINDOW_SIZE]
    if windows is not None:
        notes += _window_notes(windows)
        known = {(row["service"], row["config"]) for row in rows}
        table = windows.table
        pairs = zip(table["service"].to_pylist(), table["config"].to_pylist(), strict=True)
        unknown = sorted({f"{s}/{c}" for s, c in pairs if (s, c) not in known})
        if unknown:
            notes.append(
                f"left out window accuracies of {len(unknown)} configurations the bundle does "
                f"not have ({_listed(unknown, 3)})"
            )
        if windows.size != RUNTIME_WINDOW_SIZE:
            sizes.append(windows.size)
    files = _accuracy_files(kept, cameras, windows, sizes, notes)
    for size in sizes:
        missing = [f for f in reader_files(size) if f not in files]
        if missing:
            notes.append(
                f"their read_parquet_data(window_size={size}) opens {len(missing)} files this "
                f"bundle has no configurations for, and fails on the first: {_listed(missing, 3)}"
            )
    notes += _setting_notes(bundle)
    return RuntimeExport(
        bundle.bundle_id,
        model_info,
        files,
        tuple(sizes),
        cameras,
        tuple(notes),
        {
            "statistic": bundle.manifest.get("statistic"),
            "slo_ms": bundle.manifest.get("slo_ms"),
            "charge_download": bundle.manifest.get("charge_download", False),
            "late_fallback": bundle.manifest.get("late_fallback"),
            "windows": None if windows is None else {"size": windows.size, "from": windows.origin},
        },
    )


def _model_info(
    kept: Sequence[tuple[Mapping[str, Any], RuntimeConfig]], notes: list[str]
) -> tuple[tuple[str, float, float], ...]:
    """One row per configuration (their table has no camera column): its size in Mb and
    t_exec in ms, the largest over the cameras where they differ (said in `notes`)."""
    values: dict[str, tuple[RuntimeConfig, list[float], list[float]]] = {}
    for row, named in kept:
        entry = values.setdefault(named.config, (named, [], []))
        entry[1].append(row["size_bits"] / 1e6)
        entry[2].append(row["t_exec_ms"])
    differ = sorted(
        config for config, (_, mb, ms) in values.items() if len(set(mb)) > 1 or len(set(ms)) > 1
    )
    if differ:
        notes.append(
            "their table holds one size and runtime per configuration for every camera: where "
            f"the cameras differ the largest is written ({_listed(differ)})"
        )
    ordered = sorted(values.values(), key=lambda v: v[0].order)
    return tuple((named.model, max(mb), max(ms)) for named, mb, ms in ordered)


def _window_notes(windows: Windows) -> list[str]:
    notes = [
        f"per-window accuracies from {windows.origin} (windows of {windows.size} moments): "
        "window_start_us and window_end_us are null (the window table records moment "
        "indices, not times); window_end_idx is the nominal last moment, start + size - 1"
    ]
    if windows.size not in READER_WINDOW_SIZES:
        notes.append(
            f"their read_parquet_data accepts window sizes {READER_WINDOW_SIZES}, not "
            f"{windows.size}: the window_size={windows.size} files need another reader"
        )
    return notes


def _accuracy_files(
    kept: Sequence[tuple[Mapping[str, Any], RuntimeConfig]],
    cameras: Sequence[str],
    windows: Windows | None,
    sizes: Sequence[int],
    notes: list[str],
) -> dict[str, AccuracyFile]:
    """Per accuracy file and window size: the static rows (context and window null: the
    accuracy the bundle's curves use, per camera) and, in the files of the windows' own
    size, one row per (window, camera). A camera without the file's configuration has no row
    (their reader reads a null accuracy as 1.0)."""
    base = {(row["service"], row["config"]): row["accuracy"] for row, _ in kept}
    groups: dict[str, tuple[RuntimeConfig, list[str]]] = {}
    for _, named in kept:
        configs = groups.setdefault(named.file(RUNTIME_WINDOW_SIZE), (named, []))[1]
        if named.config not in configs:
            configs.append(named.config)
    per_window = _per_window(windows)
    differ: set[str] = set()
    files: dict[str, AccuracyFile] = {}
    for first, configs in groups.values():
        table_rows = []
        for segment, start, at in [(None, None, {}), *per_window]:
            for camera in cameras:
                keys = [(camera, c) for c in configs if (camera, c) in base]
                values = {at.get(k, base[k]) for k in keys}  # the window's, else the bundle's
                if len(values) > 1:
                    differ.add(first.file(RUNTIME_WINDOW_SIZE).split("/")[-1])
                if values:  # the lower where raw image and raw input share the file
                    table_rows.append((segment, camera, start, min(values)))
        static = [r for r in table_rows if r[2] is None]
        for size in sizes:
            own = windows is not None and size == windows.size
            table = _accuracy_table(table_rows if own else static, size)
            files[first.file(size)] = AccuracyFile(table, tuple(configs), size)
    if differ:
        notes.append(
            "raw image and raw input share one file in their layout and their accuracies "
            f"differ here: the lower is written ({_listed(sorted(differ))})"
        )
    return files


def _per_window(
    windows: Windows | None,
) -> list[tuple[str, int, dict[tuple[str, str], float]]]:
    """Per window in order: its segment, start and (service, config) accuracies."""
    if windows is None:
        return []
    table = windows.table
    found: dict[int, tuple[str, int, dict[tuple[str, str], float]]] = {}
    for window, segment, start, service, config, value in zip(
        *(table[c].to_pylist() for c in ("window", "segment", "start", "service", "config")),
        table["accuracy"].to_pylist(),
        strict=True,
    ):
        found.setdefault(window, (segment, start, {}))[2][service, config] = value
    return [found[w] for w in sorted(found)]


def _accuracy_table(
    rows: Sequence[tuple[str | None, str, int | None, float]], size: int
) -> pa.Table:
    return pa.Table.from_pydict(
        {
            "context": [r[0] for r in rows],
            "camera_id": [CAMERA_IDS[r[1]] for r in rows],
            "window_start_idx": [r[2] for r in rows],
            "window_end_idx": [None if r[2] is None else r[2] + size - 1 for r in rows],
            "window_start_us": [None] * len(rows),
            "window_end_us": [None] * len(rows),
            "mean_average_precision": [r[3] for r in rows],
        },
        schema=ACCURACY_SCHEMA,
    )


def _setting_notes(bundle: Bundle) -> list[str]:
    """The bundle's settings their runtime has no place for."""
    manifest = bundle.manifest
    notes = []
    if manifest.get("charge_download"):
        notes.append(
            "the bundle charges the result's download (charge_download); their table has the "
            "upload size only, which is what is written"
        )
    weighted = [
        s["name"]
        for s in manifest["services"]
        if s.get("weight", {}) not in ({}, {"a": 1.0, "b": 0.0})
    ]
    if weighted:
        notes.append(
            f"their runtime weighs every service alike: the weights of {', '.join(weighted)} "
            "are not expressed"
        )
    if manifest.get("late_fallback") == "zero" and manifest.get("late_on_vehicle"):
        notes.append(
            "their runtime sets ED1's runtime to 1 ms, so a late on-vehicle model keeps its "
            "accuracy there (the bundle's late floors earn nothing)"
        )
    slo = (manifest.get("slo_ms") or {}).get("detection")
    if slo is not None and slo != 150:
        notes.append(
            f"the bundle's detection SLO is {slo:g} ms; their runtime's is its own t_SLO "
            "setting, and extract_obj_detect_utilities drops configurations slower than 150 ms"
        )
    return notes


# --- writing ---------------------------------------------------------------------------------


def replaceable(directory: Path) -> bool:
    """Whether `directory` may be replaced by an export: absent, empty, or an export."""
    if not directory.exists():
        return True
    if directory.is_symlink() or not directory.is_dir():
        return False
    marker = directory / MANIFEST
    if not marker.is_file():
        return not any(directory.iterdir())
    try:
        return json.loads(marker.read_text(encoding="utf-8")).get("kind") == KIND
    except (OSError, ValueError, AttributeError):
        return False


def write_export(
    directory: str | Path, export: RuntimeExport, inputs: Sequence[str | Path | None], origin: str
) -> None:
    """Write `export` into `directory` as one set (formats.atomic.atomic_directory: a reader
    finds the previous export or this one whole), each file atomically. FormatError, with
    nothing written, when the folder holds an input or is not one an export may replace
    (absent, empty, or a previous export: its MANIFEST says so)."""
    folder = Path(directory)
    if not replaceable(folder):
        raise FormatError(
            f"{folder}: exists and is not a turbo-runtime export (no {MANIFEST}); refusing to "
            "replace it: choose a new or empty folder"
        )
    refuse_replacing_inputs(folder, inputs)
    with output_lock(folder), atomic_directory(folder) as staging:
        with atomic_output(staging / MODEL_INFO) as tmp, tmp.open("w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(MODEL_INFO_COLUMNS)
            writer.writerows(export.model_info)
        for name, file in export.files.items():
            meta = {
                **header(ACCURACY_KIND, SCHEMA_VERSION),
                "bundle_id": export.bundle_id,
                "configs": list(file.configs),
                "window_size": file.window_size,
            }
            with atomic_output(staging / name) as tmp:
                pq.write_table(with_metadata(file.table, meta), tmp)
        digests = {
            name: file_sha256(staging / name) for name in (MODEL_INFO, *sorted(export.files))
        }
        record = {
            **header(KIND, SCHEMA_VERSION),
            "bundle": {"path": origin, "bundle_id": export.bundle_id},
            "settings": dict(export.settings),
            "window_sizes": list(export.window_sizes),
            "cameras": {c: CAMERA_IDS[c] for c in export.cameras},
            "notes": list(export.notes),
            "files": digests,
        }
        with atomic_output(staging / MANIFEST) as tmp:
            tmp.write_text(json.dumps(record, indent=2, sort_keys=True) + "\n", encoding="utf-8")
