"""The curve compiler: configuration and accuracy rows -> service curves and application
frontiers over an RTT grid (paper sections 3.1-3.3).

Joining rows is the only policy here (which services exist, which accuracy a configuration
gets); the curve math is curves.utility and curves.frontier.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from curves.errors import CurvesInputError
from curves.frontier import ApplicationFrontier, application_frontier
from curves.units import inclusive_range
from curves.utility import AffineWeight, Candidate, ServiceCurve, service_curves, vehicle_floor
from formats.tables import INHERITED, AccuracyRow, ConfigRow

DEFAULT_SLO_MS: Mapping[str, float] = {"detection": 150.0, "motion": 250.0}
"""Paper section 4.3."""
DEFAULT_RTT_GRID_MS = (0.0, 200.0, 1.0)
"""start, stop (inclusive), step of the default RTT grid."""


def rtt_grid(start_ms: float, stop_ms: float, step_ms: float) -> tuple[float, ...]:
    """The RTT grid start, start + step, ... up to stop inclusive, in ms (the range rule of
    `curves.units.inclusive_range`)."""
    return inclusive_range(
        start_ms, stop_ms, step_ms, f"RTT grid {start_ms:g}:{stop_ms:g}:{step_ms:g}", "ms"
    )


@dataclass(frozen=True)
class Settings:
    """What a build is asked for: SLO per task (ms), RTT grid (ms), f_s per service."""

    slo_ms: Mapping[str, float] = field(default_factory=lambda: dict(DEFAULT_SLO_MS))
    rtt_ms: tuple[float, ...] = field(default_factory=lambda: rtt_grid(*DEFAULT_RTT_GRID_MS))
    weights: Mapping[str, AffineWeight] = field(default_factory=dict)
    statistic: str = "p99"
    strict: bool = False
    #: Charge the result's download (`output_bits`) with the upload in the critical bandwidth:
    #: b_c = (S_up + S_down) / slack. Off by default, as the paper counts the upload only.
    charge_download: bool = False

    def __post_init__(self) -> None:
        for task, slo in self.slo_ms.items():
            if not (math.isfinite(slo) and slo > 0.0):
                raise CurvesInputError(f"SLO of {task} must be positive, got {slo:g} ms")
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


@dataclass(frozen=True, eq=False)
class Compilation:
    """Everything a bundle stores: curves[i][k] is service k at settings.rtt_ms[i]."""

    settings: Settings
    resolution: Resolution
    curves: tuple[tuple[ServiceCurve, ...], ...]
    frontiers: tuple[ApplicationFrontier, ...]


def _model_accuracy(
    service: str, model: str, rows: Sequence[ConfigRow], given: Mapping[str, AccuracyRow]
) -> AccuracyRow | None:
    """The accuracy lossless configurations of `model` inherit: a row for the model key, else
    the one value the service's explicit lossless rows of that model agree on."""
    if model in given:
        return given[model]
    explicit = [
        given[r.config] for r in rows if r.model == model and r.lossless and r.config in given
    ]
    values = {a.accuracy for a in explicit}
    if len(values) > 1:
        names = ", ".join(f"{a.config}={a.accuracy:g}" for a in explicit)
        raise CurvesInputError(
            f"{service}: lossless configurations of {model} disagree ({names}); give a row for "
            f"{model} itself"
        )
    return explicit[0] if explicit else None


def _service_rows(service: str, rows: Sequence[ConfigRow], named: set[str]) -> list[ConfigRow]:
    """Rows for the service, and rows without a service whose model the service's accuracy
    rows name, directly or through one of the model's configurations. A row for the service
    replaces a service-less row of the same configuration (e.g. a measured profile row over a
    published table row)."""
    models = named | {r.model for r in rows if r.service is None and r.config in named}
    specific = {r.config for r in rows if r.service == service}
    return [
        r
        for r in rows
        if r.service == service
        or (r.service is None and r.model in models and r.config not in specific)
    ]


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
    mixed = sorted({r.key_name for r in rows if r.statistic != settings.statistic})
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
    specs: list[ServiceSpec] = []
    configurations: list[ServiceConfig] = []
    excluded: list[Excluded] = []
    warnings: list[str] = []
    used: set[tuple[str, str]] = set()
    slow: list[str] = []
    for service, given in by_service.items():
        service_rows = _service_rows(service, rows, set(given))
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
        for row in service_rows:
            used.update({(service, row.config), (service, row.model)})
            explicit = given.get(row.config)
            inherit = (
                None
                if explicit or not row.lossless
                else _model_accuracy(service, row.model, service_rows, given)
            )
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
        on_vehicle = [c for c in configurations if c.service == service and c.row.side == "vehicle"]
        if not on_vehicle:
            raise CurvesInputError(
                f"service {service}: no on-vehicle configuration with an accuracy (the floor)"
            )
        slo = settings.slo_ms[tasks[0]]
        floor = vehicle_floor([_candidate(c, specs[-1]) for c in on_vehicle], slo / 1e3)
        if floor.slow_floor:
            kept = {c.config for c in floor.usable}
            slow.extend(
                f"{service}/{c.row.config} ({c.row.t_exec_ms:g} ms > {tasks[0]} SLO {slo:g} ms)"
                for c in on_vehicle
                if c.row.config in kept
            )
    if not specs:
        raise CurvesInputError("no service has both configuration and accuracy rows")
    if slow:
        text = f"on-vehicle configurations slower than their SLO: {', '.join(slow)}"
        if settings.strict:
            raise CurvesInputError(text)
        # Kept: the on-vehicle model always runs (paper section 3.1), late or not.
        warnings.append(f"{text}; kept as the floor, since the on-vehicle model always runs")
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
    return Resolution(tuple(specs), tuple(configurations), tuple(excluded), tuple(warnings))


def transfer_bits(row: ConfigRow, charge_download: bool) -> float:
    """The bits a configuration's critical bandwidth carries: the upload, plus the result's
    download where it is charged and known."""
    return row.size_bits + (row.output_bits or 0.0 if charge_download else 0.0)


def _candidate(c: ServiceConfig, spec: ServiceSpec, charge_download: bool = False) -> Candidate:
    return Candidate(
        config=c.row.config,
        size_bits=transfer_bits(c.row, charge_download),
        t_exec_s=c.row.t_exec_ms / 1e3,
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
        _candidate(c, spec, charge_download)
        for c in resolution.configurations
        if c.service == spec.name
    )


def compile_curves(resolution: Resolution, settings: Settings) -> Compilation:
    """Service staircases per RTT (vectorised over the grid), then the frontier per RTT."""
    rtts_s = np.asarray(settings.rtt_ms) / 1e3
    per_service = [
        service_curves(
            spec.name,
            service_candidates(resolution, spec, settings.charge_download),
            rtts_s,
            spec.slo_ms / 1e3,
        )
        for spec in resolution.services
    ]
    curves = tuple(zip(*per_service, strict=True))
    frontiers = tuple(application_frontier(at_rtt) for at_rtt in curves)
    return Compilation(settings, resolution, curves, frontiers)


def compile_rows(
    rows: Sequence[ConfigRow], accuracies: Sequence[AccuracyRow], settings: Settings
) -> Compilation:
    return compile_curves(resolve(rows, accuracies, settings), settings)
