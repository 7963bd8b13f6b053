"""`turbo-curves build` as a function: gather configuration rows from tables and profiles,
resolve accuracies, compile, and write the bundle (the archive format is formats.bundle's)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from curves.compile import (
    Compilation,
    Excluded,
    Resolution,
    ServiceConfig,
    Settings,
    compile_rows,
)
from curves.errors import CurvesInputError
from curves.profiles import (
    DEFAULT_STATISTIC,
    STATISTICS,
    ProfileRows,
    WeakRow,
    config_rows_from_profiles,
)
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
from formats.profile import Profile, read_profile, sidecar_files
from formats.tables import CONFIG_SCHEMA, ConfigRow, read_accuracy_table, read_config_table
from formats.windows import read_window_table


@dataclass(frozen=True)
class BuildResult:
    compilation: Compilation
    warnings: tuple[str, ...]
    #: Rows built with --allow-weak that cannot support the P99 they use (in the manifest).
    weak: tuple[WeakRow, ...] = ()
    #: Measured profile rows no configuration of the bundle uses, and why (in the manifest).
    unused: tuple[UnusedRow, ...] = ()


@dataclass(frozen=True)
class UnusedRow:
    """A row of a given profile that no configuration of the bundle uses, why, and the
    configurations (SERVICE/CONFIG) of the profile that name it."""

    profile: str
    stage: str
    why: str
    configurations: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """The manifest's `unused_rows` entry."""
        return {**asdict(self), "configurations": list(self.configurations)}


TABLE_STANDS_IN = (
    "the profiles lack the rest of its configuration, for which a configuration table's row "
    "stands in (a table's total t_exec cannot be split into the sides the profiles measure)"
)
LEFT_OUT = "its configuration is left out: the profiles lack the rest of it (manifest excluded)"


TABLE_STATISTICS_BESIDE = {"p99_upper": ("p99",)}
"""Statistics a configuration table's rows may have in a build at another one: a build at the
measured upper bounds takes a published table of point P99s (it has no samples to bound), and
records each such table in the manifest's `table_statistics` and says so."""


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


@dataclass
class Gathered:
    """Configuration rows from every input, with what the build records about them."""

    rows: list[ConfigRow] = field(default_factory=list)
    inputs: list[InputFile] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    weak: list[WeakRow] = field(default_factory=list)
    #: Configurations the profiles cannot complete and no table row covers.
    left_out: list[Excluded] = field(default_factory=list)
    #: Tables whose rows are at another statistic than the build's (TABLE_STATISTICS_BESIDE):
    #: `{"input", "statistic", "configurations"}`.
    table_statistics: list[dict[str, Any]] = field(default_factory=list)
    profiles: dict[str, Profile] = field(default_factory=dict)
    measured: ProfileRows | None = None
    #: Why each configuration the profiles list did not become a profile row.
    not_built: dict[tuple[str, str], str] = field(default_factory=dict)


