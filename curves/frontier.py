"""The application-level utility curve, eq. (application-utility), as a Pareto frontier that
is exact or provably within an absolute epsilon of it.

Every choice of one step per service gives a point (sum of b_s, sum of f_s(U_s)); the
frontier keeps the points no other point beats with less or equal bandwidth, where "beats"
means by more than the tolerance rule (`curves.utility.utility_threshold`: a gain of rounding
noise buys nothing). Allocating a budget B is then a lookup of the last frontier point within
B, instead of solving the ILP.

Exact frontiers grow about K^1.8 in the number of services on real tables and 2^K in the worst
case, so a bundle stores one only where it stays small (`small_frontier`); elsewhere the
vehicle solves the allocation exactly at query time (`curves.knapsack`). The frontier is built
by M merges, one per service with more than its floor (a service with one step adds a
constant); with epsilon > 0 each merge keeps, of the points whose utility falls in one
epsilon/M-wide bucket, only the cheapest. A dropped point's bucket-mate costs no more and is
worth less than epsilon/M below it, and the losses of the M merges add, so the lookup's utility
is within epsilon of the optimum at every budget (`curves.utility.allowance`).
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from curves.utility import MAX_SERVICES, ServiceCurve, utility_threshold

DEFAULT_MAX_POINTS = 1024
"""Default cap on a stored frontier's points per RTT: the six-service reference has at most
~300, so its lookups stay precompiled; 24 services have ~2,800 and 48 ~6,600, which the exact
branch and bound answers in milliseconds without storing them (benchmarks/test_bench_scale.py)."""


@dataclass(frozen=True, eq=False)
class ApplicationFrontier:
    """U_app at one RTT (`rtt_s`, the RTT of the curves it was built from): bandwidth and
    utility strictly increasing from bandwidth 0 (an exact frontier's utility by more than the
    tolerance, `curves.utility.utility_threshold`, at every point).

    `epsilon` is the absolute utility the lookup may lie below the optimum (0: exact, see the
    module docstring).

    `choice[i, k]` indexes the step of service `services[k]` chosen at point i (into that
    service curve's `steps`), so point 0 is the all-on-vehicle allocation. The arrays are
    read-only copies; equality is identity (arrays have no single truth value).
    """

    bandwidth_bps: npt.NDArray[np.float64]
    utility: npt.NDArray[np.float64]
    choice: npt.NDArray[np.intp]
    services: tuple[str, ...]
    rtt_s: float
    epsilon: float = 0.0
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
        if not (math.isfinite(self.epsilon) and self.epsilon >= 0.0):
            raise ValueError(f"frontier epsilon must be finite and >= 0, got {self.epsilon}")
        if (np.diff(utility) <= 0.0).any():
            raise ValueError("frontier utility must be strictly increasing")
        if self.epsilon == 0.0 and (utility[1:] <= utility_threshold(utility[:-1])).any():
            raise ValueError("exact frontier utility must increase by more than the tolerance")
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
        """Index of the best point whose bandwidth fits the budget: <= budget, exactly."""
        if not budget_bps >= 0.0:
            raise ValueError(f"budget must be >= 0 bits/s, got {budget_bps}")
        return bisect_right(self._bandwidths, budget_bps) - 1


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
    if len(services) > MAX_SERVICES:
        raise ValueError(f"at most {MAX_SERVICES} services sum exactly, got {len(services)}")
    if len({curve.rtt_s for curve in curves}) != 1:
        raise ValueError("all service curves must be for the same RTT")


SUMS_RTOL = 1e-9
"""How close a frontier point's utility must be to the sum of its steps' (its bandwidth, a sum
of whole bits/s, must be the sum exactly)."""


def sums_mismatch(frontier: ApplicationFrontier, curves: Sequence[ServiceCurve]) -> str | None:
    """None when every point chooses steps the curves have, its bandwidth is the sum of those
    steps' and its utility too (within SUMS_RTOL); else what is wrong. The one check that a
    frontier belongs to its curves (allocation and bundles use it)."""
    if (frontier.choice.max(axis=0) >= [len(curve.steps) for curve in curves]).any():
        return "frontier chooses steps the curves do not have"
    for name, want, rtol in (
        ("bandwidth_bps", frontier.bandwidth_bps, 0.0),
        ("utility", frontier.utility, SUMS_RTOL),
    ):
        got = np.zeros(len(frontier))
        for curve, column in zip(curves, frontier.choice.T, strict=True):
            got = got + np.array([getattr(step, name) for step in curve.steps])[column]
        if not np.allclose(got, want, rtol=rtol, atol=0.0):
            return f"frontier {name.split('_')[0]} is not the sum of the steps it chooses"
    return None


def _thin_exact(utility: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]:
    """Of strictly increasing utilities, keep each that beats the last kept one by more than
    the tolerance (`utility_threshold`): a chain of gains each below it adds up to a point.
    Loops only over the places where a gain is below the tolerance (rounding noise: rare)."""
    n = len(utility)
    keep = np.ones(n, dtype=bool)
    threshold = utility_threshold(utility)
    small = np.flatnonzero(utility[1:] <= threshold[:-1]) + 1  # gain over the previous point
    last, i = 0, 1
    while i < n:
        at = int(np.searchsorted(small, i))
        if at == len(small):
            break
        p = int(small[at])  # points i .. p - 1 are kept, each beats its predecessor
        last = p - 1
        nxt = int(np.searchsorted(utility, threshold[last], side="right"))
        keep[p:nxt] = False
        last, i = nxt, nxt + 1
    return keep


def _thin_buckets(utility: npt.NDArray[np.float64], width: float) -> npt.NDArray[np.bool_]:
    """Of strictly increasing utilities (by increasing cost), keep the first, the cheapest, of
    each `width`-wide bucket: a dropped point is worth less than `width` above a kept one that
    costs no more."""
    bucket = np.floor((utility - utility[0]) / width)
    keep = np.ones(len(utility), dtype=bool)
    keep[1:] = bucket[1:] != bucket[:-1]
    return keep


Admit = Callable[[npt.NDArray[np.float64], npt.NDArray[np.float64]], npt.NDArray[np.bool_]]
"""Which candidate sums (bandwidth, utility) a `pareto_sum` may keep."""


def pareto_sum(
    bandwidth: npt.NDArray[np.float64],
    utility: npt.NDArray[np.float64],
    step_bandwidth: npt.NDArray[np.float64],
    step_utility: npt.NDArray[np.float64],
    admit: Admit | None = None,
) -> tuple[
    npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.intp], npt.NDArray[np.intp]
]:
    """One merge: every point of a Pareto set (bandwidth increasing) plus every step of one
    staircase, of those sums the ones `admit` lets through, filtered exactly: sorted by
    bandwidth (ties: higher utility first, then earlier combination), the points that beat
    every cheaper one, and of those at one bandwidth the most useful. Returns their bandwidth,
    utility and (step, prefix point) indices, by increasing bandwidth: the frontier's merge and
    the branch and bound's (`curves.knapsack`)."""
    # Step-major: one increasing run per step, which the stable sort (timsort) merges.
    sum_bandwidth = (step_bandwidth[:, None] + bandwidth).ravel()
    sum_utility = (step_utility[:, None] + utility).ravel()
    if admit is None:
        order = np.argsort(sum_bandwidth, kind="stable")
    else:
        candidates = np.flatnonzero(admit(sum_bandwidth, sum_utility))
        order = candidates[np.argsort(sum_bandwidth[candidates], kind="stable")]
    ranked_utility = sum_utility[order]
    pareto = np.ones(len(order), dtype=bool)  # beats every cheaper point, exactly
    pareto[1:] = ranked_utility[1:] > np.maximum.accumulate(ranked_utility)[:-1]
    kept = order[pareto]
    # Of kept points at one bandwidth the last is the most useful: drop the others.
    same = sum_bandwidth[kept[1:]] == sum_bandwidth[kept[:-1]]
    if same.any():
        kept = kept[np.append(~same, True)]
    step, prefix = np.divmod(kept, len(bandwidth))
    return sum_bandwidth[kept], sum_utility[kept], step, prefix


def _merge(
    curves: Sequence[ServiceCurve], epsilon: float, max_points: int | None
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.intp]] | None:
    """The frontier's arrays (see application_frontier), or None once a merge exceeds
    `max_points`.

    A one-step curve (the floor alone: every cloud configuration infeasible at this RTT) adds
    a constant, so those are summed first and only the others are merged (`_merges` of them).
    """
    merged = [k for k, curve in enumerate(curves) if len(curve.steps) > 1]
    width = epsilon / _merges(curves)
    bandwidth = np.zeros(1)
    utility = np.array([sum(curve.steps[0].utility for curve in curves if len(curve.steps) == 1)])
    links = []  # per merge, each point's (step, prefix point): the choice, read back at the end
    for k in merged:
        bandwidth, utility, step, prefix = pareto_sum(
            bandwidth,
            utility,
            np.array([step.bandwidth_bps for step in curves[k].steps]),
            np.array([step.utility for step in curves[k].steps]),
        )
        thin = _thin_buckets(utility, width) if width > 0.0 else _thin_exact(utility)
        if max_points is not None and thin.sum() > max_points:
            return None
        links.append((step[thin], prefix[thin]))
        bandwidth, utility = bandwidth[thin], utility[thin]
    choice = np.zeros((len(bandwidth), len(curves)), dtype=np.intp)
    point = np.arange(len(bandwidth))
    for k, (step, prefix) in zip(reversed(merged), reversed(links), strict=True):
        choice[:, k] = step[point]
        point = prefix[point]
    return bandwidth, utility, choice


