"""The curve compiler: configuration and accuracy rows -> service curves and application
frontiers over an RTT grid (paper sections 3.1-3.3).

Joining rows is the only policy here (which services exist, which accuracy a configuration
gets); the curve math is curves.utility and curves.frontier.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from curves.errors import CurvesInputError
from curves.frontier import (
    DEFAULT_MAX_POINTS,
    ApplicationFrontier,
    application_frontier,
    small_frontier,
)
from curves.units import inclusive_range
from curves.utility import (
    LATE_FALLBACKS,
    AffineWeight,
    Candidate,
    ServiceCurve,
    service_curves,
    vehicle_floor,
)
from formats.tables import INHERITED, AccuracyRow, ConfigRow

DEFAULT_SLO_MS: Mapping[str, float] = {"detection": 150.0, "motion": 250.0}
"""Paper section 4.3."""
DEFAULT_RTT_STEP_MS = 1.0
"""Step of the default RTT grid, which runs from 0 to the largest SLO (`default_rtt_grid`)."""


def rtt_grid(start_ms: float, stop_ms: float, step_ms: float) -> tuple[float, ...]:
    """The RTT grid start, start + step, ... up to stop inclusive, in ms (the range rule of
    `curves.units.inclusive_range`)."""
    return inclusive_range(
        start_ms, stop_ms, step_ms, f"RTT grid {start_ms:g}:{stop_ms:g}:{step_ms:g}", "ms"
    )


def default_rtt_grid(slo_ms: Mapping[str, float]) -> tuple[float, ...]:
    """0, 1, ... ms up to the largest SLO, which ends the grid even off the step: past an
    SLO nothing of that task is feasible, and below it a cloud configuration may still be."""
    top = max(slo_ms.values(), default=max(DEFAULT_SLO_MS.values()))
    grid = rtt_grid(0.0, top, DEFAULT_RTT_STEP_MS)
    return grid if grid[-1] == top else (*grid, top)


@dataclass(frozen=True)
class Settings:
    """What a build is asked for: SLO per task (ms), RTT grid (ms; None: `default_rtt_grid`),
    f_s per service, what a late on-vehicle floor earns (`curves.utility.LATE_FALLBACKS`)."""

    slo_ms: Mapping[str, float] = field(default_factory=lambda: dict(DEFAULT_SLO_MS))
    rtt_ms: tuple[float, ...] = None  # type: ignore[assignment]  # None: the default grid
    weights: Mapping[str, AffineWeight] = field(default_factory=dict)
    statistic: str = "p99"
    #: Statistics that configuration-table rows may have beside `statistic` (a table of
    #: published point P99s in a build at the measured upper bounds); each is recorded.
    table_statistics: tuple[str, ...] = ()
    strict: bool = False
    late_fallback: str = "zero"
    frontier_epsilon: float = 0.0
    """How far below the optimum the frontier's allocation may lie (0: exact): absolute utility,
    or with `frontier_relative` a fraction of the RTT's best possible utility."""
    frontier_relative: bool = False
    max_points: int | None = DEFAULT_MAX_POINTS
    """The most points a stored frontier may have (None: any number); an RTT whose frontier
    has more stores none, and the vehicle solves exactly there (`curves.knapsack`)."""
    #: Charge the result's download (`output_bits`) with the upload in the critical bandwidth:
    #: b_c = (S_up + S_down) / slack. Off by default, as the paper counts the upload only.
    charge_download: bool = False

    def __post_init__(self) -> None:
        for task, slo in self.slo_ms.items():
            if not (math.isfinite(slo) and slo > 0.0):
                raise CurvesInputError(f"SLO of {task} must be positive, got {slo:g} ms")
        if self.late_fallback not in LATE_FALLBACKS:
            raise CurvesInputError(
                f"late fallback {self.late_fallback!r} is not one of {', '.join(LATE_FALLBACKS)}"
            )
        if not (math.isfinite(self.frontier_epsilon) and self.frontier_epsilon >= 0.0):
            raise CurvesInputError(
                f"frontier epsilon must be finite and >= 0, got {self.frontier_epsilon:g}"
            )
        if self.max_points is not None and self.max_points < 2:
            raise CurvesInputError(f"frontier cap must be at least 2 points, got {self.max_points}")
        if self.rtt_ms is None:
            object.__setattr__(self, "rtt_ms", default_rtt_grid(self.slo_ms))
        grid = np.asarray(self.rtt_ms, dtype=np.float64)
        if grid.size == 0:
            raise CurvesInputError("RTT grid is empty")
        if not np.isfinite(grid).all() or (grid < 0.0).any():
            raise CurvesInputError("RTT grid must hold finite, non-negative milliseconds")
        if (np.diff(grid) <= 0.0).any():
            raise CurvesInputError("RTT grid must be strictly increasing")


