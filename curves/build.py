"""`turbo-curves build` as a function: gather configuration rows from tables and profiles,
resolve accuracies, compile, and write the bundle (the archive format is formats.bundle's)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from curves.compile import Compilation, ServiceConfig, Settings, compile_rows
from curves.errors import CurvesInputError
from curves.profiles import DEFAULT_STATISTIC, STATISTICS, WeakRow, config_rows_from_profiles
from formats.bundle import (
    ACCURACY_PROVENANCE,
    CONFIGURATIONS_SCHEMA,
    DROPPED_SCHEMA,
    FRONTIER_SCHEMA,
    MEMBERS,
    STEPS_SCHEMA,
    WINDOWS_ENTRY,
    InputFile,
    write_archive,
)
from formats.digest import file_sha256
from formats.documents import check_shape
from formats.metadata import read_metadata
from formats.outputs import output_lock, refuse_overwriting_inputs
from formats.profile import read_profile, sidecar_files
from formats.tables import CONFIG_SCHEMA, ConfigRow, read_accuracy_table, read_config_table
from formats.windows import read_window_table


@dataclass(frozen=True)
class BuildResult:
    compilation: Compilation
    warnings: tuple[str, ...]
    #: Rows built with --allow-weak that cannot support the P99 they use (in the manifest).
    weak: tuple[WeakRow, ...] = ()


def _input(role: str, path: str | Path) -> InputFile:
    return InputFile(role, str(path), file_sha256(path))


def default_statistic(config_tables: Sequence[str | Path], profiles: bool) -> str:
    """The build's statistic when none is asked for: DEFAULT_STATISTIC (p99_upper) when it
    computes t_exec from profiles; from config tables alone, the tables' own statistic (their
    t_exec are already computed, so no other can be built from them)."""
    if profiles or not config_tables:
        return DEFAULT_STATISTIC
    found = {r.statistic for path in config_tables for r in read_config_table(path).rows}
    return found.pop() if len(found) == 1 else DEFAULT_STATISTIC


def gather_rows(
    config_tables: Sequence[str | Path],
    vehicle_profile: str | Path | None,
    cloud_profile: str | Path | None,
    settings: Settings,
    allow_weak: bool = False,
) -> tuple[list[ConfigRow], list[InputFile], list[str], list[WeakRow]]:
    """Rows from every source with the input files they came from, warnings and weak rows.

    Profile rows are per service and so replace a table's service-less row of the same
    configuration; a configuration the profiles cannot complete is reported unless a table
    row covers it. Profile rows whose stages or payload cannot support the P99 they use are
    refused (CurvesInputError) unless `allow_weak`, and then returned as weak rows.
    """
    rows: list[ConfigRow] = []
    origins: list[str] = []
    inputs: list[InputFile] = []
    tables = []
    for path in config_tables:
        table_rows = read_config_table(path).rows
        tables.append(table_rows)
        rows += table_rows
        origins += [str(path)] * len(table_rows)
        inputs.append(_input("config-table", path))
    warnings: list[str] = []
    weak: list[WeakRow] = []
    if vehicle_profile or cloud_profile:
        vehicle = read_profile(vehicle_profile) if vehicle_profile else None
        cloud = read_profile(cloud_profile) if cloud_profile else None
        measured = config_rows_from_profiles(vehicle, cloud, settings.statistic)
        covered = {r.config for r in rows}
        missing = [str(m) for m in measured.missing if m.config not in covered]
        if missing and settings.strict:
            raise CurvesInputError(f"stages missing: {'; '.join(missing)}")
        warnings += [f"left out {m}" for m in missing]
        weak = list(measured.weak)
        if weak and not allow_weak:
            w = weak[0]
            raise CurvesInputError(
                f"{len(weak)} profile rows cannot support the P99 of {settings.statistic}, e.g. "
                f"{w.service}/{w.config} {w.stage}: {w.why}; pass --allow-weak to build anyway "
                "(each is then recorded in the manifest's weak_rows)"
            )
        rows += measured.table.rows
        given = [str(p) for p in (vehicle_profile, cloud_profile) if p is not None]
        origins += [f"profiles {' + '.join(given)}"] * len(measured.table.rows)
        inputs += [
            _input(f"{side}-profile", p)
            for side, p in (("vehicle", vehicle_profile), ("cloud", cloud_profile))
            if p is not None
        ]
    if not rows and not inputs:
        raise CurvesInputError("give --config-table or --vehicle-profile/--cloud-profile")
    _refuse_duplicates(rows, origins)
    for path, table in zip(config_tables, tables, strict=True):
        other = sorted({r.statistic for r in table} - {settings.statistic})
        if other:
            raise CurvesInputError(
                f"{path}: rows at statistic {', '.join(other)}, the build's is "
                f"{settings.statistic}: pass --statistic {other[0]} to build from this table"
            )
    return rows, inputs, warnings, weak


def _refuse_duplicates(rows: Sequence[ConfigRow], origins: Sequence[str]) -> None:
    """The same (service, configuration) from two inputs (one table given twice, or a profile
    and a table row for that service) is ambiguous. A service-less row and a row for a service
    are not duplicates: the service's row replaces the other for that service."""
    seen: dict[tuple[str | None, str], str] = {}
    duplicates: list[str] = []
    for row, origin in zip(rows, origins, strict=True):
        key = (row.service, row.config)
        if key in seen:
            duplicates.append(f"{row.key_name}: given by two inputs ({seen[key]}, {origin})")
        else:
            seen[key] = origin
    if duplicates:
        more = f" (and {len(duplicates) - 1} more)" if len(duplicates) > 1 else ""
        raise CurvesInputError(duplicates[0] + more)