def gather_rows(
    config_tables: Sequence[str | Path],
    vehicle_profile: str | Path | None,
    cloud_profile: str | Path | None,
    settings: Settings,
    allow_weak: bool = False,
) -> Gathered:
    """Rows from every source with the input files they came from, warnings and weak rows.

    Profile rows are per service and so replace a table's service-less row of the same
    configuration; a configuration the profiles cannot complete is left out (and reported)
    unless a table row covers it. Profile rows whose stages or payload cannot support the P99
    they use are refused (CurvesInputError) unless `allow_weak`, and then returned as weak rows.
    A table at another statistic is refused unless TABLE_STATISTICS_BESIDE lets it stand
    beside the profiles' rows; then it is recorded.
    """
    out = Gathered()
    origins: list[str] = []
    tables = []
    for path in config_tables:
        table_rows = read_config_table(path).rows
        tables.append(table_rows)
        out.rows += table_rows
        origins += [str(path)] * len(table_rows)
        out.inputs.append(_input("config-table", path))
    covered = {r.config: str(p) for p, t in zip(config_tables, tables, strict=True) for r in t}
    if vehicle_profile or cloud_profile:
        vehicle = read_profile(vehicle_profile) if vehicle_profile else None
        cloud = read_profile(cloud_profile) if cloud_profile else None
        out.profiles = {p.path: p for p in (vehicle, cloud) if p is not None}
        measured = config_rows_from_profiles(vehicle, cloud, settings.statistic)
        out.measured = measured
        for m in measured.missing:
            if m.config in covered:
                out.not_built[m.service, m.config] = TABLE_STANDS_IN
            else:
                out.not_built[m.service, m.config] = LEFT_OUT
                lacks = f"the profiles lack {', '.join(m.absent)}"
                out.left_out.append(Excluded(m.service, m.config, lacks))
        if out.left_out and settings.strict:
            named = [f"{e.service}/{e.config}: {e.reason}" for e in out.left_out]
            raise CurvesInputError(f"stages missing: {'; '.join(named)}")
        out.warnings += [f"left out {e.service}/{e.config}: {e.reason}" for e in out.left_out]
        out.weak = list(measured.weak)
        if out.weak and not allow_weak:
            w = out.weak[0]
            raise CurvesInputError(
                f"{len(out.weak)} profile rows cannot support the P99 of {settings.statistic}, "
                f"e.g. {w.service}/{w.config} {w.stage}: {w.why}; pass --allow-weak to build "
                "anyway (each is then recorded in the manifest's weak_rows)"
            )
        out.rows += measured.table.rows
        given = [str(p) for p in (vehicle_profile, cloud_profile) if p is not None]
        origins += [f"profiles {' + '.join(given)}"] * len(measured.table.rows)
        out.inputs += [
            _input(f"{side}-profile", p)
            for side, p in (("vehicle", vehicle_profile), ("cloud", cloud_profile))
            if p is not None
        ]
    if not out.rows and not out.inputs:
        raise CurvesInputError("give --config-table or --vehicle-profile/--cloud-profile")
    _refuse_duplicates(out.rows, origins)
    beside = TABLE_STATISTICS_BESIDE.get(settings.statistic, ()) if out.profiles else ()
    for path, table in zip(config_tables, tables, strict=True):
        for other in sorted({r.statistic for r in table} - {settings.statistic}):
            if other not in beside:
                raise CurvesInputError(
                    f"{path}: rows at statistic {other}, the build's is {settings.statistic}: "
                    f"pass --statistic {other} to build from this table"
                )
            count = sum(1 for r in table if r.statistic == other)
            out.table_statistics.append(
                {"input": str(path), "statistic": other, "configurations": count}
            )
            out.warnings.append(
                f"{path}: {count} configuration rows at statistic {other} (the table's "
                f"published values: no samples to bound) beside the profiles' rows at "
                f"{settings.statistic}; each row's statistic is kept in the bundle"
            )
    return out


def unused_rows(gathered: Gathered, resolution: Resolution) -> list[UnusedRow]:
    """Every row of each given profile that no configuration of the bundle uses, and why
    (what became of the configurations that name it)."""
    if gathered.measured is None:
        return []
    held = {(c.service, c.row.config) for c in resolution.configurations}
    used = {pair for key in held for pair in gathered.measured.used.get(key, ())}
    rated = {s.name for s in resolution.services}
    why = dict(gathered.not_built)
    for x in resolution.excluded:
        why.setdefault((x.service, x.config), f"its configuration is left out: {x.reason}")
    out = []
    for path, profile in gathered.profiles.items():
        naming: dict[str, set[tuple[str, str]]] = {}
        for e in profile.configurations:
            names = [st["stage_id"] for st in e["stages"]] + [e.get("payload"), e.get("result")]
            for sid in filter(None, names):
                naming.setdefault(str(sid), set()).add((e["service"], e["config"]))
        for sid in profile.stages:
            if (path, sid) in used:
                continue
            keys = sorted(naming.get(sid, ()))
            reasons = sorted({_unused_why(key, why, held, rated) for key in keys})
            out.append(
                UnusedRow(
                    path,
                    sid,
                    "; ".join(reasons) or "no configuration of the profile names it",
                    tuple(f"{s}/{c}" for s, c in keys),
                )
            )
    return out