@dataclass(frozen=True)
class ServiceSpec:
    name: str
    task: str
    slo_ms: float
    weight: AffineWeight


def late_utility(settings: Settings, spec: ServiceSpec) -> float | None:
    """What the service's on-vehicle floor earns when it misses the SLO: f_s(0) by the paper's
    rule, None ("keep") to count it as on time (`curves.utility.service_curves`)."""
    return spec.weight(0.0) if settings.late_fallback == "zero" else None


@dataclass(frozen=True)
class LateFloor:
    """A service whose on-vehicle model misses its SLO on the machine it was profiled on."""

    service: str
    config: str
    t_exec_ms: float
    slo_ms: float

    def sentence(self, late_fallback: str) -> str:
        """The plain-words statement `build`, `show` and `plot` print."""
        worth = (
            "so it earns nothing and only cloud configurations that answer in time add accuracy"
            if late_fallback == "zero"
            else "yet counts as on time (--late-fallback keep)"
        )
        return (
            f"{self.service}: the on-vehicle model {self.config} takes {self.t_exec_ms:g} ms, "
            f"missing its {self.slo_ms:g} ms SLO on the machine it was profiled on, {worth}"
        )


@dataclass(frozen=True)
class ServiceConfig:
    """A configuration of a service with the accuracy the compiler resolved for it."""

    service: str
    row: ConfigRow
    accuracy: float
    accuracy_source: str
    accuracy_note: str


@dataclass(frozen=True)
class Excluded:
    """A (service, configuration) the bundle leaves out at every RTT, and why."""

    service: str
    config: str
    reason: str


@dataclass(frozen=True)
class Resolution:
    services: tuple[ServiceSpec, ...]
    configurations: tuple[ServiceConfig, ...]
    excluded: tuple[Excluded, ...]
    warnings: tuple[str, ...]
    late: tuple[LateFloor, ...] = ()
    """Services whose on-vehicle floor misses the SLO (`curves.utility.vehicle_floor`)."""

    @cached_property
    def by_service(self) -> Mapping[str, tuple[ServiceConfig, ...]]:
        """The configurations of each service, in order, grouped once."""
        grouped: dict[str, list[ServiceConfig]] = {}
        for c in self.configurations:
            grouped.setdefault(c.service, []).append(c)
        return {service: tuple(configs) for service, configs in grouped.items()}


@dataclass(frozen=True, eq=False)
class Compilation:
    """Everything a bundle stores: curves[i][k] is service k at settings.rtt_ms[i]; frontiers[i]
    the frontier at that RTT, or None where it has more than `settings.max_points` points."""

    settings: Settings
    resolution: Resolution
    curves: tuple[tuple[ServiceCurve, ...], ...]
    frontiers: tuple[ApplicationFrontier | None, ...]


def _model_accuracy(
    service: str, model: str, rows: Sequence[ConfigRow], given: Mapping[str, AccuracyRow]
) -> AccuracyRow | None:
    """The accuracy lossless configurations of `model` inherit: a row for the model key, else
    the one value the service's explicit lossless rows of that model (`rows`) agree on."""
    if model in given:
        return given[model]
    explicit = [given[r.config] for r in rows if r.lossless and r.config in given]
    values = {a.accuracy for a in explicit}
    if len(values) > 1:
        names = ", ".join(f"{a.config}={a.accuracy:g}" for a in explicit)
        raise CurvesInputError(
            f"{service}: lossless configurations of {model} disagree ({names}); give a row for "
            f"{model} itself"
        )
    return explicit[0] if explicit else None


@dataclass(frozen=True)
class _Rows:
    """Configuration rows indexed once (by their position, to keep the input order): each
    service's own, and the service-less ones by configuration and by model, so resolving S
    services reads each row a bounded number of times, not S times."""

    own: Mapping[str, list[int]]
    shared_by_config: Mapping[str, list[int]]
    shared_by_model: Mapping[str, list[int]]

    @classmethod
    def index(cls, rows: Sequence[ConfigRow]) -> _Rows:
        own: dict[str, list[int]] = {}
        by_config: dict[str, list[int]] = {}
        by_model: dict[str, list[int]] = {}
        for i, r in enumerate(rows):
            if r.service is not None:
                own.setdefault(r.service, []).append(i)
            else:
                by_config.setdefault(r.config, []).append(i)
                by_model.setdefault(r.model, []).append(i)
        return cls(own, by_config, by_model)


