"""The application-level utility curve, eq. (application-utility), as an exact Pareto frontier.

Every choice of one step per service gives a point (sum of b_s, sum of f_s(U_s)); the
frontier keeps the points no other point beats with less or equal bandwidth, where "beats"
means by more than `curves.utility.UTILITY_TOL` (a gain of rounding noise buys nothing).
Allocating a budget B is then a lookup of the last frontier point within B, instead of solving
the ILP.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from curves.utility import ServiceCurve, budget_limit, utility_threshold


@dataclass(frozen=True, eq=False)
class ApplicationFrontier:
    """U_app at one RTT (`rtt_s`, the RTT of the curves it was built from): bandwidth strictly
    increasing from 0, utility increasing by more than the tolerance at every point
    (`curves.utility.utility_threshold`).

    `choice[i, k]` indexes the step of service `services[k]` chosen at point i (into that
    service curve's `steps`), so point 0 is the all-on-vehicle allocation. The arrays are
    read-only copies; equality is identity (arrays have no single truth value).
    """

    bandwidth_bps: npt.NDArray[np.float64]
    utility: npt.NDArray[np.float64]
    choice: npt.NDArray[np.intp]
    services: tuple[str, ...]
    rtt_s: float
    _bandwidths: list[float] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        bandwidth = _frozen(self.bandwidth_bps, np.float64)
        utility = _frozen(self.utility, np.float64)
        choice = _frozen(self.choice, np.intp)
        services = tuple(self.services)
        n = len(bandwidth)
        if bandwidth.ndim != 1 or n == 0 or utility.shape != (n,):
            raise ValueError("frontier needs 1-D bandwidth and utility of one non-zero length")
        if choice.shape != (n, len(services)) or (choice < 0).any():
            raise ValueError(f"choice must be non-negative indices of shape ({n}, {len(services)})")
        if bandwidth[0] != 0.0 or not (np.isfinite(bandwidth).all() and np.isfinite(utility).all()):
            raise ValueError("frontier must be finite and start at bandwidth 0")
        if (np.diff(bandwidth) <= 0.0).any():
            raise ValueError("frontier bandwidth must be strictly increasing")
        if (utility[1:] <= utility_threshold(utility[:-1])).any():
            raise ValueError("frontier utility must increase by more than the tolerance")
        rtt = float(self.rtt_s)
        if not (math.isfinite(rtt) and rtt >= 0.0):
            raise ValueError(f"frontier RTT must be finite and >= 0 s, got {self.rtt_s}")
        object.__setattr__(self, "rtt_s", rtt)
        object.__setattr__(self, "bandwidth_bps", bandwidth)
        object.__setattr__(self, "utility", utility)
        object.__setattr__(self, "choice", choice)
        object.__setattr__(self, "services", services)
        # bisect on a Python list beats numpy.searchsorted on a scalar by ~8x (0.1 vs 0.9 us).
        object.__setattr__(self, "_bandwidths", bandwidth.tolist())

    def __len__(self) -> int:
        return len(self._bandwidths)

    @property
    def bandwidth_mbps(self) -> npt.NDArray[np.float64]:
        return self.bandwidth_bps / 1e6

    def best_within(self, budget_bps: float) -> int:
        """Index of the best point whose bandwidth fits the budget: <= budget * (1 + RTOL)."""
        if not budget_bps >= 0.0:
            raise ValueError(f"budget must be >= 0 bits/s, got {budget_bps}")
        return bisect_right(self._bandwidths, budget_limit(budget_bps)) - 1


def _frozen(values: npt.ArrayLike, dtype: type) -> npt.NDArray[Any]:
    array: npt.NDArray[Any] = np.array(values, dtype=dtype)
    array.setflags(write=False)
    return array


def check_curves(curves: Sequence[ServiceCurve]) -> None:
    """ValueError unless the curves are for unique services at one RTT: what a frontier and
    every allocation solver take."""
    services = [curve.service for curve in curves]
    if not services or len(set(services)) != len(services):
        raise ValueError("needs at least one curve and unique service names")
    if len({curve.rtt_s for curve in curves}) != 1:
        raise ValueError("all service curves must be for the same RTT")


SUMS_RTOL = 1e-9
"""How close a frontier point's bandwidth and utility must be to the sums of its steps."""


def sums_mismatch(frontier: ApplicationFrontier, curves: Sequence[ServiceCurve]) -> str | None:
    """None when every point chooses steps the curves have and its bandwidth and utility are
    the sums of those steps (in service order, within SUMS_RTOL); else what is wrong. The one
    check that a frontier belongs to its curves (allocation and bundles use it)."""
    if (frontier.choice.max(axis=0) >= [len(curve.steps) for curve in curves]).any():
        return "frontier chooses steps the curves do not have"
    for name, want in (("bandwidth_bps", frontier.bandwidth_bps), ("utility", frontier.utility)):
        got = np.zeros(len(frontier))
        for curve, column in zip(curves, frontier.choice.T, strict=True):
            got = got + np.array([getattr(step, name) for step in curve.steps])[column]
        if not np.allclose(got, want, rtol=SUMS_RTOL, atol=0.0):
            return f"frontier {name.split('_')[0]} is not the sum of the steps it chooses"
    return None


def application_frontier(curves: Sequence[ServiceCurve]) -> ApplicationFrontier:
    """Merge service staircases pairwise: Minkowski sum of step sets, then Pareto filter.

    The filter sorts by bandwidth (ties: higher utility first, then earlier combination) and
    keeps a point only if its utility beats the best of every cheaper point by more than the
    tolerance (`utility_threshold`), so the result is deterministic and each point is the
    cheapest way to its utility; gains below the tolerance (rounding of sums) are not points.
    Raises ValueError for no curves, duplicate services or curves from different RTTs.
    """
    check_curves(curves)
    services = tuple(curve.service for curve in curves)
    bandwidth = np.zeros(1)
    utility = np.zeros(1)
    choice = np.zeros((1, 0), dtype=np.intp)
    for curve in curves:
        step_bandwidth = np.array([step.bandwidth_bps for step in curve.steps])
        step_utility = np.array([step.utility for step in curve.steps])
        sum_bandwidth = (bandwidth[:, None] + step_bandwidth).ravel()
        sum_utility = (utility[:, None] + step_utility).ravel()
        order = np.lexsort((-sum_utility, sum_bandwidth))
        ranked_utility = sum_utility[order]
        keep = np.ones(len(order), dtype=bool)
        keep[1:] = ranked_utility[1:] > utility_threshold(
            np.maximum.accumulate(ranked_utility)[:-1]
        )
        kept = order[keep]
        prefix, step = np.divmod(kept, len(step_bandwidth))
        choice = np.column_stack((choice[prefix], step))
        bandwidth = sum_bandwidth[kept]
        utility = sum_utility[kept]
    return ApplicationFrontier(bandwidth, utility, choice, services, curves[0].rtt_s)
