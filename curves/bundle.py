"""The utility-curve bundle: one ZIP of Parquet tables and a JSON manifest (docs/bundle-format.md).

Written once by `turbo-curves build`, loaded once by the vehicle: `Bundle.load` checks digests
and rebuilds every service curve and frontier, so `Bundle.allocate` is a bisect and a lookup.
"""

from __future__ import annotations

import hashlib
import io
import itertools
import json
import re
import zipfile
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from curves.allocate import Allocation, FrontierPoints, allocate, as_float
from curves.compile import (
    Compilation,
    Resolution,
    ServiceConfig,
    ServiceSpec,
    Settings,
    compile_curves,
)
from curves.errors import BundleError, CurvesInputError
from curves.frontier import ApplicationFrontier, sums_mismatch
from curves.profiles import STATISTICS
from curves.tables import ACCURACY_SOURCES, CONFIG_SCHEMA, INHERITED, ConfigRow, header
from curves.utility import AffineWeight, RttGrid, ServiceCurve, UtilityStep, between_grid_points
from profiler.storage import ProfileFormatError, atomic_output, check_schema_version

SCHEMA_VERSION = "1.0.0"
FORMAT = "turbo-curves-bundle"
MANIFEST = "manifest.json"
_REL_TOL = 1e-9
"""verify's tolerance between stored and recomputed floats (Parquet stores them exactly)."""
_INHERITED_NOTE = re.compile(r"^from \S+ \(\w+\)(?:: )?")
"""The prefix curves.compile.resolve gives the note of an inherited accuracy."""
_INHERITED_FROM = re.compile(r"^from (?P<service>[^/\s]+)/(?P<config>\S+) \((?P<source>\w+)\)")
"""The row an inherited accuracy's note names: service, configuration or model, source."""
_MALFORMED = (AttributeError, IndexError, KeyError, TypeError, ValueError)
"""What reading malformed manifest values or tables raises (a list where an object belongs)."""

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


@dataclass(frozen=True)
class InputFile:
    """A file a bundle was built from, recorded with its digest."""

    role: str
    path: str
    sha256: str


# --- writing ------------------------------------------------------------------------------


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


def _parquet_bytes(table: pa.Table) -> bytes:
    buffer = io.BytesIO()
    pq.write_table(table, buffer)
    return buffer.getvalue()


def _manifest(
    compilation: Compilation, inputs: Sequence[InputFile], members: Mapping[str, Any]
) -> dict[str, Any]:
    settings, resolution = compilation.settings, compilation.resolution
    return {
        **header("bundle", SCHEMA_VERSION),
        "format": FORMAT,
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
        "inputs": [{"role": i.role, "path": i.path, "sha256": i.sha256} for i in inputs],
        "members": dict(members),
        "units": {"bandwidth": "bits/s", "size": "bits", "time": "ms", "rtt": "ms"},
    }


def bundle_members(compilation: Compilation, inputs: Sequence[InputFile]) -> dict[str, bytes]:
    """The archive's members as bytes, the manifest (with every other digest) last."""
    tables = (
        _configurations_table(compilation.resolution.configurations),
        *_curve_tables(compilation),
    )
    blobs = {name: _parquet_bytes(t) for name, t in zip(MEMBERS, tables, strict=True)}
    digests = {
        name: {"sha256": hashlib.sha256(b).hexdigest(), "bytes": len(b), "rows": t.num_rows}
        for (name, b), t in zip(blobs.items(), tables, strict=True)
    }
    manifest = _manifest(compilation, inputs, digests)
    return {**blobs, MANIFEST: json.dumps(manifest, indent=1, sort_keys=True).encode()}


def write_bundle(path: str | Path, compilation: Compilation, inputs: Sequence[InputFile]) -> None:
    """Write atomically: a reader sees the old file or the whole new one, never a part."""
    members = bundle_members(compilation, inputs)
    with atomic_output(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED) as archive:
        for name, blob in members.items():
            archive.writestr(zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0)), blob)


# --- reading ------------------------------------------------------------------------------