def _service_rows(
    service: str, rows: Sequence[ConfigRow], index: _Rows, named: set[str]
) -> list[ConfigRow]:
    """Rows for the service, and rows without a service whose model the service's accuracy
    rows name, directly or through one of the model's configurations. A row for the service
    replaces a service-less row of the same configuration (e.g. a measured profile row over a
    published table row)."""
    models = named | {rows[i].model for c in named for i in index.shared_by_config.get(c, ())}
    own = index.own.get(service, [])
    specific = {rows[i].config for i in own}
    shared = [
        i
        for m in models
        for i in index.shared_by_model.get(m, ())
        if rows[i].config not in specific
    ]
    return [rows[i] for i in sorted({*own, *shared})]


def resolve(
    rows: Sequence[ConfigRow], accuracies: Sequence[AccuracyRow], settings: Settings
) -> Resolution:
    """Which services exist (those of the accuracy table) and each configuration's accuracy.

    Lossless configurations without a row inherit their model's accuracy (recorded as
    `inherited`); others without one are excluded with a warning, or refused when strict.
    On-vehicle configurations follow `curves.utility.vehicle_floor`: one slower than its SLO
    is dropped from the curves when another meets the SLO; when none does, the fastest stays
    the floor (the car always runs its on-vehicle model), with a warning naming it, or is
    refused when strict.
    """
    allowed = {settings.statistic, *settings.table_statistics}
    mixed = sorted({r.key_name for r in rows if r.statistic not in allowed})
    if mixed:
        raise CurvesInputError(
            f"configurations not at statistic {settings.statistic}: {', '.join(mixed)}"
        )
    by_service: dict[str, dict[str, AccuracyRow]] = {}
    for a in accuracies:
        by_service.setdefault(a.service, {})[a.config] = a
    unknown_weights = sorted(set(settings.weights) - set(by_service))
    if unknown_weights:
        raise CurvesInputError(f"--weight names unknown service {', '.join(unknown_weights)}")
    unknown_slo = sorted(set(settings.slo_ms) - set(DEFAULT_SLO_MS) - {r.task for r in rows})
    if unknown_slo:
        raise CurvesInputError(f"--slo names unknown task {', '.join(unknown_slo)}")
    specs: list[ServiceSpec] = []
    configurations: list[ServiceConfig] = []
    excluded: list[Excluded] = []
    warnings: list[str] = []
    used: set[tuple[str, str]] = set()
    late: list[LateFloor] = []
    unrated = sorted({r.service for r in rows if r.service is not None} - set(by_service))
    if unrated:
        warnings.append(
            f"services measured but not in the accuracy table, left out: {', '.join(unrated)}"
        )
    index = _Rows.index(rows)
    for service, given in by_service.items():
        service_rows = _service_rows(service, rows, index, set(given))
        if not service_rows:
            missing = f"service {service}: no configuration rows match its accuracy rows"
            if settings.strict:
                raise CurvesInputError(missing)
            warnings.append(f"{missing}; left out")
            continue
        tasks = sorted({r.task for r in service_rows})
        if len(tasks) != 1:
            raise CurvesInputError(f"service {service}: configurations of tasks {', '.join(tasks)}")
        if tasks[0] not in settings.slo_ms:
            raise CurvesInputError(f"service {service}: no SLO for task {tasks[0]} (use --slo)")
        specs.append(
            ServiceSpec(
                service,
                tasks[0],
                settings.slo_ms[tasks[0]],
                settings.weights.get(service, AffineWeight()),
            )
        )
        start = len(configurations)
        of_model: dict[str, list[ConfigRow]] = {}
        for row in service_rows:
            of_model.setdefault(row.model, []).append(row)
        inherited: dict[str, AccuracyRow | None] = {}  # per model, when a row needs it
        for row in service_rows:
            used.update({(service, row.config), (service, row.model)})
            explicit = given.get(row.config)
            if explicit is None and row.lossless and row.model not in inherited:
                inherited[row.model] = _model_accuracy(
                    service, row.model, of_model[row.model], given
                )
            inherit = None if explicit or not row.lossless else inherited[row.model]
            if explicit is not None:
                configurations.append(
                    ServiceConfig(service, row, explicit.accuracy, explicit.source, explicit.note)
                )
            elif inherit is not None:
                note = f"from {service}/{inherit.config} ({inherit.source})"
                note += f": {inherit.note}" if inherit.note else ""
                configurations.append(
                    ServiceConfig(service, row, inherit.accuracy, INHERITED, note)
                )
            else:
                reason = "lossy, no accuracy" if not row.lossless else "no accuracy for its model"
                excluded.append(Excluded(service, row.config, reason))
        on_vehicle = [c for c in configurations[start:] if c.row.side == "vehicle"]
        if not on_vehicle:
            raise CurvesInputError(
                f"service {service}: no on-vehicle configuration with an accuracy (the floor)"
            )
        slo = settings.slo_ms[tasks[0]]
        floor = vehicle_floor([_candidate(c, specs[-1]) for c in on_vehicle], slo)
        if floor.slow_floor:
            kept = {c.config for c in floor.usable}
            late.extend(
                LateFloor(service, c.row.config, c.row.t_exec_ms, slo)
                for c in on_vehicle
                if c.row.config in kept
            )
    if not specs:
        raise CurvesInputError("no service has both configuration and accuracy rows")
    if late:
        task = {s.name: s.task for s in specs}
        slow = ", ".join(
            f"{f.service}/{f.config} ({f.t_exec_ms:g} ms > {task[f.service]} SLO {f.slo_ms:g} ms)"
            for f in late
        )
        text = f"on-vehicle configurations slower than their SLO: {slow}"
        if settings.strict:
            raise CurvesInputError(text)
        # Kept: the on-vehicle model always runs (paper section 3.1), late or not.
        worth = (
            "it earns 0 (late results are worth nothing)"
            if settings.late_fallback == "zero"
            else "--late-fallback keep counts it as on time"
        )
        warnings.append(
            f"{text}; kept as the floor, since the on-vehicle model always runs, and {worth}"
        )
    if excluded:
        names = ", ".join(f"{e.service}/{e.config} ({e.reason})" for e in excluded)
        if settings.strict:
            raise CurvesInputError(f"configurations without an accuracy: {names}")
        warnings.append(f"left out {len(excluded)} configurations without an accuracy: {names}")
    unmatched = sorted(
        f"{a.service}/{a.config}" for a in accuracies if (a.service, a.config) not in used
    )
    if unmatched:
        warnings.append(f"accuracy rows that match no configuration: {', '.join(unmatched)}")
    return Resolution(
        tuple(specs), tuple(configurations), tuple(excluded), tuple(warnings), tuple(late)
    )


