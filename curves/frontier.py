"""The application-level utility curve, eq. (application-utility), as a Pareto frontier that
is exact or provably within an absolute epsilon of it.

Every choice of one step per service gives a point (sum of b_s, sum of f_s(U_s)); the
frontier keeps the points no other point beats with less or equal bandwidth, where "beats"
means by more than the tolerance rule (`curves.utility.utility_threshold`: a gain of rounding
noise buys nothing). Allocating a budget B is then a lookup of the last frontier point within
B, instead of solving the ILP.

Exact frontiers grow about K^1.8 in the number of services on real tables and 2^K in the worst
case, so a frontier may be approximate. The frontier is built by M merges, one per service with
more than its floor (a service with one step adds a constant); with epsilon > 0 each merge
keeps, of the points whose utility falls in one epsilon/M-wide bucket, only the cheapest. A
dropped point's bucket-mate costs no more and is worth less than epsilon/M below it, and the
losses of the M merges add, so the lookup's utility is within epsilon of the optimum at every
budget (`curves.utility.allowance`). A frontier that would exceed `max_points` at any merge is
rebuilt with the epsilon that guarantees the cap (M * utility span / (max_points - 1), at most
max_points buckets per merge) and marked `capped`.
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

DEFAULT_MAX_POINTS = 4096
"""Default cap on frontier points per RTT (the six-service reference has at most ~300)."""


@dataclass(frozen=True, eq=False)
class ApplicationFrontier:
    """U_app at one RTT (`rtt_s`, the RTT of the curves it was built from): bandwidth and
    utility strictly increasing from bandwidth 0 (an exact frontier's utility by more than the
    tolerance, `curves.utility.utility_threshold`, at every point).

    `epsilon` is the absolute utility the lookup may lie below the optimum (0: exact, see the
    module docstring); `capped` says the frontier hit the cap and `epsilon` is the one that
    made it fit.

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
    capped: bool = False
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


def _merge(
    curves: Sequence[ServiceCurve], epsilon: float, max_points: int | None
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.intp]] | None:
    """The frontier's arrays (see application_frontier), or None once a merge exceeds the cap.

    A one-step curve (the floor alone: every cloud configuration infeasible at this RTT) adds
    a constant, so those are summed first and only the others are merged (`_merges` of them).
    """
    merged = [k for k, curve in enumerate(curves) if len(curve.steps) > 1]
    width = epsilon / _merges(curves)
    bandwidth = np.zeros(1)
    utility = np.array([sum(curve.steps[0].utility for curve in curves if len(curve.steps) == 1)])
    links = []  # per merge, each point's (step, prefix point): the choice, read back at the end
    for k in merged:
        step_bandwidth = np.array([step.bandwidth_bps for step in curves[k].steps])
        step_utility = np.array([step.utility for step in curves[k].steps])
        # Step-major: one increasing run per step, which the stable sort (timsort) merges.
        sum_bandwidth = (step_bandwidth[:, None] + bandwidth).ravel()
        sum_utility = (step_utility[:, None] + utility).ravel()
        order = np.argsort(sum_bandwidth, kind="stable")
        ranked_utility = sum_utility[order]
        pareto = np.ones(len(order), dtype=bool)  # beats every cheaper point, exactly
        pareto[1:] = ranked_utility[1:] > np.maximum.accumulate(ranked_utility)[:-1]
        kept = order[pareto]
        # Of kept points at one bandwidth the last is the most useful: drop the others.
        same = sum_bandwidth[kept[1:]] == sum_bandwidth[kept[:-1]]
        if same.any():
            kept = kept[np.append(~same, True)]
        thin = _thin_buckets(sum_utility[kept], width) if width > 0.0 else None
        kept = kept[_thin_exact(sum_utility[kept]) if thin is None else thin]
        if max_points is not None and len(kept) > max_points:
            return None
        links.append(np.divmod(kept, len(bandwidth)))
        bandwidth = sum_bandwidth[kept]
        utility = sum_utility[kept]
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


def cap_epsilon(curves: Sequence[ServiceCurve], max_points: int) -> float:
    """The epsilon that keeps every merge within `max_points` points: the merges (`_merges`)
    times the sum over services of top minus floor utility, over max_points - 1, a little more
    for rounding."""
    span = sum(curve.steps[-1].utility - curve.steps[0].utility for curve in curves)
    return _merges(curves) * span / (max_points - 1) * (1.0 + 1e-9)


def application_frontier(
    curves: Sequence[ServiceCurve], epsilon: float = 0.0, max_points: int | None = None
) -> ApplicationFrontier:
    """Merge service staircases pairwise: Minkowski sum of step sets, then Pareto filter.

    The filter sorts by bandwidth (ties: higher utility first, then earlier combination) and
    keeps the points that beat every cheaper one; then, exact (epsilon 0), those that beat the
    last kept point by more than the tolerance (`utility_threshold`), so each point is the
    cheapest way to its utility and gains of rounding noise are no points; approximate, the
    cheapest of each epsilon/M-wide utility bucket (see the module docstring). With
    `max_points` (>= 2), a frontier that would exceed it at any merge is rebuilt with
    `cap_epsilon` and marked capped. Deterministic. Raises ValueError for no curves, duplicate
    services, curves from different RTTs, a negative epsilon or a cap below 2.
    """
    check_curves(curves)
    if not (math.isfinite(epsilon) and epsilon >= 0.0):
        raise ValueError(f"frontier epsilon must be finite and >= 0, got {epsilon}")
    if max_points is not None and max_points < 2:
        raise ValueError(f"a frontier cap must be at least 2 points, got {max_points}")
    services = tuple(curve.service for curve in curves)
    arrays = _merge(curves, epsilon, max_points)
    capped = arrays is None
    if arrays is None:
        assert max_points is not None  # only a cap gives up
        epsilon = max(epsilon, cap_epsilon(curves, max_points))
        arrays = _merge(curves, epsilon, None)
    assert arrays is not None  # without a cap every merge completes
    bandwidth, utility, choice = arrays
    return ApplicationFrontier(
        bandwidth, utility, choice, services, curves[0].rtt_s, epsilon, capped
    )