def _read_members(path: Path) -> tuple[dict[str, Any], dict[str, pa.Table]]:
    """The manifest and the tables, after checking format, schema major and every digest."""
    if not path.is_file():
        raise BundleError(f"{path}: no such bundle file")
    try:
        with zipfile.ZipFile(path) as archive:
            blobs = {name: archive.read(name) for name in archive.namelist()}
    except (OSError, zipfile.BadZipFile, zipfile.LargeZipFile) as exc:
        raise BundleError(f"{path}: not a bundle archive ({exc})") from None
    if MANIFEST not in blobs:
        raise BundleError(f"{path}: no {MANIFEST}")
    try:
        manifest = json.loads(blobs.pop(MANIFEST))
    except ValueError as exc:
        raise BundleError(f"{path}: {MANIFEST} is not JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        found = manifest.get("format") if isinstance(manifest, dict) else None
        raise BundleError(f"{path}: not a {FORMAT} (format {found!r})")
    try:
        check_schema_version(str(path), manifest.get("schema_version"), SCHEMA_VERSION)
    except ProfileFormatError as exc:
        raise BundleError(str(exc)) from None
    recorded = manifest.get("members")
    if not isinstance(recorded, dict) or not all(isinstance(v, dict) for v in recorded.values()):
        raise BundleError(f"{path}: manifest members is not an object of member objects")
    _check_member_names(path, manifest, set(recorded), set(blobs))
    for name in sorted(recorded):
        if hashlib.sha256(blobs[name]).hexdigest() != recorded[name].get("sha256"):
            raise BundleError(f"{path}: {name} does not match its SHA-256 in the manifest")
    tables = {}
    for name, schema in MEMBERS.items():
        strings = [f.name for f in schema if f.type == pa.string()]
        try:
            table = pq.read_table(pa.BufferReader(blobs[name]), read_dictionary=strings)
        except (OSError, pa.ArrowException) as exc:
            raise BundleError(f"{path}: {name} is not a readable Parquet table ({exc})") from None
        missing = [c for c in schema.names if c not in table.column_names]
        if missing:
            raise BundleError(f"{path}: {name} lacks columns {', '.join(missing)}")
        for field_ in schema:
            found = table.schema.field(field_.name).type
            if not _same_type(found, field_.type):
                raise BundleError(
                    f"{path}: {name} column {field_.name} is {found}, not {field_.type}"
                )
        if recorded[name].get("rows") != table.num_rows:
            raise BundleError(
                f"{path}: {name} has {table.num_rows} rows, the manifest records "
                f"{recorded[name].get('rows')!r}"
            )
        tables[name] = table
    return manifest, tables


def _same_type(found: pa.DataType, want: pa.DataType) -> bool:
    """A column's type is the schema's: strings may be dictionary-encoded (as read here), and a
    list's item field may have another name or nullability (other writers' conventions)."""
    if pa.types.is_dictionary(found):
        found = found.value_type
    if pa.types.is_list(found) and pa.types.is_list(want):
        return bool(found.value_type == want.value_type)
    return bool(found == want)


def _minor(version: object) -> int | None:
    """The minor version of a semver string, None when it has none."""
    parts = str(version).split(".")
    return int(parts[1]) if len(parts) > 1 and parts[1].isdigit() else None


def _check_member_names(
    path: Path, manifest: Mapping[str, Any], recorded: set[str], present: set[str]
) -> None:
    """The four members, each recorded in the manifest. Members this reader does not know are
    allowed only in a bundle of a newer minor version (a 1.x reader reads any 1.y): their
    digests are checked, their contents ignored."""
    if recorded != present or not set(MEMBERS) <= present:
        raise BundleError(
            f"{path}: members {sorted(present)} do not match the manifest's {sorted(recorded)}"
        )
    unknown = sorted(present - set(MEMBERS))
    found, ours = _minor(manifest.get("schema_version")), _minor(SCHEMA_VERSION)
    if unknown and not (found is not None and ours is not None and found > ours):
        raise BundleError(
            f"{path}: unknown members {', '.join(unknown)} in a bundle of schema "
            f"{manifest.get('schema_version')} (only a newer minor version may add members)"
        )


def _pylist(column: pa.ChunkedArray) -> list[Any]:
    """Python values of a column; dictionary-encoded strings expand from their few distinct
    values (3x faster than converting each row)."""
    array = column.combine_chunks()
    if not pa.types.is_dictionary(array.type):
        return array.to_pylist()
    values = np.array(array.dictionary.to_pylist(), dtype=object)
    return values[array.indices.to_numpy(zero_copy_only=False)].tolist()


def _groups(
    table: pa.Table, services: Sequence[str], grid: Sequence[float]
) -> list[tuple[int, int]]:
    """Row ranges of each (RTT, service) group, in grid-major, manifest service order.

    Writers emit the long tables in that order; anything else is refused, not re-sorted.
    """
    rtt_index = np.searchsorted(np.asarray(grid), table["rtt_ms"].to_numpy())
    if (rtt_index >= len(grid)).any() or not np.array_equal(
        np.asarray(grid)[rtt_index], table["rtt_ms"].to_numpy()
    ):
        raise BundleError("rows at an RTT that is not on the grid")
    lookup = {s: k for k, s in enumerate(services)}
    column = table["service"].combine_chunks()
    try:
        codes = np.array([lookup[s] for s in column.dictionary.to_pylist()], dtype=np.intp)
    except KeyError as exc:
        raise BundleError(f"rows of unknown service {exc}") from None
    service_index = codes[column.indices.to_numpy(zero_copy_only=False)]
    keys = rtt_index * len(services) + service_index
    if (np.diff(keys) < 0).any():
        raise BundleError("rows are not in grid and service order")
    bounds = np.searchsorted(keys, np.arange(len(grid) * len(services) + 1)).tolist()
    return list(itertools.pairwise(bounds))


def _rebuild_curves(
    services: Sequence[str], grid: Sequence[float], steps: pa.Table, dropped: pa.Table
) -> tuple[tuple[ServiceCurve, ...], ...]:
    """ServiceCurve objects per (RTT, service) from the long tables, in manifest order."""
    order = steps["step"].to_numpy()
    names = ("config", "bandwidth_bps", "utility", "accuracy")
    all_steps = list(map(UtilityStep, *(_pylist(steps[c]) for c in names)))
    all_dropped = list(zip(_pylist(dropped["config"]), _pylist(dropped["reason"]), strict=True))
    step_groups = _groups(steps, services, grid)
    dropped_groups = _groups(dropped, services, grid)
    n = len(services)
    curves = []
    for i, rtt in enumerate(grid):
        at_rtt = []
        for k, service in enumerate(services):
            a, b = step_groups[i * n + k]
            if not np.array_equal(order[a:b], np.arange(b - a)):
                raise BundleError(f"steps of {service} at {rtt:g} ms are not numbered 0, 1, ...")
            c, d = dropped_groups[i * n + k]
            at_rtt.append(
                ServiceCurve(service, rtt / 1e3, tuple(all_steps[a:b]), tuple(all_dropped[c:d]))
            )
        curves.append(tuple(at_rtt))
    return tuple(curves)


def _rebuild_frontiers(
    services: Sequence[str], grid: Sequence[float], table: pa.Table
) -> tuple[ApplicationFrontier, ...]:
    """One frontier per grid RTT: rows grouped by exact grid RTT, in grid order, numbered
    0, 1, ... within each group, one choice per service."""
    rtt = table["rtt_ms"].to_numpy()
    bandwidth = table["bandwidth_bps"].to_numpy()
    utility = table["utility"].to_numpy()
    points = table["point"].to_numpy()
    flat = table["choice"].combine_chunks()
    lengths = flat.value_lengths().to_numpy(zero_copy_only=False)
    if len(lengths) and (lengths != len(services)).any():
        raise BundleError("frontier rows do not have one choice per service")
    choice = flat.flatten().to_numpy().reshape(-1, len(services))
    grid_array = np.asarray(grid)
    index = np.searchsorted(grid_array, rtt)
    if (index >= len(grid)).any() or not np.array_equal(grid_array[index], rtt):
        raise BundleError("frontier rows at an RTT that is not on the grid")
    if (np.diff(index) < 0).any():
        raise BundleError("frontier rows are not grouped by RTT in grid order")
    bounds = np.searchsorted(index, np.arange(len(grid) + 1)).tolist()
    frontiers = []
    for at, (a, b) in zip(grid, itertools.pairwise(bounds), strict=True):
        if not np.array_equal(points[a:b], np.arange(b - a)):
            raise BundleError(f"frontier points at {at:g} ms are not numbered 0, 1, ...")
        # The RTT is the group's: rtt_ms / 1e3, as the curves of that grid point have it.
        frontiers.append(
            ApplicationFrontier(
                bandwidth[a:b], utility[a:b], choice[a:b], tuple(services), at / 1e3
            )
        )
    return tuple(frontiers)


def _settings(manifest: Mapping[str, Any]) -> tuple[Settings, tuple[ServiceSpec, ...]]:
    specs = tuple(
        ServiceSpec(s["name"], s["task"], float(s["slo_ms"]), AffineWeight(**s["weight"]))
        for s in manifest["services"]
    )
    settings = Settings(
        slo_ms={k: float(v) for k, v in manifest["slo_ms"].items()},
        rtt_ms=tuple(float(r) for r in manifest["rtt_ms"]),
        weights={s.name: s.weight for s in specs},
        statistic=str(manifest["statistic"]),
    )
    return settings, specs


def _service_configs(table: pa.Table) -> tuple[ServiceConfig, ...]:
    names = set(CONFIG_SCHEMA.names)
    return tuple(
        ServiceConfig(
            service=r["service"],
            row=ConfigRow(**{k: v for k, v in r.items() if k in names}),
            accuracy=r["accuracy"],
            accuracy_source=r["accuracy_source"],
            accuracy_note=r["accuracy_note"],
        )
        for r in table.to_pylist()
    )


def _column(curve: ServiceCurve, name: str) -> np.ndarray:
    return np.array([getattr(step, name) for step in curve.steps])


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=_REL_TOL, atol=0.0))


