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
from curves.profiles import DEFAULT_STATISTIC, WeakRow, config_rows_from_profiles
from formats.bundle import (
    CONFIGURATIONS_SCHEMA,
    DROPPED_SCHEMA,
    FRONTIER_SCHEMA,
    MEMBERS,
    STEPS_SCHEMA,
    InputFile,
    write_archive,
)
from formats.digest import file_sha256
from formats.profile import read_profile
from formats.tables import CONFIG_SCHEMA, ConfigRow, read_accuracy_table, read_config_table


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


def _long_table(rows: Sequence[tuple[Any, ...]], schema: pa.Schema) -> pa.Table:
    columns = list(zip(*rows, strict=True)) or [()] * len(schema)
    return pa.Table.from_arrays(
        [pa.array(c, type=f.type) for c, f in zip(columns, schema, strict=True)], schema=schema
    )


def _curve_tables(compilation: Compilation) -> tuple[pa.Table, pa.Table, pa.Table]:
    """Steps, dropped candidates and frontier points of every RTT as three long tables."""
    per_rtt = list(zip(compilation.settings.rtt_ms, compilation.curves, strict=True))
    steps = [
        (rtt, curve.service, i, step.config, step.bandwidth_bps, step.utility, step.accuracy)
        for rtt, at_rtt in per_rtt
        for curve in at_rtt
        for i, step in enumerate(curve.steps)
    ]
    dropped = [
        (rtt, curve.service, config, reason)
        for rtt, at_rtt in per_rtt
        for curve in at_rtt
        for config, reason in curve.dropped
    ]
    frontiers = compilation.frontiers
    lengths = [len(f) for f in frontiers]
    n_services = len(compilation.resolution.services)
    choice = np.concatenate([f.choice for f in frontiers]).astype(np.int32)
    frontier = pa.Table.from_arrays(
        [
            pa.array(np.repeat(compilation.settings.rtt_ms, lengths)),
            pa.array(np.concatenate([np.arange(n, dtype=np.int32) for n in lengths])),
            pa.array(np.concatenate([f.bandwidth_bps for f in frontiers])),
            pa.array(np.concatenate([f.utility for f in frontiers])),
            pa.ListArray.from_arrays(
                pa.array(np.arange(0, choice.size + 1, n_services, dtype=np.int32)),
                pa.array(choice.ravel()),
            ),
        ],
        schema=FRONTIER_SCHEMA,
    )
    return _long_table(steps, STEPS_SCHEMA), _long_table(dropped, DROPPED_SCHEMA), frontier


def _manifest_fields(
    compilation: Compilation, inputs: Sequence[InputFile], weak: Sequence[WeakRow]
) -> dict[str, Any]:
    """What the manifest says besides the header and the members: settings, services, what
    was left out and why, rows built with --allow-weak, and the input files."""
    settings, resolution = compilation.settings, compilation.resolution
    return {
        "statistic": settings.statistic,
        "slo_ms": dict(settings.slo_ms),
        "rtt_ms": list(settings.rtt_ms),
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


def write_bundle(
    path: str | Path,
    compilation: Compilation,
    inputs: Sequence[InputFile],
    weak: Sequence[WeakRow] = (),
) -> None:
    """Write the compiled curves as a bundle archive, atomically (formats.bundle)."""
    tables = (
        _configurations_table(compilation.resolution.configurations),
        *_curve_tables(compilation),
    )
    write_archive(
        path,
        dict(zip(MEMBERS, tables, strict=True)),
        _manifest_fields(compilation, inputs, weak),
    )


def build(
    output: str | Path,
    *,
    accuracy: str | Path,
    config_tables: Sequence[str | Path] = (),
    vehicle_profile: str | Path | None = None,
    cloud_profile: str | Path | None = None,
    settings: Settings | None = None,
    allow_weak: bool = False,
) -> BuildResult:
    """Compile and atomically write a bundle; nothing is written if any input is bad (a weak
    profile row too, unless `allow_weak`)."""
    settings = settings or Settings()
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
    held = {(c.service, c.row.config) for c in resolution.configurations}
    weak = [w for w in weak if (w.service, w.config) in held]  # of configurations kept
    write_bundle(output, compilation, inputs, weak)
    return BuildResult(compilation, resolution.warnings, tuple(weak))