def _merges(curves: Sequence[ServiceCurve]) -> int:
    """How many merges can lose utility to thinning (at least 1): the curves of two or more
    steps, over which an epsilon is shared."""
    return max(1, sum(len(curve.steps) > 1 for curve in curves))


def _checked(curves: Sequence[ServiceCurve], epsilon: float) -> None:
    check_curves(curves)
    if not (math.isfinite(epsilon) and epsilon >= 0.0):
        raise ValueError(f"frontier epsilon must be finite and >= 0, got {epsilon}")


def _frontier(
    curves: Sequence[ServiceCurve],
    epsilon: float,
    arrays: tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.intp]],
) -> ApplicationFrontier:
    bandwidth, utility, choice = arrays
    services = tuple(curve.service for curve in curves)
    return ApplicationFrontier(bandwidth, utility, choice, services, curves[0].rtt_s, epsilon)


def application_frontier(
    curves: Sequence[ServiceCurve], epsilon: float = 0.0
) -> ApplicationFrontier:
    """Merge service staircases pairwise: Minkowski sum of step sets, then Pareto filter
    (`pareto_sum`); then, exact (epsilon 0), the points that beat the last kept point by more
    than the tolerance (`utility_threshold`), so each point is the cheapest way to its utility
    and gains of rounding noise are no points; approximate, the cheapest of each
    epsilon/M-wide utility bucket (see the module docstring). Deterministic. Raises ValueError
    for no curves, duplicate services, curves from different RTTs or a negative epsilon.
    """
    _checked(curves, epsilon)
    arrays = _merge(curves, epsilon, None)
    assert arrays is not None  # without a cap every merge completes
    return _frontier(curves, epsilon, arrays)


def small_frontier(
    curves: Sequence[ServiceCurve], epsilon: float, max_points: int
) -> ApplicationFrontier | None:
    """The `application_frontier`, or None as soon as a merge keeps more than `max_points`
    (>= 2) points: what a bundle stores at an RTT, where the lookup stays small."""
    _checked(curves, epsilon)
    if max_points < 2:
        raise ValueError(f"a frontier cap must be at least 2 points, got {max_points}")
    arrays = _merge(curves, epsilon, max_points)
    return None if arrays is None else _frontier(curves, epsilon, arrays)