def _configurations_table(configurations: Sequence[ServiceConfig]) -> pa.Table:
    rows = [
        {
            **{f: getattr(c.row, f) for f in CONFIG_SCHEMA.names},
            "service": c.service,
            "accuracy": c.accuracy,
            "accuracy_source": c.accuracy_source,
            "accuracy_note": c.accuracy_note,
        }
        for c in configurations
    ]
    return pa.Table.from_pylist(rows, schema=CONFIGURATIONS_SCHEMA)


def curve_tables(compilation: Compilation) -> tuple[pa.Table, pa.Table, pa.Table]:
    """Steps, dropped candidates and frontier points of every RTT as the bundle's three long
    tables (docs/bundle-format.md), rows in grid-major, manifest service order."""
    steps: dict[str, list[Any]] = {name: [] for name in STEPS_SCHEMA.names}
    dropped: dict[str, list[Any]] = {name: [] for name in DROPPED_SCHEMA.names}
    for rtt, at_rtt in zip(compilation.settings.rtt_ms, compilation.curves, strict=True):
        for curve in at_rtt:
            n, m = len(curve.steps), len(curve.dropped)
            steps["rtt_ms"] += [rtt] * n
            steps["service"] += [curve.service] * n
            steps["step"] += range(n)
            for name in ("config", "bandwidth_bps", "utility", "accuracy"):
                steps[name] += [getattr(step, name) for step in curve.steps]
            dropped["rtt_ms"] += [rtt] * m
            dropped["service"] += [curve.service] * m
            dropped["config"] += [config for config, _ in curve.dropped]
            dropped["reason"] += [reason for _, reason in curve.dropped]
    stored = [
        (rtt, f)
        for rtt, f in zip(compilation.settings.rtt_ms, compilation.frontiers, strict=True)
        if f is not None
    ]
    frontiers = [f for _, f in stored]
    lengths = [len(f) for f in frontiers]
    n_services = len(compilation.resolution.services)
    choice = np.concatenate(
        [np.zeros((0, n_services), np.int32), *(f.choice for f in frontiers)]
    ).astype(np.int32)
    frontier = pa.Table.from_arrays(
        [
            pa.array(np.repeat([rtt for rtt, _ in stored], lengths).astype(np.float64)),
            pa.array(np.concatenate([np.arange(n, dtype=np.int32) for n in [0, *lengths]])),
            pa.array(np.concatenate([np.zeros(0), *(f.bandwidth_bps for f in frontiers)])),
            pa.array(np.concatenate([np.zeros(0), *(f.utility for f in frontiers)])),
            pa.ListArray.from_arrays(
                pa.array(np.arange(0, choice.size + 1, n_services, dtype=np.int32)),
                pa.array(choice.ravel()),
            ),
        ],
        schema=FRONTIER_SCHEMA,
    )
    return (
        pa.Table.from_pydict(steps, schema=STEPS_SCHEMA),
        pa.Table.from_pydict(dropped, schema=DROPPED_SCHEMA),
        frontier,
    )


