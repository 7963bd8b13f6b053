"""The paper's simulation figures (section 5.1): mean accuracy of allocation policies.

A policy is a set of configurations a service may use (its on-vehicle ones always) and a way
to share the bandwidth: equally, max-min fair as TCP's fair share would (`SPLITS`), or
optimally (the application frontier). Baselines B0-B2, TURBO and the factor analysis D1-D3
are all such policies.

Given a bundle's RTT grid, a simulation does what the vehicle does (`Bundle.allocate`): an
RTT uses the curves of the grid point at or above it, and above the grid every service runs
on the vehicle; the rows say so. Without a grid the curves are computed at the exact RTT.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from curves.compile import late_utility, service_candidates
from curves.frontier import application_frontier
from curves.utility import (
    Candidate,
    ServiceCurve,
    UtilityStep,
    between_grid_points,
    grid_point,
    service_curve,
)

if TYPE_CHECKING:  # the vehicle imports curves.bundle; only simulations need this module
    from curves.bundle import Bundle


@dataclass(frozen=True)
class Service:
    """A service to simulate: its SLO (ms) and every candidate configuration.

    `models` gives each candidate's model key, in candidate order; empty means the model is
    the configuration id's prefix (`{model}-...`, the catalog's id convention).
    `late_utility` is what its on-vehicle floor earns when it misses the SLO (f_s(0); None
    keeps its accuracy, `curves.utility.service_curves`).
    """

    name: str
    t_slo_ms: float
    candidates: tuple[Candidate, ...]
    models: tuple[str, ...] = ()
    late_utility: float | None = 0.0

    def __post_init__(self) -> None:
        if self.models and len(self.models) != len(self.candidates):
            raise ValueError(f"service {self.name}: one model per candidate, or none")

    def model_keys(self) -> set[str]:
        """The models the service's configurations run."""
        if self.models:
            return set(self.models)
        return {model_of(c.config) for c in self.candidates}


def model_of(config: str) -> str:
    """The model key of a configuration id (`ed4-image-raw` -> `ed4`; catalog keys have no
    `-`, docs/catalog-format.md)."""
    return config.partition("-")[0]


def bundle_services(bundle: Bundle) -> tuple[Service, ...]:
    """A bundle's services with every stored configuration as a candidate, in manifest order.

    Sizes, execution times, sides and accuracies come from `configurations.parquet`, SLOs and
    f_s from the manifest (utility = f_s(accuracy)), i.e. what the bundle's curves were
    compiled from: at a grid RTT, `service_curve` of these gives the bundle's own curves.
    """
    settings, resolution = bundle.resolution()
    return tuple(
        Service(
            spec.name,
            spec.slo_ms,
            service_candidates(resolution, spec, settings.charge_download),
            tuple(c.row.model for c in resolution.configurations if c.service == spec.name),
            late_utility(settings, spec),
        )
        for spec in resolution.services
    )


def bundle_compressed(bundle: Bundle) -> Callable[[str], bool]:
    """Whether a configuration of the bundle sends a compressed payload (its stored `codec`
    is set and not raw: PNG or JPEG), for `factor_policies`."""
    _, resolution = bundle.resolution()
    compressed = frozenset(
        c.row.config for c in resolution.configurations if c.row.codec not in (None, "raw")
    )
    return compressed.__contains__


Admits = Callable[[Service, Candidate], bool]
"""Whether a policy lets a service use a cloud candidate."""


@dataclass(frozen=True)
class Policy:
    """Which cloud configurations each service may use, and whether sharing is optimal;
    `meaning` says it in a few words (figure legends)."""

    name: str
    admits: Admits
    optimal: bool
    meaning: str = ""


ROW_COLUMNS = ["policy", "bandwidth_mbps", "rtt_ms", "mean_accuracy"]
"""The keys of `SimulationRow.to_dict`, in order (the CSV header)."""