def _unused_why(
    key: tuple[str, str],
    why: Mapping[tuple[str, str], str],
    held: set[tuple[str, str]],
    rated: set[str],
) -> str:
    """Why a configuration that names a row did not use it: it did not become a row (why),
    it is in the bundle but takes that side from the other profile, or it is not there."""
    if key in why:
        return why[key]
    if key in held:
        return "its configuration takes this side from the other profile"
    if key[0] not in rated:
        return "its service is not in the accuracy table"
    return "its configuration is not in the bundle"


def unused_summary(unused: Sequence[UnusedRow]) -> list[str]:
    """The unused rows as warnings: one line per (profile, why), with how many and which."""
    groups: dict[tuple[str, str], list[str]] = {}
    for u in unused:
        groups.setdefault((u.profile, u.why), []).append(u.stage)
    lines = []
    for (profile, why), stages in groups.items():
        shown = ", ".join(stages[:3]) + (", ..." if len(stages) > 3 else "")
        lines.append(
            f"{profile}: {len(stages)} measured rows no configuration of the bundle uses "
            f"({shown}): {why}"
        )
    return lines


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
    compilation: Compilation,
    inputs: Sequence[InputFile],
    weak: Sequence[WeakRow],
    table_statistics: Sequence[Mapping[str, Any]] = (),
    unused: Sequence[UnusedRow] = (),
) -> dict[str, Any]:
    """What the manifest says besides the header and the members: settings, services, what
    was left out and why, rows built with --allow-weak, tables at another statistic, measured
    rows no configuration uses, and the input files."""
    settings, resolution = compilation.settings, compilation.resolution
    return {
        "statistic": settings.statistic,
        "table_statistics": [dict(t) for t in table_statistics],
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
        "unused_rows": [u.to_dict() for u in unused],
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
    table_statistics: Sequence[Mapping[str, Any]] = (),
    unused: Sequence[UnusedRow] = (),
) -> None:
    """Write the compiled curves as a bundle archive, atomically (formats.bundle), with the
    accuracy table's provenance, the per-window accuracies, the rows built with --allow-weak,
    the tables at another statistic and the unused measured rows when given."""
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
    fields = _manifest_fields(compilation, inputs, weak, table_statistics, unused)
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
        gathered = gather_rows(config_tables, vehicle_profile, cloud_profile, settings, allow_weak)
        inputs = gathered.inputs
        accuracies = read_accuracy_table(accuracy)
        inputs.append(_input("accuracy-table", accuracy))
        statistics = tuple(sorted({t["statistic"] for t in gathered.table_statistics}))
        settings = replace(settings, table_statistics=statistics)
        compilation = compile_rows(gathered.rows, accuracies, settings)
        unused = unused_rows(gathered, compilation.resolution)
        # The manifest records everything the build warned about and left out, the
        # profiles' configurations too.
        resolution = replace(
            compilation.resolution,
            excluded=(*gathered.left_out, *compilation.resolution.excluded),
            warnings=(
                *gathered.warnings,
                *compilation.resolution.warnings,
                *unused_summary(unused),
            ),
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
        weak = [w for w in gathered.weak if (w.service, w.config) in held]  # of those kept
        write_bundle(
            output,
            compilation,
            inputs,
            measured_on(accuracy),
            windows,
            weak,
            gathered.table_statistics,
            unused,
        )
        return BuildResult(compilation, resolution.warnings, tuple(weak), tuple(unused))
