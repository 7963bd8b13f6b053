"""Model- and service-level utility (paper sections 3.1-3.3).

Units are SI throughout: bits, bits/s and seconds. A remote configuration's utility is a
unit step at its critical bandwidth b_c; a service's utility curve U_s(b) is the upper
staircase of its configurations' steps, floored by the on-vehicle model at b = 0.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from itertools import pairwise
from typing import overload

import numpy as np
import numpy.typing as npt

RTOL = 1e-9
"""Relative tolerance for "fits within": bandwidth b fits budget B when b <= B * (1 + RTOL).

It absorbs the rounding of sums of step bandwidths (about 1e-16 per addition) and of unit
conversions (Mbps to bits/s, ms to s), and is far below any measurable bandwidth (1 bit/s at
1 Gbit/s). Every solver and lookup in this package uses it, so they agree on feasibility.
"""

_SLACK = 1.0 + RTOL

INFEASIBLE = "infeasible at this RTT"


def budget_limit(budget: float) -> float:
    """The largest total bandwidth that still fits `budget` (see RTOL)."""
    return budget * _SLACK


@overload
def critical_bandwidth(
    size_bits: float, t_slo_s: float, t_exec_s: float, t_rtt_s: float
) -> float: ...
@overload
def critical_bandwidth(
    size_bits: npt.ArrayLike,
    t_slo_s: npt.ArrayLike,
    t_exec_s: npt.ArrayLike,
    t_rtt_s: npt.ArrayLike,
) -> float | npt.NDArray[np.float64]: ...
def critical_bandwidth(
    size_bits: npt.ArrayLike,
    t_slo_s: npt.ArrayLike,
    t_exec_s: npt.ArrayLike,
    t_rtt_s: npt.ArrayLike,
) -> float | npt.NDArray[np.float64]:
    """b_c = S / (t_SLO - t_exec - t_RTT), eq. (bandwidth-step), in bits/s.

    Broadcasts over numpy arrays (e.g. one configuration over an RTT grid); plain numbers give
    a float. Where the slack t_SLO - t_exec - t_RTT is not positive (or NaN) no bandwidth meets
    the SLO and the result is +inf; a zero-size payload with positive slack needs 0.
    """
    size = np.asarray(size_bits, dtype=np.float64)
    slack = (
        np.asarray(t_slo_s, dtype=np.float64)
        - np.asarray(t_exec_s, dtype=np.float64)
        - np.asarray(t_rtt_s, dtype=np.float64)
    )
    positive = slack > 0.0
    bandwidth = np.where(positive, size / np.where(positive, slack, 1.0), np.inf)
    return float(bandwidth) if bandwidth.ndim == 0 else bandwidth


@dataclass(frozen=True)
class AffineWeight:
    """f_s(u) = a*u + b of section 3.3: re-weights a service's utility in the application sum.

    `a` must be non-negative: U_s = max over models only commutes with a non-decreasing f_s.
    """

    a: float = 1.0
    b: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.a) and math.isfinite(self.b) and self.a >= 0.0):
            raise ValueError(f"affine weight needs finite a >= 0 and finite b, got {self!r}")

    @overload
    def __call__(self, u: float) -> float: ...
    @overload
    def __call__(self, u: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]: ...
    def __call__(self, u: float | npt.NDArray[np.float64]) -> float | npt.NDArray[np.float64]:
        return self.a * u + self.b


@dataclass(frozen=True)
class Candidate:
    """One configuration a service can run: its P99 payload, execution time and accuracy.

    `utility` is f_s(accuracy). On-vehicle candidates are available at b = 0 at any RTT: the
    car runs them locally and they meet the SLO by design (section 3.1).
    """

    config: str
    size_bits: float
    t_exec_s: float
    accuracy: float
    utility: float
    on_vehicle: bool

    def __post_init__(self) -> None:
        if not (math.isfinite(self.size_bits) and self.size_bits >= 0.0):
            raise ValueError(f"{self.config}: size must be finite and >= 0 bits")
        if not (math.isfinite(self.t_exec_s) and self.t_exec_s >= 0.0):
            raise ValueError(f"{self.config}: execution time must be finite and >= 0 s")
        if not (math.isfinite(self.accuracy) and math.isfinite(self.utility)):
            raise ValueError(f"{self.config}: accuracy and utility must be finite")
        if not self.on_vehicle and self.size_bits == 0.0:
            # A free cloud step at b = 0 would make the floor of U_s depend on the network.
            raise ValueError(f"{self.config}: a cloud configuration must send a payload")


@dataclass(frozen=True)
class UtilityStep:
    """A step of U_s: granting `bandwidth_bps` lets the service run `config`."""

    config: str
    bandwidth_bps: float
    utility: float
    accuracy: float

    @property
    def bandwidth_mbps(self) -> float:
        return self.bandwidth_bps / 1e6


@dataclass(frozen=True)
class ServiceCurve:
    """U_s(b) at one RTT: steps by increasing bandwidth and strictly increasing utility.

    The first step is the best on-vehicle candidate at b = 0. `dropped` lists every other
    candidate with why it is not a step ("infeasible at this RTT" or "dominated by <config>").
    """

    service: str
    rtt_s: float
    steps: tuple[UtilityStep, ...]
    dropped: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        if not self.steps or self.steps[0].bandwidth_bps != 0.0:
            raise ValueError(f"{self.service}: the first step must be at bandwidth 0")
        for lower, upper in pairwise(self.steps):
            if not (
                lower.bandwidth_bps < upper.bandwidth_bps < math.inf
                and lower.utility < upper.utility
            ):
                raise ValueError(
                    f"{self.service}: steps {lower.config} -> {upper.config} must increase "
                    "in finite bandwidth and in utility"
                )

    @cached_property
    def _bandwidths(self) -> list[float]:
        return [step.bandwidth_bps for step in self.steps]

    def step_at(self, bandwidth_bps: float) -> UtilityStep:
        """The best step a service granted `bandwidth_bps` can run (within RTOL)."""
        if not bandwidth_bps >= 0.0:
            raise ValueError(f"bandwidth must be >= 0 bits/s, got {bandwidth_bps}")
        return self.steps[bisect_right(self._bandwidths, budget_limit(bandwidth_bps)) - 1]

    def utility_at(self, bandwidth_bps: float) -> float:
        """U_s(b), the step function of section 3.2."""
        return self.step_at(bandwidth_bps).utility


def service_curves(
    service: str, candidates: Sequence[Candidate], rtts_s: npt.ArrayLike, t_slo_s: float
) -> tuple[ServiceCurve, ...]:
    """U_s at every RTT of a grid, vectorised over RTTs and configurations.

    Per RTT: candidates sorted by b_c (ties: higher utility first, then config id), keeping
    those that raise the running best utility. Raises ValueError without an on-vehicle
    candidate, with duplicate config ids, or with a non-positive SLO.
    """
    if not t_slo_s > 0.0:
        raise ValueError(f"{service}: SLO must be positive, got {t_slo_s} s")
    configs = [c.config for c in candidates]
    if len(set(configs)) != len(configs):
        raise ValueError(f"{service}: duplicate configuration ids")
    on_vehicle = np.array([c.on_vehicle for c in candidates], dtype=bool)
    if not on_vehicle.any():
        raise ValueError(f"{service}: no on-vehicle configuration to fall back on")
    size = np.array([c.size_bits for c in candidates])
    t_exec = np.array([c.t_exec_s for c in candidates])
    utility = np.array([c.utility for c in candidates])
    rtts = np.asarray(rtts_s, dtype=np.float64).reshape(-1)

    bandwidth = np.asarray(critical_bandwidth(size, t_slo_s, t_exec, rtts[:, None]))
    bandwidth[:, on_vehicle] = 0.0
    shape = bandwidth.shape
    config_rank = np.argsort(np.argsort(np.array(configs, dtype=object), kind="stable"))
    order = np.lexsort(
        (np.broadcast_to(config_rank, shape), np.broadcast_to(-utility, shape), bandwidth)
    )
    sorted_bandwidth = np.take_along_axis(bandwidth, order, axis=1)
    feasible = np.isfinite(sorted_bandwidth)
    sorted_utility = np.where(feasible, utility[order], -np.inf)
    best_before = np.maximum.accumulate(
        np.concatenate([np.full((len(rtts), 1), -np.inf), sorted_utility[:, :-1]], axis=1), axis=1
    )
    keep = sorted_utility > best_before
    # Position of the last kept step at or before each position: who dominates a dropped one.
    dominator = np.maximum.accumulate(np.where(keep, np.arange(len(configs)), 0), axis=1)

    dominated_by = [f"dominated by {config}" for config in configs]
    curves = []
    for rtt, row_order, row_bandwidth, row_keep, row_feasible, row_dominator in zip(
        rtts.tolist(),
        order.tolist(),
        sorted_bandwidth.tolist(),
        keep.tolist(),
        feasible.tolist(),
        dominator.tolist(),
        strict=True,
    ):
        steps = []
        dropped = []
        for i, b, kept, ok, d in zip(
            row_order, row_bandwidth, row_keep, row_feasible, row_dominator, strict=True
        ):
            c = candidates[i]
            if kept:
                steps.append(UtilityStep(c.config, b, c.utility, c.accuracy))
            else:
                dropped.append((c.config, dominated_by[row_order[d]] if ok else INFEASIBLE))
        curves.append(ServiceCurve(service, rtt, tuple(steps), tuple(dropped)))
    return tuple(curves)


def service_curve(
    service: str, candidates: Sequence[Candidate], rtt_s: float, t_slo_s: float
) -> ServiceCurve:
    """U_s at one RTT (see service_curves)."""
    return service_curves(service, candidates, [rtt_s], t_slo_s)[0]