def transfer_bits(row: ConfigRow, charge_download: bool) -> float:
    """The bits a configuration's critical bandwidth carries: the upload, plus the result's
    download where it is charged and known."""
    return row.size_bits + ((row.output_bits or 0.0) if charge_download else 0.0)


def _candidate(c: ServiceConfig, spec: ServiceSpec, charge_download: bool = False) -> Candidate:
    return Candidate(
        config=c.row.config,
        size_bits=transfer_bits(c.row, charge_download),
        t_exec_ms=c.row.t_exec_ms,
        accuracy=c.accuracy,
        utility=spec.weight(c.accuracy),
        on_vehicle=c.row.side == "vehicle",
    )


def service_candidates(
    resolution: Resolution, spec: ServiceSpec, charge_download: bool = False
) -> tuple[Candidate, ...]:
    """A service's resolved configurations as the curve math's candidates (utility = f_s),
    their sizes with the download where `charge_download`."""
    return tuple(
        _candidate(c, spec, charge_download) for c in resolution.by_service.get(spec.name, ())
    )


def compile_curves(resolution: Resolution, settings: Settings) -> Compilation:
    """Service staircases per RTT (vectorised over the grid), then the frontier per RTT where
    it stays within `settings.max_points`."""
    per_service = [
        service_curves(
            spec.name,
            service_candidates(resolution, spec, settings.charge_download),
            settings.rtt_ms,
            spec.slo_ms,
            late_utility(settings, spec),
        )
        for spec in resolution.services
    ]
    curves = tuple(zip(*per_service, strict=True))
    frontiers = tuple(
        application_frontier(at_rtt, frontier_epsilon(settings, at_rtt))
        if settings.max_points is None
        else small_frontier(at_rtt, frontier_epsilon(settings, at_rtt), settings.max_points)
        for at_rtt in curves
    )
    return Compilation(settings, resolution, curves, frontiers)


def frontier_epsilon(settings: Settings, curves: Sequence[ServiceCurve]) -> float:
    """The absolute epsilon of one RTT's frontier: the setting, or with `frontier_relative`
    that fraction of the best utility the RTT allows (each service's top step, summed)."""
    if not settings.frontier_relative:
        return settings.frontier_epsilon
    return settings.frontier_epsilon * abs(sum(curve.steps[-1].utility for curve in curves))


def compile_rows(
    rows: Sequence[ConfigRow], accuracies: Sequence[AccuracyRow], settings: Settings
) -> Compilation:
    return compile_curves(resolve(rows, accuracies, settings), settings)