def _manifest_fields(
    compilation: Compilation, inputs: Sequence[InputFile], weak: Sequence[WeakRow]
) -> dict[str, Any]:
    """What the manifest says besides the header and the members: settings, services, what
    was left out and why, rows built with --allow-weak, and the input files."""
    settings, resolution = compilation.settings, compilation.resolution
    return {
        "statistic": settings.statistic,
        "late_fallback": settings.late_fallback,
        "late_on_vehicle": [
            {"service": f.service, "config": f.config, "t_exec_ms": f.t_exec_ms, "slo_ms": f.slo_ms}
            for f in resolution.late
        ],
        "charge_download": settings.charge_download,
        "slo_ms": dict(settings.slo_ms),
        "rtt_ms": list(settings.rtt_ms),
        "frontier": {
            "epsilon": settings.frontier_epsilon,
            "relative": settings.frontier_relative,
            "max_points": settings.max_points,
            "epsilon_per_rtt": [None if f is None else f.epsilon for f in compilation.frontiers],
        },
        "services": [
            {
                "name": s.name,
                "task": s.task,
                "slo_ms": s.slo_ms,
                "weight": {"a": s.weight.a, "b": s.weight.b},
            }
            for s in resolution.services
        ],
        "excluded": [
            {"service": e.service, "config": e.config, "reason": e.reason}
            for e in resolution.excluded
        ],
        "warnings": list(resolution.warnings),
        "weak_rows": [w.to_dict() for w in weak],
        "inputs": [{"role": i.role, "path": i.path, "sha256": i.sha256} for i in inputs],
    }


def measured_on(accuracy: str | Path) -> dict[str, Any] | None:
    """What a measured accuracy table's `turbo` metadata (`turbo-eval`'s) says about the data
    and metric: copied into the manifest's `accuracy_provenance`; None for a table without it
    (CSV, or Parquet written elsewhere)."""
    if Path(accuracy).suffix.lower() != ".parquet":
        return None
    meta = read_metadata(accuracy, required=False)
    data = meta.get("dataset")
    if not isinstance(data, dict):
        return None
    keys = ("kind", "digest", "frames", "boxes", "random_weights")
    provenance = {
        "source": meta.get("source"),
        "dataset": {k: data[k] for k in keys if k in data},
        "metric": meta.get("metric"),
        "library": meta.get("library"),
    }
    # What the bundle's manifest holds must load again: refuse it here, not at verify.
    check_shape(provenance, ACCURACY_PROVENANCE, f"{accuracy}: 'turbo' metadata")
    return provenance


def bundle_windows(
    path: str | Path, compilation: Compilation
) -> tuple[pa.Table, dict[str, Any], list[str]]:
    """A window-accuracy table (`turbo-eval windows`) as the bundle's `windows.parquet`: its
    rows of the bundle's configurations (the others are reported and left out), the
    manifest's `windows` entry, and warnings."""
    table, meta = read_window_table(path)
    known = {(c.service, c.row.config) for c in compilation.resolution.configurations}
    pairs = list(zip(table["service"].to_pylist(), table["config"].to_pylist(), strict=True))
    keep = [pair in known for pair in pairs]
    left = sorted({f"{s}/{c}" for s, c in pairs if (s, c) not in known})
    warnings = []
    if left:
        warnings.append(
            f"{path}: left out window accuracies of {len(left)} configurations the bundle "
            f"does not have ({', '.join(left[:3])}{', ...' if len(left) > 3 else ''})"
        )
    kept = table.filter(pa.array(keep, pa.bool_()))
    count = int(np.max(table["window"].to_numpy())) + 1 if table.num_rows else 0
    entry = {"size": meta.get("window_size"), "count": count, "policy": meta.get("policy")}
    check_shape(entry, WINDOWS_ENTRY, f"{path}: 'turbo' metadata window_size and policy")
    return kept, entry, warnings


