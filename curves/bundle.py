"""The vehicle's bundle: load an archive (formats.bundle), hold its curves and frontiers per
grid RTT, and allocate with a bisect and a lookup (docs/bundle-format.md).

Loading checks every member's digest; `Bundle.verify` (curves.verify) recomputes the curves
with the compiler, which the vehicle does not need to import.
"""

from __future__ import annotations

import functools
import itertools
import math
import re
import sys
from collections import Counter, OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from curves.allocate import AUTO, Allocation, FrontierPoints, allocate, as_float, joined_notes
from curves.errors import BundleError, CurvesInputError
from curves.frontier import ApplicationFrontier
from curves.knapsack import Knapsack
from curves.utility import (
    MAX_BANDWIDTH_BPS,
    RttGrid,
    ServiceCurve,
    UtilityStep,
    between_grid_points,
)
from formats.bundle import read_archive
from formats.errors import FormatError
from formats.windows import check_windows

if TYPE_CHECKING:  # the compiler's records: only verification and simulations build them
    from curves.compile import Resolution, Settings

_INHERITED_NOTE = re.compile(r"^from \S+ \(\w+\)(?:: )?")
"""The prefix curves.compile.resolve gives the note of an inherited accuracy."""
_T = TypeVar("_T")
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


def _frontier_rows(
    services: Sequence[str], at: float, table: pa.Table, epsilon: float
) -> ApplicationFrontier:
    """One grid RTT's stored frontier from its rows (numbered 0, 1, ..., one choice per
    service), with the epsilon the manifest records for it."""
    points = table["point"].to_numpy()
    if not np.array_equal(points, np.arange(len(points))):
        raise BundleError(f"frontier points at {at:g} ms are not numbered 0, 1, ...")
    flat = table["choice"].combine_chunks()
    lengths = flat.value_lengths().to_numpy(zero_copy_only=False)
    if len(lengths) and (lengths != len(services)).any():
        raise BundleError("frontier rows do not have one choice per service")
    choice = flat.flatten().to_numpy().reshape(-1, len(services))
    # The RTT is the group's: rtt_ms / 1e3, as the curves of that grid point have it.
    return ApplicationFrontier(
        table["bandwidth_bps"].to_numpy(),
        table["utility"].to_numpy(),
        choice,
        tuple(services),
        at / 1e3,
        epsilon,
    )


def _grouped_rows(
    table: pa.Table, groups: Sequence[tuple[int, int]], names: Sequence[str]
) -> list[list[tuple[Any, ...]]]:
    """Per contiguous row range of `table`, its rows as tuples of the named columns: the
    columns are converted once for all the ranges."""
    start, stop = groups[0][0], groups[-1][1]
    rows = table.slice(start, stop - start)
    values = list(zip(*(_pylist(rows[name]) for name in names), strict=True))
    return [values[a - start : b - start] for a, b in groups]


KNAPSACKS_KEPT = 32
"""Grid RTTs whose prepared branch and bound (`curves.knapsack.Knapsack`, ~0.4 MB at 48
services) a bundle keeps, most recently used first: a car's RTT moves within a band."""