@dataclass(frozen=True, eq=False)
class Bundle:
    """A loaded, digest-checked bundle: its tables, and curves and frontiers per grid RTT."""

    path: str
    manifest: Mapping[str, Any]
    configurations: pa.Table
    steps: pa.Table
    dropped: pa.Table
    frontier_table: pa.Table
    services: tuple[str, ...]
    rtt_grid_ms: tuple[float, ...]
    _curves: tuple[tuple[ServiceCurve, ...], ...]
    _frontiers: tuple[ApplicationFrontier, ...]
    _points: tuple[FrontierPoints, ...]
    """Per grid RTT, the frontier's allocations, built once: what `allocate` looks up."""
    _grid: RttGrid
    """The grid in seconds, as the curves hold their RTT (rtt_ms / 1e3)."""

    @classmethod
    def load(cls, path: str | Path) -> Bundle:
        """Read a bundle, check format, schema major and digests, and build what allocation
        reads (curves, frontiers and their materialised points, `FrontierPoints`) once, here.
        """
        file = Path(path)
        manifest, tables = _read_members(file)
        try:
            services = tuple(str(s["name"]) for s in manifest["services"])
            grid = tuple(float(r) for r in manifest["rtt_ms"])
            curves = _rebuild_curves(
                services, grid, tables["steps.parquet"], tables["dropped.parquet"]
            )
            frontiers = _rebuild_frontiers(services, grid, tables["frontier.parquet"])
            points = []
            for rtt, frontier, at_rtt in zip(grid, frontiers, curves, strict=True):
                if (frontier.choice >= [len(c.steps) for c in at_rtt]).any():
                    raise BundleError(f"frontier at {rtt:g} ms chooses a step that is not there")
                try:
                    points.append(FrontierPoints(frontier, at_rtt))
                except ValueError as exc:
                    raise BundleError(f"frontier at {rtt:g} ms: {exc}") from None
        except BundleError as exc:
            raise BundleError(f"{file}: {exc}") from None
        except (*_MALFORMED, pa.ArrowException) as exc:
            raise BundleError(f"{file}: inconsistent bundle ({exc})") from None
        return cls(
            str(file),
            manifest,
            tables["configurations.parquet"],
            tables["steps.parquet"],
            tables["dropped.parquet"],
            tables["frontier.parquet"],
            services,
            grid,
            curves,
            frontiers,
            tuple(points),
            RttGrid([r / 1e3 for r in grid]),
        )

    @property
    def rtt_grid_s(self) -> tuple[float, ...]:
        """The RTT grid in seconds, as the curves hold it (for `curves.simulate.simulate`)."""
        return self._grid.grid_s

    def grid_index(self, rtt_ms: float) -> int:
        """The first grid RTT at or above `rtt_ms` (never promise more than the RTT allows),
        within the RTT tolerance (`curves.utility.grid_point`, as `allocate` checks it);
        len(grid) when it is above the grid."""
        return self._grid.locate(rtt_ms / 1e3)[0]

    def _index(self, rtt_ms: float) -> int:
        i = self.grid_index(rtt_ms)
        if not (rtt_ms >= 0.0 and i < len(self.rtt_grid_ms)):
            raise CurvesInputError(
                f"RTT {rtt_ms:g} ms is outside the bundle's grid "
                f"{self.rtt_grid_ms[0]:g}-{self.rtt_grid_ms[-1]:g} ms"
            )
        return i

    def curves(self, rtt_ms: float) -> tuple[ServiceCurve, ...]:
        """The service curves at the grid RTT at or above `rtt_ms` (manifest service order)."""
        return self._curves[self._index(rtt_ms)]

    def frontier(self, rtt_ms: float) -> ApplicationFrontier:
        """The application frontier at the grid RTT at or above `rtt_ms`."""
        return self._frontiers[self._index(rtt_ms)]

    def allocate(
        self, bandwidth_mbps: float, rtt_ms: float, solver: str = "frontier"
    ) -> Allocation:
        """The best allocation for measured readings; never raises on bad readings.

        Readings are numbers as `curves.allocate.as_float` takes them (not strings). An RTT
        between grid points uses the next point above (noted); above the grid, or a reading
        that is NaN, negative, infinite or not a number, gives the on-vehicle allocation with
        `fallback` set. Only a failing ILP solver ("pulp", "highs") raises (SolverError).
        """
        bandwidth, rtt = as_float(bandwidth_mbps), as_float(rtt_ms)
        budget_bps = None if bandwidth is None else bandwidth * 1e6
        rtt_s = None if rtt is None else rtt / 1e3
        n = len(self.rtt_grid_ms)
        if rtt_s is not None and rtt_s >= 0.0:  # False for NaN
            i, on_grid = self._grid.locate(rtt_s)
        else:
            i, on_grid = n, False
        at = i if i < n else n - 1
        note = None
        if i < n and not on_grid:
            used = self.rtt_grid_ms[at]
            note = between_grid_points(rtt, used)  # type: ignore[arg-type]
        return allocate(
            self._curves[at], budget_bps, rtt_s, solver, note=note, points=self._points[at]
        )

    def resolution(self) -> tuple[Settings, Resolution]:
        """The settings and configurations (with their accuracies) the bundle was compiled
        from, as the compiler's records: what `verify` recomputes the curves from and what
        simulations start from. Raises BundleError when they cannot be read back."""
        try:
            settings, specs = _settings(self.manifest)
            configs = _service_configs(self.configurations)
        except (CurvesInputError, *_MALFORMED) as exc:
            raise BundleError(f"{self.path}: cannot read the stored settings ({exc})") from None
        return settings, Resolution(specs, configs, (), ())

    def accuracy_provenance(self) -> str:
        """Where the accuracies come from, in one line (for figure titles): configurations
        per `accuracy_source`, and the note most of them share, an inherited accuracy counting
        with the note of the row it came from."""
        sources = Counter(_pylist(self.configurations["accuracy_source"]))
        notes = Counter(
            _INHERITED_NOTE.sub("", note)
            for note in _pylist(self.configurations["accuracy_note"])
            if note
        )
        counts = ", ".join(f"{n} {source}" for source, n in sources.most_common())
        text = f"Accuracies of {sum(sources.values())} configurations: {counts}."
        if notes:
            note, n = notes.most_common(1)[0]
            text += f" {n} say: {note}"
        return text

    def verify(self) -> None:
        """Recompute every curve and frontier from the stored configurations and settings and
        compare with what is stored; raises BundleError naming the first difference."""
        settings, resolution = self.resolution()
        specs = resolution.services
        self._check_provenance(settings, resolution)
        try:
            expected = compile_curves(resolution, settings)
        except (CurvesInputError, *_MALFORMED) as exc:
            raise BundleError(f"{self.path}: cannot recompute the curves ({exc})") from None
        for spec in specs:
            if settings.slo_ms.get(spec.task) != spec.slo_ms:
                raise BundleError(
                    f"{self.path}: SLO of service {spec.name} differs from its task {spec.task}'s"
                )
        for rtt, want, got in zip(self.rtt_grid_ms, expected.curves, self._curves, strict=True):
            for w, g in zip(want, got, strict=True):
                if not (
                    [s.config for s in w.steps] == [s.config for s in g.steps]
                    and _same(_column(w, "bandwidth_bps"), _column(g, "bandwidth_bps"))
                    and _same(_column(w, "utility"), _column(g, "utility"))
                    and _same(_column(w, "accuracy"), _column(g, "accuracy"))
                    and sorted(w.dropped) == sorted(g.dropped)
                ):
                    raise BundleError(
                        f"{self.path}: steps of {g.service} at {rtt:g} ms differ from the "
                        "ones its configurations give"
                    )
        for rtt, want_f, got_f in zip(
            self.rtt_grid_ms, expected.frontiers, self._frontiers, strict=True
        ):
            if not (
                _same(want_f.bandwidth_bps, got_f.bandwidth_bps)
                and _same(want_f.utility, got_f.utility)
            ):
                raise BundleError(f"{self.path}: application frontier at {rtt:g} ms is not exact")
        self._check_choices()

    def _check_provenance(self, settings: Settings, resolution: Resolution) -> None:
        """The configurations' services, statistics and accuracy sources agree with the
        manifest and with each other: an inherited accuracy is the one of the row its note
        names (a configuration of the service, or its model, which all inheritors share)."""
        if settings.statistic not in STATISTICS:
            raise BundleError(f"{self.path}: unknown statistic {settings.statistic!r}")
        names = {spec.name for spec in resolution.services}
        sources = (*ACCURACY_SOURCES, INHERITED)
        by_key = {(c.service, c.row.config): c for c in resolution.configurations}
        model_rows: dict[tuple[str, str], float] = {}
        for c in resolution.configurations:
            where = f"{self.path}: configuration {c.service}/{c.row.config}"
            if c.service not in names:
                raise BundleError(f"{where}: service {c.service} is not in the manifest")
            if c.row.statistic != settings.statistic:
                raise BundleError(
                    f"{where}: statistic {c.row.statistic}, the manifest's is {settings.statistic}"
                )
            if c.accuracy_source not in sources:
                raise BundleError(
                    f"{where}: accuracy_source {c.accuracy_source!r} is not one of "
                    f"{', '.join(sources)}"
                )
            if c.accuracy_source != INHERITED:
                continue
            named = _INHERITED_FROM.match(c.accuracy_note or "")
            if named is None or named["service"] != c.service or not c.row.lossless:
                raise BundleError(f"{where}: inherited accuracy without a lossless source row")
            row = by_key.get((c.service, named["config"]))
            if row is None and named["config"] == c.row.model:
                value = model_rows.setdefault((c.service, c.row.model), c.accuracy)
                consistent = value == c.accuracy and named["source"] in ACCURACY_SOURCES
            else:
                consistent = (
                    row is not None
                    and row.row.model == c.row.model
                    and row.accuracy_source == named["source"]
                    and row.accuracy_source != INHERITED
                    and row.accuracy == c.accuracy
                )
            if not consistent:
                raise BundleError(
                    f"{where}: inherited accuracy {c.accuracy:g} is not that of "
                    f"{c.service}/{named['config']}, the row its note names"
                )

    def _check_choices(self) -> None:
        """Each frontier point's bandwidth and utility are the sums of the steps it chooses."""
        for rtt, at_rtt, frontier in zip(
            self.rtt_grid_ms, self._curves, self._frontiers, strict=True
        ):
            if sums_mismatch(frontier, at_rtt) is not None:
                raise BundleError(
                    f"{self.path}: frontier at {rtt:g} ms does not add up to its chosen steps"
                )

    def show(self, rtt_ms: float) -> dict[str, Any]:
        """The service staircases at a grid RTT, in the JSON shape of `turbo-curves show`."""
        i = self._index(rtt_ms)
        return {
            "rtt_ms": self.rtt_grid_ms[i],
            "services": [
                {
                    "service": curve.service,
                    "steps": [
                        {
                            "config": s.config,
                            "bandwidth_mbps": s.bandwidth_mbps,
                            "utility": s.utility,
                        }
                        for s in curve.steps
                    ],
                }
                for curve in self._curves[i]
            ],
        }

    def export(self) -> dict[str, Any]:
        """The whole bundle as plain JSON data: the manifest and each table as a list of rows."""
        return {
            "manifest": dict(self.manifest),
            "configurations": self.configurations.to_pylist(),
            "steps": self.steps.to_pylist(),
            "dropped": self.dropped.to_pylist(),
            "frontier": self.frontier_table.to_pylist(),
        }