@dataclass(frozen=True)
class SimulationRow:
    """A policy's mean accuracy across services at one (total bandwidth, RTT).

    `rtt_s` is the RTT asked for. When the curves of another grid RTT were used, `grid_rtt_s`
    is that RTT and `note` says so; above the grid `fallback` says every service ran on the
    vehicle (as `Allocation.note` and `.fallback` do).
    """

    policy: str
    bandwidth_bps: float
    rtt_s: float
    mean_accuracy: float
    note: str | None = None
    fallback: str | None = None
    grid_rtt_s: float | None = None

    @property
    def bandwidth_mbps(self) -> float:
        return self.bandwidth_bps / 1e6

    def to_dict(self) -> dict[str, object]:
        """ROW_COLUMNS, then `note` and `fallback` where set."""
        shape: dict[str, object] = {
            "policy": self.policy,
            "bandwidth_mbps": self.bandwidth_mbps,
            "rtt_ms": self.rtt_s * 1e3,
            "mean_accuracy": self.mean_accuracy,
        }
        if self.note is not None:
            shape["note"] = self.note
        if self.fallback is not None:
            shape["fallback"] = self.fallback
        return shape


_COMPRESSED_CODEC = re.compile(r"-(?:png|jpeg\d*)$")


def is_compressed(config: str) -> bool:
    """Whether a configuration id (`{model}-{placement}-{codec}`) sends PNG or JPEG."""
    return _COMPRESSED_CODEC.search(config) is not None


def single_cloud_config(service: Service, config: str | Mapping[str, str]) -> str:
    """The one cloud configuration a single-model baseline gives `service`.

    `config` names it (or maps service names to it). A service that lacks it uses its only
    cloud configuration only if it runs no model of that configuration's (e.g. motion's
    Motion Transformer for `ed4-image-raw`); a service that runs the model but not that
    configuration is a ValueError, as is one with several cloud configurations.
    """
    wanted = config if isinstance(config, str) else config.get(service.name)
    cloud = [c.config for c in service.candidates if not c.on_vehicle]
    if wanted in cloud:
        return wanted
    if wanted is not None and model_of(wanted) in service.model_keys():
        raise ValueError(
            f"service {service.name} offers no cloud configuration {wanted!r}, though it runs "
            f"model {model_of(wanted)}"
        )
    if len(cloud) == 1:
        return cloud[0]
    raise ValueError(f"service {service.name} offers no cloud configuration {wanted!r}")


def _single_cloud(config: str | Mapping[str, str]) -> Admits:
    return lambda service, c: c.config == single_cloud_config(service, config)


B1_CONFIG = "ed4-image-raw"
B2_CONFIG = "ed4-input-jpeg90"
"""The paper's single-configuration baselines: ED4 on the raw original image (B1), ED4 on the
preprocessed input as JPEG q90 (B2)."""


def baseline_policies(
    b1_config: str | Mapping[str, str] = B1_CONFIG,
    b2_config: str | Mapping[str, str] = B2_CONFIG,
) -> tuple[Policy, ...]:
    """Figure 5: B0 on-vehicle only; B1 and B2 one cloud config each with equal split; TURBO.

    B1 defaults to ED4 on the original image sent raw, B2 to ED4 with preprocessing on the
    vehicle and JPEG q90.
    """
    return (
        Policy("B0", lambda service, c: False, optimal=False, meaning="on-vehicle only"),
        Policy("B1", _single_cloud(b1_config), optimal=False, meaning=_for_all(b1_config)),
        Policy("B2", _single_cloud(b2_config), optimal=False, meaning=_for_all(b2_config)),
        Policy("TURBO", lambda service, c: True, optimal=True, meaning="optimal allocation"),
    )


def _for_all(config: str | Mapping[str, str]) -> str:
    """A baseline's configuration in words: the one most services use, and the others'."""
    if isinstance(config, str):
        return f"{config} for all"
    common = Counter(config.values()).most_common(1)[0][0] if config else ""
    others = [f"{service}: {c}" for service, c in config.items() if c != common]
    return f"{common} for all" + (f" ({'; '.join(others)})" if others else "")


def factor_policies(compressed: Callable[[str], bool] = is_compressed) -> tuple[Policy, ...]:
    """Figure 7: D1 many uncompressed models with equal split, D2 + optimal allocation, D3 +
    compression (= TURBO).

    D1 is uncompressed: its first step in the paper (980 Mbps for six services) is ED2 on the
    raw preprocessed input at a 163 Mbps share.
    """

    def uncompressed(service: Service, c: Candidate) -> bool:
        return not compressed(c.config)

    return (
        Policy("D1", uncompressed, optimal=False, meaning="uncompressed, shared"),
        Policy("D2", uncompressed, optimal=True, meaning="uncompressed, optimal allocation"),
        Policy("D3", lambda service, c: True, optimal=True, meaning="+ compression (= TURBO)"),
    )