def write_bundle(
    path: str | Path,
    compilation: Compilation,
    inputs: Sequence[InputFile],
    accuracy_provenance: dict[str, Any] | None = None,
    windows: tuple[pa.Table, dict[str, Any]] | None = None,
    weak: Sequence[WeakRow] = (),
) -> None:
    """Write the compiled curves as a bundle archive, atomically (formats.bundle), with the
    accuracy table's provenance, the per-window accuracies and the rows built with
    --allow-weak when given."""
    tables = dict(
        zip(
            MEMBERS,
            (
                _configurations_table(compilation.resolution.configurations),
                *curve_tables(compilation),
            ),
            strict=True,
        )
    )
    fields = _manifest_fields(compilation, inputs, weak)
    if accuracy_provenance is not None:
        fields["accuracy_provenance"] = accuracy_provenance
    if windows is not None:
        tables["windows.parquet"], fields["windows"] = windows
    write_archive(path, tables, fields)


def build(
    output: str | Path,
    *,
    accuracy: str | Path,
    config_tables: Sequence[str | Path] = (),
    vehicle_profile: str | Path | None = None,
    cloud_profile: str | Path | None = None,
    settings: Settings | None = None,
    window_accuracy: str | Path | None = None,
    allow_weak: bool = False,
) -> BuildResult:
    """Compile and atomically write a bundle; nothing is written if any input is bad (a weak
    profile row too, unless `allow_weak`), the output is one of the inputs, or another build
    holds the output's lock (FormatError). `window_accuracy` (a window-accuracy table) adds
    per-window accuracies."""
    settings = settings or Settings()
    if settings.statistic not in STATISTICS:  # a table's own, when no --statistic is given
        raise CurvesInputError(
            f"statistic {settings.statistic!r} is not one the toolkit computes (known: "
            f"{', '.join(STATISTICS)})"
        )
    profiles = [p for p in (vehicle_profile, cloud_profile) if p is not None]
    refuse_overwriting_inputs(
        [output],
        [
            accuracy,
            *config_tables,
            *profiles,
            *(s for p in profiles for s in sidecar_files(p)),
            *([window_accuracy] if window_accuracy is not None else []),
        ],
    )
    with output_lock(output):
        rows, inputs, warnings, weak = gather_rows(
            config_tables, vehicle_profile, cloud_profile, settings, allow_weak
        )
        accuracies = read_accuracy_table(accuracy)
        inputs.append(_input("accuracy-table", accuracy))
        compilation = compile_rows(rows, accuracies, settings)
        # The manifest records everything the build warned about, the profiles' too.
        resolution = replace(
            compilation.resolution, warnings=(*warnings, *compilation.resolution.warnings)
        )
        compilation = replace(compilation, resolution=resolution)
        windows = None
        if window_accuracy is not None:
            table, entry, left_out = bundle_windows(window_accuracy, compilation)
            inputs.append(_input("window-accuracy", window_accuracy))
            windows = (table, entry)
            resolution = replace(resolution, warnings=(*resolution.warnings, *left_out))
            compilation = replace(compilation, resolution=resolution)
        held = {(c.service, c.row.config) for c in resolution.configurations}
        weak = [w for w in weak if (w.service, w.config) in held]  # of configurations kept
        write_bundle(output, compilation, inputs, measured_on(accuracy), windows, weak)
        return BuildResult(compilation, resolution.warnings, tuple(weak))
