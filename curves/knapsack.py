"""The allocation ILP (paper section 3.4) solved exactly at query time, in numpy alone: a
multiple-choice knapsack over one RTT's service staircases (one step per service, total
bandwidth <= B, most utility).

Branch and bound over partial choices, one service at a time. A partial choice is pruned when it
goes over the budget, when another costs no more and is worth at least as much (dominance:
the survivors are a Pareto set, `curves.frontier.pareto_sum`), or when its bound, its utility
plus the LP relaxation of the services not yet chosen, cannot reach the best complete choice
found so far (the incumbent). On each staircase's upper convex hull the relaxation is solved
greedily by incremental efficiency (Sinha and Zoltners' bound), so the bound of every partial
choice is one interpolation in a table built once per RTT. The services are split into two
halves searched apart and joined by a sorted lookup (meet in the middle), so instances the LP
bound cannot prune (subset-sum-like, every step as efficient as any other) cost 2^(K/2)
partial choices, not 2^K.

The first incumbent is the greedy answer (hull segments by efficiency while they fit), or a
caller's (an approximate frontier's lookup); every partial choice completed with the floors of
the other services is a candidate too. Work is counted in partial choices generated, never in
seconds: where `node_limit` is reached, the answer is the best found, with the largest bound of
the partial choices still open as a proven bound on the optimum. Otherwise the answer is
optimal by the package's tolerance rule (`curves.utility.UTILITY_TOL`): the cheapest of the
choices within the tolerance of the optimum.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from curves.frontier import check_curves, pareto_sum
from curves.utility import UTILITY_TOL, ServiceCurve

Floats = npt.NDArray[np.float64]
Indices = npt.NDArray[np.intp]

NODE_LIMIT = 200_000
"""Partial choices one solve may generate. 48 jittered camera services take at most a few
tens of thousands; the subset-sum-like worst case reaches it at about K = 34 (2 x 2^17)."""

_COMPLETED = 4
"""Open partial choices (those of the largest bound) completed greedily for the answer when
the work limit is reached."""

_PRUNE_MARGIN = 4 * UTILITY_TOL
"""A partial choice is kept while its bound is within this (relative) of the incumbent: ties
within the tolerance rule must survive to be compared on bandwidth, and the bound's own
rounding (a few ulps) must never prune the optimum."""


@dataclass(frozen=True)
class Solution:
    """One step per service (`indices`, in the curves' order) and what is proven of it.

    `proved`: optimal by the tolerance rule. Otherwise `bound` is a proven upper bound on the
    optimum's utility (the answer lies at most `bound - utility` below it). `nodes` counts the
    partial choices generated: the work, as the node limit counts it.
    """

    indices: tuple[int, ...]
    utility: float
    bandwidth_bps: float
    bound: float
    proved: bool
    nodes: int


def upper_hull(b: Sequence[float], u: Sequence[float]) -> list[int]:
    """Indices of the steps on the upper convex hull of a staircase (bandwidth b and utility u
    strictly increasing from step 0): the vertices of the LP relaxation's concave curve."""
    hull = [0]
    for j in range(1, len(b)):
        while len(hull) >= 2:
            a, mid = hull[-2], hull[-1]
            # mid is not a vertex when it lies on or below the chord from a to j
            if (u[mid] - u[a]) * (b[j] - b[a]) <= (u[j] - u[a]) * (b[mid] - b[a]):
                hull.pop()
            else:
                break
        hull.append(j)
    return hull


@dataclass(frozen=True)
class _Relaxation:
    """The LP relaxation of a set of services as a concave piecewise-linear function of the
    budget: hull segments in decreasing efficiency, cumulated (gain over their floors)."""

    bandwidth: Floats
    gain: Floats

    def __call__(self, room: Floats) -> Floats:
        return np.interp(room, self.bandwidth, self.gain)


class Knapsack:
    """One RTT's staircases prepared for exact allocation at any budget: step arrays, hulls,
    the relaxation tables and the split, built once (the caller caches one per RTT)."""

    __slots__ = (
        "_bandwidth",
        "_gain",
        "_groups",
        "_hulls",
        "_root",
        "_segments",
        "_tables",
        "_units",
        "curves",
    )

    def __init__(self, curves: Sequence[ServiceCurve]) -> None:
        check_curves(curves)
        self.curves = tuple(curves)
        bandwidths = [[s.bandwidth_bps for s in c.steps] for c in self.curves]
        utilities = [[s.utility for s in c.steps] for c in self.curves]
        self._bandwidth = [np.array(b) for b in bandwidths]
        self._gain = [np.array(u) - u[0] for u in utilities]
        self._hulls = [upper_hull(b, u) for b, u in zip(bandwidths, utilities, strict=True)]
        service: list[int] = []
        segment: list[int] = []
        width: list[float] = []
        rise: list[float] = []
        for k, (hull, b, u) in enumerate(zip(self._hulls, bandwidths, utilities, strict=True)):
            for j, (lo, hi) in enumerate(itertools.pairwise(hull)):
                service.append(k)
                segment.append(j)
                width.append(b[hi] - b[lo])
                rise.append(u[hi] - u[lo])
        widths, rises = np.array(width, dtype=np.float64), np.array(rise, dtype=np.float64)
        # By decreasing efficiency (a service's own segments strictly decrease: hull order),
        # larger first among equals, so the greedy packs like first-fit decreasing.
        order = np.lexsort((np.array(segment), np.array(service), -widths, -rises / widths))
        self._segments = (np.array(service, dtype=np.intp)[order], widths[order], rises[order])
        active = [k for k, b in enumerate(bandwidths) if len(b) > 1]
        self._groups = _halves(active, [len(bandwidths[k]) for k in active])
        self._units = [self._paired(group) for group in self._groups]
        # tables[g][d]: the relaxation of the services not yet chosen once group g has chosen
        # its first d units: those of rank >= d, the other group's ranked past them all.
        self._tables = []
        for units in self._units:
            rank = np.full(len(self.curves), len(units), dtype=np.intp)
            for d, unit in enumerate(units):
                rank[list(unit.services)] = d
            of_segment = rank[self._segments[0]]
            self._tables.append([self._relaxation(of_segment >= d) for d in range(len(units) + 1)])
        self._root = self._tables[0][0]

    def _paired(self, group: Sequence[int]) -> list[_Unit]:
        """The group's services two at a time as one staircase each: the exact Pareto set of
        their sums (`pareto_sum`), so a solve merges half as often (numpy's cost per merge is
        mostly per call at these sizes)."""
        units = []
        for start in range(0, len(group), 2):
            pair = tuple(group[start : start + 2])
            first = pair[0]
            if len(pair) == 1:
                m = len(self._bandwidth[first])
                units.append(
                    _Unit(pair, self._bandwidth[first], self._gain[first], np.arange(m)[:, None])
                )
                continue
            second = pair[1]
            bandwidth, gain, step, prefix = pareto_sum(
                self._bandwidth[first],
                self._gain[first],
                self._bandwidth[second],
                self._gain[second],
            )
            units.append(_Unit(pair, bandwidth, gain, np.column_stack([prefix, step])))
        return units

    def _relaxation(self, mask: npt.NDArray[np.bool_]) -> _Relaxation:
        _, width, rise = self._segments
        return _Relaxation(
            np.concatenate(([0.0], np.cumsum(width[mask]))),
            np.concatenate(([0.0], np.cumsum(rise[mask]))),
        )

    def _totals(self, indices: Sequence[int]) -> tuple[float, float]:
        """(bandwidth, utility) of a choice, summed in service order as every solver sums."""
        steps = [c.steps[i] for c, i in zip(self.curves, indices, strict=True)]
        return sum(s.bandwidth_bps for s in steps), sum(s.utility for s in steps)

    def relaxation_bound(self, budget_bps: float) -> float:
        """The LP relaxation's optimum: an upper bound on any choice's utility within B."""
        floors = sum(c.steps[0].utility for c in self.curves)
        return floors + float(self._root(np.array([budget_bps]))[0])

    def greedy(self, budget_bps: float, fixed: Mapping[int, int] | None = None) -> list[int]:
        """Hull segments by decreasing efficiency, each taken while it fits; a service whose
        next segment does not fit stays where it is (the LP's integer part, then more).
        Services in `fixed` keep their step, which counts against the budget."""
        fixed = fixed or {}
        service, width, _ = self._segments
        position = [0] * len(self.curves)
        blocked = [k in fixed for k in range(len(self.curves))]
        used = float(sum(self._bandwidth[k][i] for k, i in fixed.items()))
        for k, w in zip(service.tolist(), width.tolist(), strict=True):
            if blocked[k]:
                continue
            if used + w <= budget_bps:
                used += w
                position[k] += 1
            else:
                blocked[k] = True
        return [
            fixed.get(k, hull[p])
            for k, (hull, p) in enumerate(zip(self._hulls, position, strict=True))
        ]

    def solve(
        self,
        budget_bps: float,
        incumbent: Sequence[int] | None = None,
        node_limit: int = NODE_LIMIT,
    ) -> Solution:
        """The best choice within `budget_bps` (finite, >= 0): proved optimal, or the best
        found within `node_limit` partial choices with a proven bound (module docstring).
        `incumbent`, a choice within the budget (e.g. a lookup's), seeds the search."""
        if not (0.0 <= budget_bps < math.inf):
            raise ValueError(f"budget must be finite and >= 0 bits/s, got {budget_bps}")
        search = _Search(self, budget_bps, node_limit)
        for choice in (self.greedy(budget_bps), incumbent):
            if choice is not None:
                search.offer_choice(list(choice))
        left = search.half(0)
        if left is None:
            return search.stopped()
        right = search.half(1) if len(left.gain) else _Half(np.zeros(0), np.zeros(0), [])
        if right is None:
            return search.stopped()
        return search.join(left, right)


def _halves(services: Sequence[int], sizes: Sequence[int]) -> tuple[list[int], list[int]]:
    """Two groups of services whose products of step counts are as even as greedy makes them
    (largest first): the meet in the middle's split."""
    groups: tuple[list[int], list[int]] = ([], [])
    weight = [0.0, 0.0]
    for k, m in sorted(zip(services, sizes, strict=True), key=lambda p: (-p[1], p[0])):
        g = 0 if weight[0] <= weight[1] else 1
        groups[g].append(k)
        weight[g] += math.log(m)
    return groups


@dataclass(frozen=True)
class _Unit:
    """Services searched as one (`Knapsack._paired`): the Pareto set of their sums, point j
    choosing step choice[j, i] of services[i]."""

    services: tuple[int, ...]
    bandwidth: Floats
    gain: Floats
    choice: Indices


@dataclass
class _Half:
    """A group's surviving partial choices (Pareto set: bandwidth and gain increasing) and the
    links that spell each one out."""

    bandwidth: Floats
    gain: Floats
    links: list[tuple[Indices, Indices]]


class _Search:
    """One solve's state: the budget, the incumbent, the work done."""

    def __init__(self, knapsack: Knapsack, budget: float, node_limit: int) -> None:
        self.k = knapsack
        self.budget = budget
        self.node_limit = node_limit
        self.nodes = 0
        self.floors = sum(c.steps[0].utility for c in knapsack.curves)
        self.best_gain = -math.inf
        self.best: list[int] = [0] * len(knapsack.curves)
        self.open_bound = -math.inf  # the largest bound of partial choices left open
        root = knapsack.relaxation_bound(budget)
        self.margin = _PRUNE_MARGIN * max(1.0, abs(root), abs(self.floors))

    def offer_choice(self, choice: list[int]) -> None:
        bandwidth, _ = self.k._totals(choice)
        gain = sum(float(g[i]) for g, i in zip(self.k._gain, choice, strict=True))
        if bandwidth <= self.budget and gain > self.best_gain:
            self.best_gain, self.best = gain, choice

    def _spell(self, g: int, links: Sequence[tuple[Indices, Indices]], i: int) -> dict[int, int]:
        """The steps of group g's services chosen by state i after len(links) merges."""
        steps = {}
        units = self.k._units[g][: len(links)]
        for unit, (point, prefix) in zip(reversed(units), reversed(links), strict=True):
            for service, step in zip(unit.services, unit.choice[point[i]].tolist(), strict=True):
                steps[service] = step
            i = int(prefix[i])
        return steps

    def half(self, g: int) -> _Half | None:
        """Group g's partial choices that can still beat the incumbent; None at the node
        limit (with `open_bound` set)."""
        units, tables = self.k._units[g], self.k._tables[g]
        bandwidth, gain = np.zeros(1), np.zeros(1)
        links: list[tuple[Indices, Indices]] = []
        for d, unit in enumerate(units):
            steps = int(np.searchsorted(unit.bandwidth, self.budget, side="right"))
            if self.nodes + len(bandwidth) * steps > self.node_limit:
                open_ = gain + tables[d](self.budget - bandwidth)
                self.open_bound = max(self.open_bound, float(open_.max()))
                # The answer: the most promising open choices, completed greedily.
                top = np.argpartition(-open_, min(_COMPLETED, len(open_)) - 1)[:_COMPLETED]
                for i in top[np.argsort(-open_[top])].tolist():
                    self.offer_choice(self.k.greedy(self.budget, self._spell(g, links, i)))
                return None
            self.nodes += len(bandwidth) * steps
            rest = tables[d + 1]
            threshold = self.best_gain - self.margin

            def admit(
                total: Floats, worth: Floats, rest: _Relaxation = rest, bar: float = threshold
            ) -> npt.NDArray[np.bool_]:
                room = self.budget - total
                return (room >= 0.0) & (worth + rest(room) >= bar)

            bandwidth, gain, point, prefix = pareto_sum(
                bandwidth, gain, unit.bandwidth[:steps], unit.gain[:steps], admit
            )
            links.append((point, prefix))
            if not len(gain):  # nothing here can beat the incumbent
                break
            if gain[-1] > self.best_gain:  # the most useful, completed with the others' floors
                self.best_gain = float(gain[-1])
                self.best = [0] * len(self.k.curves)
                for service, step in self._spell(g, links, len(gain) - 1).items():
                    self.best[service] = step
        return _Half(bandwidth, gain, links)

    def stopped(self) -> Solution:
        bandwidth, utility = self.k._totals(self.best)
        bound = self.floors + max(self.open_bound, self.best_gain)
        return Solution(
            tuple(self.best), utility, bandwidth, max(bound, utility), False, self.nodes
        )

    def join(self, left: _Half, right: _Half) -> Solution:
        """The best pair of a left and a right partial choice within the budget (or the
        incumbent), then the cheapest pair within the tolerance of it."""
        self.nodes += len(left.gain) + len(right.gain)
        choice, cost = self.best, self.k._totals(self.best)[0]
        fit = np.searchsorted(right.bandwidth, self.budget - left.bandwidth, side="right") - 1
        paired = np.flatnonzero(fit >= 0) if len(right.gain) else np.zeros(0, np.intp)
        pair_gain = left.gain[paired] + right.gain[fit[paired]]
        best_gain = max(self.best_gain, float(pair_gain.max(initial=-math.inf)))
        target = best_gain - UTILITY_TOL * max(1.0, abs(self.floors + best_gain))
        if self.best_gain < target:
            choice, cost = [], math.inf  # a pair beats the incumbent
        # Per left choice, the cheapest right one that reaches the target (right gains rise
        # with bandwidth), if it fits.
        first = np.searchsorted(right.gain, target - left.gain[paired], side="left")
        near = first <= fit[paired]
        if near.any():
            total = left.bandwidth[paired[near]] + right.bandwidth[first[near]]
            at = int(np.argmin(total))
            if total[at] < cost:
                choice = self._pair(left, right, int(paired[near][at]), int(first[near][at]))
        if not choice:  # rounding at the tolerance's edge: the best pair itself
            at = int(np.argmax(pair_gain))
            choice = self._pair(left, right, int(paired[at]), int(fit[paired[at]]))
        bandwidth, utility = self.k._totals(choice)
        return Solution(tuple(choice), utility, bandwidth, utility, True, self.nodes)

    def _pair(self, left: _Half, right: _Half, i: int, j: int) -> list[int]:
        choice = [0] * len(self.k.curves)
        for g, half, state in ((0, left, i), (1, right, j)):
            for service, step in self._spell(g, half.links, state).items():
                choice[service] = step
        return choice