class _PerRtt:
    """Curves, stored frontiers and their points, and prepared branch and bounds, built for one
    grid RTT when first asked for.

    The frontier member has one row group per grid RTT that stores a frontier (the manifest's
    `frontier.epsilon_per_rtt` is not null there), read on first use. Steps and dropped
    candidates are read at load (their order checked) and become ServiceCurve objects per RTT
    on first use.
    """

    def __init__(
        self,
        services: tuple[str, ...],
        grid: tuple[float, ...],
        steps: pa.Table,
        dropped: pa.Table,
        frontier: pq.ParquetFile,
        epsilons: Sequence[float | None],
    ) -> None:
        self.services, self.grid, self.frontier_file = services, grid, frontier
        self.epsilons = epsilons
        self._step_groups = _groups(steps, services, grid)
        self._dropped_groups = _groups(dropped, services, grid)
        order = steps["step"].to_numpy()
        starts = np.repeat([a for a, _ in self._step_groups], [b - a for a, b in self._step_groups])
        if not np.array_equal(order, np.arange(len(order)) - starts):
            bad = int(np.flatnonzero(order != np.arange(len(order)) - starts)[0])
            group = next(g for g, (a, b) in enumerate(self._step_groups) if a <= bad < b)
            rtt, service = grid[group // len(services)], services[group % len(services)]
            raise BundleError(f"steps of {service} at {rtt:g} ms are not numbered 0, 1, ...")
        self._check_steps(steps)
        self._steps, self._dropped = steps, dropped
        self._curves: dict[int, tuple[ServiceCurve, ...]] = {}
        self._frontiers: dict[int, ApplicationFrontier] = {}
        self.built: dict[int, FrontierPoints] = {}
        """Frontier points of the grid RTTs asked for so far (the lookup's fast path)."""
        self._knapsacks: OrderedDict[int, Knapsack] = OrderedDict()
        stored = [i for i, e in enumerate(epsilons) if e is not None]
        self._row_group = {i: g for g, i in enumerate(stored)}
        self._check_row_groups(stored)

    def _check_steps(self, steps: pa.Table) -> None:
        """Steps that can allocate: every service has steps at every grid RTT (at least its
        floor), every value is finite and every bandwidth a whole number of bits/s up to the
        ceiling (digests that match say nothing of that)."""
        empty = next((g for g, (a, b) in enumerate(self._step_groups) if a == b), None)
        if empty is not None:
            n = len(self.services)
            raise BundleError(
                f"{self.services[empty % n]} has no steps at {self.grid[empty // n]:g} ms "
                "(not even its floor)"
            )
        for name in ("bandwidth_bps", "utility", "accuracy"):
            if not np.isfinite(steps[name].to_numpy()).all():
                raise BundleError(f"steps hold a {name} that is not a finite number")
        bandwidth = steps["bandwidth_bps"].to_numpy()
        if ((bandwidth != np.floor(bandwidth)) | (bandwidth > MAX_BANDWIDTH_BPS)).any():
            raise BundleError(
                f"steps hold a bandwidth that is not a whole number of bits/s up to "
                f"{MAX_BANDWIDTH_BPS:g} (bundles before schema 2.0: rebuild)"
            )

    def _check_row_groups(self, stored: Sequence[int]) -> None:
        """Row group g holds exactly the rows at the g-th grid RTT that stores a frontier
        (from the footer)."""
        metadata = self.frontier_file.metadata
        if metadata.num_row_groups != len(stored):
            raise BundleError(
                f"frontier member has {metadata.num_row_groups} row groups, the manifest "
                f"records frontiers at {len(stored)} grid RTTs"
            )
        column = self.frontier_file.schema_arrow.get_field_index("rtt_ms")
        for g, i in enumerate(stored):
            stats = metadata.row_group(g).column(column).statistics
            if (
                stats is None
                or not stats.has_min_max
                or not (stats.min == stats.max == self.grid[i])
            ):
                raise BundleError(f"frontier row group {g} is not the grid RTT {self.grid[i]:g} ms")

    def curves(self, i: int) -> tuple[ServiceCurve, ...]:
        if i not in self._curves:
            # One RTT's groups are contiguous (grid-major order): convert its rows at once.
            groups = range(i * len(self.services), (i + 1) * len(self.services))
            steps = _grouped_rows(
                self._steps,
                [self._step_groups[g] for g in groups],
                ("config", "bandwidth_bps", "utility", "accuracy"),
            )
            dropped = _grouped_rows(
                self._dropped, [self._dropped_groups[g] for g in groups], ("config", "reason")
            )
            self._curves[i] = tuple(
                ServiceCurve(
                    service, self.grid[i] / 1e3, tuple(UtilityStep(*r) for r in s), tuple(d)
                )
                for service, s, d in zip(self.services, steps, dropped, strict=True)
            )
        return self._curves[i]

    def frontier(self, i: int) -> ApplicationFrontier | None:
        """The stored frontier at grid RTT i, or None where the bundle stores none."""
        epsilon = self.epsilons[i]
        if epsilon is None:
            return None
        if i not in self._frontiers:
            # One thread: a pool's wake-ups cost 20x the decode on a busy machine (18 ms).
            table = self.frontier_file.read_row_group(self._row_group[i], use_threads=False)
            self._frontiers[i] = _frontier_rows(self.services, self.grid[i], table, epsilon)
        return self._frontiers[i]

    def points(self, i: int) -> FrontierPoints | None:
        if i not in self.built:
            frontier, at_rtt = self.frontier(i), self.curves(i)
            if frontier is None:
                return None
            at = self.grid[i]
            if (frontier.choice >= [len(c.steps) for c in at_rtt]).any():
                raise BundleError(f"frontier at {at:g} ms chooses a step that is not there")
            try:
                self.built[i] = FrontierPoints(frontier, at_rtt)
            except ValueError as exc:
                raise BundleError(f"frontier at {at:g} ms: {exc}") from None
        return self.built[i]

    def knapsack(self, i: int) -> Knapsack:
        """Grid RTT i's curves prepared for the branch and bound (KNAPSACKS_KEPT kept)."""
        if i in self._knapsacks:
            self._knapsacks.move_to_end(i)
        else:
            self._knapsacks[i] = Knapsack(self.curves(i))
            if len(self._knapsacks) > KNAPSACKS_KEPT:
                self._knapsacks.popitem(last=False)
        return self._knapsacks[i]


def approximate(epsilon: float) -> str:
    """The note of a lookup on an approximate frontier: how far below the optimum it may be."""
    return f"approximate frontier at this RTT: within {epsilon:.3g} utility of the optimum"


def frontier_epsilons(manifest: Mapping[str, Any], n: int) -> list[float | None]:
    """Per grid RTT, the epsilon of the frontier stored there (0: exact), or None where the
    bundle stores none (the manifest's `frontier.epsilon_per_rtt`)."""
    values = manifest.get("frontier", {}).get("epsilon_per_rtt")
    if not isinstance(values, list) or len(values) != n:
        raise BundleError("frontier epsilon_per_rtt does not have one value per grid RTT")
    for value in values:
        if value is not None and not (
            isinstance(value, (int, float))
            and not isinstance(value, bool)
            and math.isfinite(value)
            and value >= 0
        ):
            raise BundleError(f"frontier epsilon_per_rtt holds {value!r}, not null or >= 0")
    return [None if v is None else float(v) for v in values]


def _windows(file: Path, table: pa.Table | None) -> pa.Table | None:
    """The optional windows member, checked (formats.windows)."""
    if table is None:
        return None
    try:
        return check_windows(f"{file}: windows.parquet", table)
    except FormatError as exc:
        raise BundleError(str(exc)) from None


def _measured_on(provenance: object) -> str:
    """The manifest's `accuracy_provenance` (a measured accuracy table's data), in words."""
    if not isinstance(provenance, dict) or not isinstance(provenance.get("dataset"), dict):
        return ""
    data = provenance["dataset"]
    text = (
        f" Measured on {data.get('kind', '?')} {str(data.get('digest', '?'))[:12]}: "
        f"{data.get('frames', '?')} frames, {data.get('boxes', '?')} boxes."
    )
    if data.get("random_weights"):
        text += f" Random weights ({', '.join(map(str, data['random_weights']))}): meaningless."
    return text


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
    services: tuple[str, ...]
    rtt_grid_ms: tuple[float, ...]
    _per_rtt: _PerRtt
    """Per grid RTT, curves, frontier and the frontier's allocations, built once on first
    use: what `allocate` looks up."""
    _grid: RttGrid
    """The grid in seconds, as the curves hold their RTT (rtt_ms / 1e3)."""
    window_table: pa.Table | None = None
    """The optional per-window accuracies (formats.windows; `allocate(..., window=i)`)."""
    _window_curves: dict[tuple[int, int], Knapsack] = field(default_factory=dict, repr=False)
    """Per (window, grid RTT index), the window's recomputed curves, prepared for the branch
    and bound (curves.windows)."""
    install_note: str | None = None
    """Set by `load_installed` when it noticed something wrong with the installs (why it
    used `previous`): for the runtime to log. None otherwise."""

    @classmethod
    def load_installed(cls, state_dir: str | Path) -> Bundle:
        """The bundle in use on the vehicle (installed by `turbo-curves fetch`): `current`, or
        `previous` when `current` is not what the signed metadata says, does not load or cannot
        allocate (curves.installed: checked on every call, `install_note` says why). Raises
        BundleError when neither can be used."""
        from curves.installed import load_installed

        return load_installed(state_dir)

    @classmethod
    def load(cls, path: str | Path) -> Bundle:
        """Read a bundle (formats.bundle.read_archive: the archive checks, format, schema
        major and every member's digest), and build what allocation reads (curves, frontiers
        and their materialised points, `FrontierPoints`) once, here.
        """
        file = Path(path)
        try:
            archive = read_archive(file, lazy=frozenset({"frontier.parquet"}))
        except FormatError as exc:
            raise BundleError(str(exc)) from None
        manifest, tables = archive.manifest, archive.tables
        try:
            services = tuple(str(s["name"]) for s in manifest["services"])
            grid = tuple(float(r) for r in manifest["rtt_ms"])
            per_rtt = _PerRtt(
                services,
                grid,
                tables["steps.parquet"],
                tables["dropped.parquet"],
                archive.files["frontier.parquet"],
                frontier_epsilons(manifest, len(grid)),
            )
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
            services,
            grid,
            per_rtt,
            RttGrid([r / 1e3 for r in grid]),
            _windows(file, tables.get("windows.parquet")),
        )

    def _at(self, build: Callable[[int], _T], i: int) -> _T:
        """One grid RTT's record, built on first use; a malformed one is a BundleError."""
        try:
            return build(i)
        except BundleError as exc:
            raise BundleError(f"{self.path}: {exc}") from None
        except (*MALFORMED, pa.ArrowException) as exc:
            raise BundleError(f"{self.path}: inconsistent bundle ({exc})") from None

    @property
    def frontier_table(self) -> pa.Table:
        """The whole frontier member as one table (every RTT: `export` reads it)."""
        return self._per_rtt.frontier_file.read(use_threads=False)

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
        return self._at(self._per_rtt.curves, self._index(rtt_ms))

    def frontier(self, rtt_ms: float) -> ApplicationFrontier | None:
        """The stored application frontier at the grid RTT at or above `rtt_ms`, or None
        where the bundle stores none (it had more than `frontier.max_points` points)."""
        return self._at(self._per_rtt.frontier, self._index(rtt_ms))

    @property
    def stored_frontiers(self) -> int:
        """How many grid RTTs store a frontier (the lookup's fast path)."""
        return sum(e is not None for e in self._per_rtt.epsilons)

    @property
    def window_count(self) -> int:
        """How many windows have their own accuracies (0: the bundle has none)."""
        table = self.window_table
        return (
            0 if table is None or not table.num_rows else int(pc.max(table["window"]).as_py()) + 1
        )

    def window_curves(self, window: int, rtt_ms: float) -> tuple[ServiceCurve, ...]:
        """The service curves of `window` at the grid RTT at or above `rtt_ms`: recomputed
        from the stored configurations with the window's accuracies (curves.windows: its
        cost), once per (window, grid RTT). CurvesInputError for a window not in the bundle."""
        return self._windowed(window, self._index(rtt_ms)).curves

    @functools.cached_property
    def _stored(self) -> tuple[Settings, Resolution]:
        """The settings and stored configurations as the compiler's records, read once (for
        windows)."""
        return self.resolution()

    def _windowed(self, window: int, at: int) -> Knapsack:
        if not (isinstance(window, int) and 0 <= window < self.window_count):
            raise CurvesInputError(
                f"window {window!r} is not in the bundle (it has {self.window_count} windows)"
            )
        if (window, at) not in self._window_curves:
            from curves.windows import curves_with_accuracies
            from formats.windows import window_accuracies

            assert self.window_table is not None
            accuracy = window_accuracies(self.window_table, window)
            curves = curves_with_accuracies(*self._stored, accuracy, self.rtt_grid_ms[at])
            self._window_curves[window, at] = Knapsack(curves)
        return self._window_curves[window, at]

    def allocate(
        self,
        bandwidth_mbps: float,
        rtt_ms: float,
        solver: str = AUTO,
        window: int | None = None,
    ) -> Allocation:
        """The best allocation for measured readings; never raises on bad readings.

        Readings are numbers as `curves.allocate.as_float` takes them (not strings). An RTT
        between grid points uses the next point above (noted); above the grid, or a reading
        that is NaN, negative, infinite or not a number, gives the on-vehicle allocation with
        `fallback` set. `solver` "auto" (default) is exact everywhere: the lookup where the
        bundle stores an exact frontier for the RTT, else the branch and bound
        (`curves.knapsack`; from the stored approximate frontier's lookup where there is
        one), which reports a proven `bound` in the rare case it reaches its work limit.
        "frontier" looks up (within the recorded bound on an approximate frontier;
        CurvesInputError at an RTT without one), "bnb" always solves, "pulp" and "highs" solve
        the ILP (SolverError when it fails; MissingExtraError when not installed). With
        `window`, the curves are that window's (`window_curves`; "auto" is the branch and
        bound; a window the bundle does not have raises CurvesInputError: it is not a
        reading).
        """
        bandwidth, rtt = as_float(bandwidth_mbps), as_float(rtt_ms)
        budget_bps = None if bandwidth is None else bandwidth * 1e6
        if (
            bandwidth is not None
            and math.isfinite(bandwidth)
            and not math.isfinite(bandwidth * 1e6)
        ):
            # 1e308 Mbps overflows in bit/s: a finite reading stays finite (allocated as any
            # huge budget is), not taken for an infinite one
            budget_bps = math.copysign(sys.float_info.max, bandwidth)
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
        if window is not None:
            knapsack = self._windowed(window, at)
            solver = "bnb" if solver == AUTO else solver
            return allocate(
                knapsack.curves, budget_bps, rtt_s, solver, note=note, knapsack=knapsack
            )
        points = self._per_rtt.built.get(at) or self._at(self._per_rtt.points, at)
        epsilon = None if points is None else points.frontier.epsilon
        if solver == AUTO:
            solver = "frontier" if epsilon == 0.0 else "bnb"
        if solver == "frontier":
            if points is None:
                raise CurvesInputError(
                    f"the bundle stores no frontier at {self.rtt_grid_ms[at]:g} ms (it had more "
                    "than frontier.max_points points): use solver auto or bnb"
                )
            result = allocate(points.curves, budget_bps, rtt_s, solver, note=note, points=points)
            if epsilon and result.fallback is None:
                note = joined_notes(note, approximate(epsilon))
                return replace(result, note=note, bound=result.utility + epsilon)
            return result
        curves = self._at(self._per_rtt.curves, at)
        if solver != "bnb":
            return allocate(curves, budget_bps, rtt_s, solver, note=note, points=points)
        knapsack = self._at(self._per_rtt.knapsack, at)
        return allocate(
            curves, budget_bps, rtt_s, solver, note=note, points=points, knapsack=knapsack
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
        stripped = (
            _INHERITED_NOTE.sub("", n) for n in _pylist(self.configurations["accuracy_note"])
        )
        notes = Counter(note for note in stripped if note)
        counts = ", ".join(f"{n} {source}" for source, n in sources.most_common())
        text = f"Accuracies of {sum(sources.values())} configurations: {counts}."
        if notes:
            note, n = notes.most_common(1)[0]
            text += f" {n} say: {note}"
        return text + _measured_on(self.manifest.get("accuracy_provenance"))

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
                for curve in self._at(self._per_rtt.curves, i)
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
