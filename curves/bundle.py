"""The vehicle's bundle: load an archive (formats.bundle), hold its curves and frontiers per
grid RTT, and allocate with a bisect and a lookup (docs/bundle-format.md).

Loading checks every member's digest; `Bundle.verify` (curves.verify) recomputes the curves
with the compiler, which the vehicle does not need to import.
"""

from __future__ import annotations

import itertools
import re
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from curves.allocate import Allocation, FrontierPoints, allocate, as_float
from curves.errors import BundleError, CurvesInputError
from curves.frontier import ApplicationFrontier
from curves.utility import RttGrid, ServiceCurve, UtilityStep, between_grid_points
from formats.bundle import read_archive
from formats.errors import FormatError

if TYPE_CHECKING:  # the compiler's records: only verification and simulations build them
    from curves.compile import Resolution, Settings

_INHERITED_NOTE = re.compile(r"^from \S+ \(\w+\)(?:: )?")
"""The prefix curves.compile.resolve gives the note of an inherited accuracy."""
INSTALLED_BUNDLE = "bundle.curves.zip"
INSTALLED_LINKS = ("current", "previous")
"""A vehicle's installed state: STATE/LINK/INSTALLED_BUNDLE, LINK a symlink swapped by rename
(shipping.vehicle installs; Bundle.load_installed reads)."""
MALFORMED = (AttributeError, IndexError, KeyError, TypeError, ValueError)
"""What reading malformed manifest values or tables raises (a list where an object belongs)."""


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


@dataclass(frozen=True, eq=False)
class Bundle:
    """A loaded, digest-checked bundle: its tables, and curves and frontiers per grid RTT."""

    path: str
    manifest: Mapping[str, Any]
    bundle_id: str
    """SHA-256 of the manifest bytes (formats.bundle.bundle_id): names this exact bundle."""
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
    def load_installed(cls, state_dir: str | Path) -> Bundle:
        """The bundle in use on the vehicle (installed by `turbo-curves fetch`): `current`, or
        `previous` if `current` does not load (a damaged disk; installs never leave `current`
        half-written). Raises BundleError when neither loads."""
        state = Path(state_dir)
        errors = []
        for link in INSTALLED_LINKS:
            try:
                return cls.load(state / link / INSTALLED_BUNDLE)
            except BundleError as exc:
                errors.append(str(exc))
        raise BundleError(f"{state}: no installed bundle loads ({errors[0]})")

    @classmethod
    def load(cls, path: str | Path) -> Bundle:
        """Read a bundle (formats.bundle.read_archive: the archive checks, format, schema
        major and every member's digest), and build what allocation reads (curves, frontiers
        and their materialised points, `FrontierPoints`) once, here.
        """
        file = Path(path)
        try:
            archive = read_archive(file)
        except FormatError as exc:
            raise BundleError(str(exc)) from None
        manifest, tables = archive.manifest, archive.tables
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
        except (*MALFORMED, pa.ArrowException) as exc:
            raise BundleError(f"{file}: inconsistent bundle ({exc})") from None
        return cls(
            str(file),
            manifest,
            archive.bundle_id,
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
        from curves.verify import resolution

        return resolution(self)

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
        """Recompute every curve and frontier with the compiler and compare with what is
        stored (curves.verify.verify); raises BundleError naming the first difference."""
        from curves.verify import verify

        verify(self)

    def late_floor_sentences(self) -> list[str]:
        """In plain words, each service whose on-vehicle model misses its SLO on the machine it
        was profiled on, and what that model earns (`show`, `plot` and `build` say it)."""
        from curves.compile import LateFloor

        rule = str(self.manifest.get("late_fallback", "keep"))
        try:
            floors = [LateFloor(**entry) for entry in self.manifest.get("late_on_vehicle", [])]
        except MALFORMED as exc:
            raise BundleError(f"{self.path}: unreadable late_on_vehicle ({exc})") from None
        return [floor.sentence(rule) for floor in floors]

    def show(self, rtt_ms: float) -> dict[str, Any]:
        """The service staircases at a grid RTT, in the JSON shape of `turbo-curves show`."""
        i = self._index(rtt_ms)
        late = self.late_floor_sentences()
        return {
            "bundle_id": self.bundle_id,
            **({"late_on_vehicle": late} if late else {}),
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