def policy_curves(services: Sequence[Service], policy: Policy, rtt_ms: float) -> list[ServiceCurve]:
    """Each service's curve at `rtt_ms` over the candidates `policy` admits (its on-vehicle
    ones always)."""
    return [
        service_curve(
            service.name,
            [c for c in service.candidates if c.on_vehicle or policy.admits(service, c)],
            rtt_ms,
            service.t_slo_ms,
            service.late_utility,
        )
        for service in services
    ]


SPLITS = ("equal", "maxmin")
"""How a non-optimal policy (B1, B2, D1) shares the bandwidth: "equal" (B / n each, the
paper's baselines) or "maxmin" (max-min fair, as TCP's fair share: `maxmin_shares`)."""


def maxmin_shares(budget_bps: float, needs_bps: Sequence[float]) -> list[float]:
    """Max-min fair shares of a budget over services' needs (water-filling): a service that
    needs less than an equal share of what is left gets its need, and the rest is shared
    among the others the same way. A service's need is its top step's bandwidth: more buys
    it nothing. Shares never exceed needs; the budget is all used unless every need is met."""
    shares = [0.0] * len(needs_bps)
    left, waiting = budget_bps, sorted(range(len(needs_bps)), key=needs_bps.__getitem__)
    while waiting:
        level = left / len(waiting)
        k = waiting[0]
        if needs_bps[k] > level:
            for j in waiting:
                shares[j] = level
            break
        shares[k] = needs_bps[k]
        left -= needs_bps[k]
        waiting.pop(0)
    return shares


def _shares(curves: Sequence[ServiceCurve], budget_bps: float, split: str) -> list[float]:
    if split == "maxmin":
        return maxmin_shares(budget_bps, [curve.steps[-1].bandwidth_bps for curve in curves])
    return [budget_bps / len(curves)] * len(curves)


def shared_steps(
    curves: Sequence[ServiceCurve], budget_bps: float, split: str = "equal"
) -> list[tuple[UtilityStep, float]]:
    """A non-optimal policy's answer (B1, B2, D1): each service's share of the budget by
    `split` and the best step that share buys (`ServiceCurve.step_at`)."""
    return [
        (curve.step_at(share), share)
        for curve, share in zip(curves, _shares(curves, budget_bps, split), strict=True)
    ]


def _mean_accuracy(
    curves: Sequence[ServiceCurve],
    optimal: bool,
    bandwidths_bps: Iterable[float],
    split: str = "equal",
) -> list[float]:
    if not optimal:
        return [
            float(np.mean([step.accuracy for step, _ in shared_steps(curves, b, split)]))
            for b in bandwidths_bps
        ]
    frontier = application_frontier(curves)
    accuracy = [[step.accuracy for step in curve.steps] for curve in curves]
    chosen = frontier.choice.tolist()
    return [
        float(
            np.mean([a[i] for a, i in zip(accuracy, chosen[frontier.best_within(b)], strict=True)])
        )
        for b in bandwidths_bps
    ]


@dataclass(frozen=True)
class RttUse:
    """Which curves a simulated RTT uses: those at `curves_rtt_ms`, or on-vehicle only."""

    curves_rtt_ms: float
    on_vehicle: bool = False
    note: str | None = None
    fallback: str | None = None
    grid_rtt_s: float | None = None


def rtt_use(rtt_s: float, grid_ms: Sequence[float] | None) -> RttUse:
    """The vehicle's rule (`curves.utility.grid_point`, as `Bundle.allocate` applies it);
    the curves are computed at the grid's own milliseconds, as the bundle's were."""
    if not (math.isfinite(rtt_s) and rtt_s >= 0.0):
        raise ValueError(f"RTT must be finite and >= 0 s, got {rtt_s}")
    if grid_ms is None:
        return RttUse(rtt_s * 1e3)
    grid_s = [g / 1e3 for g in grid_ms]
    i, on_grid = grid_point(grid_s, rtt_s)
    if i == len(grid_s):
        fallback = (
            f"RTT {rtt_s * 1e3:g} ms exceeds the bundle's grid (up to {grid_ms[-1]:g} ms): "
            "on-vehicle configurations"
        )
        return RttUse(grid_ms[-1], on_vehicle=True, fallback=fallback)
    if on_grid:
        return RttUse(grid_ms[i])
    note = between_grid_points(rtt_s * 1e3, grid_ms[i])
    return RttUse(grid_ms[i], note=note, grid_rtt_s=grid_s[i])


