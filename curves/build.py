"""`turbo-curves build` as a function: gather configuration rows from tables and profiles,
resolve accuracies, compile, and write the bundle."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from curves.bundle import InputFile, write_bundle
from curves.compile import Compilation, Settings, compile_rows
from curves.errors import CurvesInputError
from curves.profiles import config_rows_from_profiles
from curves.tables import ConfigRow, read_accuracy_table, read_config_table
from profiler.storage import file_sha256, read_profile


@dataclass(frozen=True)
class BuildResult:
    compilation: Compilation
    warnings: tuple[str, ...]


def _input(role: str, path: str | Path) -> InputFile:
    return InputFile(role, str(path), file_sha256(path))


def gather_rows(
    config_tables: Sequence[str | Path],
    vehicle_profile: str | Path | None,
    cloud_profile: str | Path | None,
    settings: Settings,
) -> tuple[list[ConfigRow], list[InputFile], list[str]]:
    """Rows from every source with the input files they came from, and warnings.

    Profile rows are per service and so replace a table's service-less row of the same
    configuration; a configuration the profiles cannot complete is reported unless a table
    row covers it.
    """
    rows: list[ConfigRow] = []
    origins: list[str] = []
    inputs: list[InputFile] = []
    for path in config_tables:
        table_rows = read_config_table(path).rows
        rows += table_rows
        origins += [str(path)] * len(table_rows)
        inputs.append(_input("config-table", path))
    warnings: list[str] = []
    if vehicle_profile or cloud_profile:
        vehicle = read_profile(vehicle_profile) if vehicle_profile else None
        cloud = read_profile(cloud_profile) if cloud_profile else None
        measured = config_rows_from_profiles(vehicle, cloud, settings.statistic)
        covered = {r.config for r in rows}
        missing = [str(m) for m in measured.missing if m.config not in covered]
        if missing and settings.strict:
            raise CurvesInputError(f"stages missing: {'; '.join(missing)}")
        warnings += [f"left out {m}" for m in missing]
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
    return rows, inputs, warnings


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


def build(
    output: str | Path,
    *,
    accuracy: str | Path,
    config_tables: Sequence[str | Path] = (),
    vehicle_profile: str | Path | None = None,
    cloud_profile: str | Path | None = None,
    settings: Settings | None = None,
) -> BuildResult:
    """Compile and atomically write a bundle; nothing is written if any input is bad."""
    settings = settings or Settings()
    rows, inputs, warnings = gather_rows(config_tables, vehicle_profile, cloud_profile, settings)
    accuracies = read_accuracy_table(accuracy)
    inputs.append(_input("accuracy-table", accuracy))
    compilation = compile_rows(rows, accuracies, settings)
    # The manifest records everything the build warned about, the profiles' too.
    resolution = replace(
        compilation.resolution, warnings=(*warnings, *compilation.resolution.warnings)
    )
    compilation = replace(compilation, resolution=resolution)
    write_bundle(output, compilation, inputs)
    return BuildResult(compilation, resolution.warnings)