def simulate(
    services: Sequence[Service],
    policies: Sequence[Policy],
    bandwidths_bps: npt.ArrayLike,
    rtts_s: npt.ArrayLike,
    grid_ms: Sequence[float] | None = None,
    split: str = "equal",
) -> tuple[SimulationRow, ...]:
    """Each policy's mean accuracy (not f_s-weighted utility) at every (bandwidth, RTT).

    Non-optimal policies share the bandwidth by `split` (`SPLITS`: equal, or max-min fair).
    With `grid_ms` (a bundle's RTT grid in ms, `Bundle.rtt_grid_ms`) each RTT uses the
    curves of the grid point at or above it and, above the grid, the on-vehicle
    configurations, as the vehicle would; the rows carry a note or fallback saying so.
    Without it, the curves are computed at the exact RTT. TURBO-style policies maximise the
    sum of utilities, which is mean accuracy only when every f_s is the identity (as in the
    paper's evaluation). Raises ValueError for a negative or non-finite RTT or an unknown
    split.
    """
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}: use one of {', '.join(SPLITS)}")
    bandwidths = np.asarray(bandwidths_bps, dtype=np.float64).reshape(-1).tolist()
    rtts = np.asarray(rtts_s, dtype=np.float64).reshape(-1).tolist()
    uses = [rtt_use(rtt, grid_ms) for rtt in rtts]
    rows: list[SimulationRow] = []
    for policy in policies:
        for rtt, use in zip(rtts, uses, strict=True):
            curves = policy_curves(services, policy, use.curves_rtt_ms)
            if use.on_vehicle:
                floor = float(np.mean([curve.steps[0].accuracy for curve in curves]))
                accuracy = [floor] * len(bandwidths)
            else:
                accuracy = _mean_accuracy(curves, policy.optimal, bandwidths, split)
            rows.extend(
                SimulationRow(policy.name, b, rtt, a, use.note, use.fallback, use.grid_rtt_s)
                for b, a in zip(bandwidths, accuracy, strict=True)
            )
    return tuple(rows)


def rtt_mapping(rows: Iterable[SimulationRow]) -> str | None:
    """One line on the RTTs that did not use curves of their own RTT (for the figure and the
    CLI), or None when every RTT was a grid point (or simulated exactly)."""
    mapped: dict[float, float] = {}
    above: set[float] = set()
    for row in rows:
        if row.grid_rtt_s is not None:
            mapped[row.rtt_s] = row.grid_rtt_s
        elif row.fallback is not None:
            above.add(row.rtt_s)
    parts = []
    if mapped:
        pairs = ", ".join(f"{r * 1e3:g} -> {g * 1e3:g}" for r, g in sorted(mapped.items()))
        parts.append(f"RTTs between grid points used the next grid point's curves: {pairs} ms")
    if above:
        rtts = ", ".join(f"{r * 1e3:g}" for r in sorted(above))
        parts.append(f"RTTs above the grid ran on the vehicle: {rtts} ms")
    return "; ".join(parts) + "." if parts else None


def heatmap(
    services: Sequence[Service],
    bandwidths_bps: npt.ArrayLike,
    rtts_s: npt.ArrayLike,
    grid_ms: Sequence[float] | None = None,
) -> tuple[SimulationRow, ...]:
    """Figure 1's data: B0 and TURBO rows over the bandwidth x RTT grid (see gain_over_b0);
    `grid_ms` as in `simulate`."""
    b0, *_, turbo = baseline_policies()
    return simulate(services, (b0, turbo), bandwidths_bps, rtts_s, grid_ms)


def gain_over_b0(
    rows: Iterable[SimulationRow],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """TURBO's gain over B0 in accuracy points (100 x the accuracy difference).

    Returns (bandwidths_bps, rtts_s, gain[rtt, bandwidth]); raises ValueError when the rows
    do not cover the grid for both policies.
    """
    accuracy = {(r.policy, r.rtt_s, r.bandwidth_bps): r.mean_accuracy for r in rows}
    bandwidths = sorted({b for _, _, b in accuracy})
    rtts = sorted({rtt for _, rtt, _ in accuracy})
    try:
        gain = [
            [100.0 * (accuracy["TURBO", rtt, b] - accuracy["B0", rtt, b]) for b in bandwidths]
            for rtt in rtts
        ]
    except KeyError as missing:
        raise ValueError(f"rows lack the grid point {missing}") from None
    return np.array(bandwidths), np.array(rtts), np.array(gain)
