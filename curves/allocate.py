"""Runtime bandwidth allocation (paper section 3.4): one step per service within a budget.

Every solver gives the same optimum: a lookup on a precompiled application frontier (the
vehicle's microsecond path, where a bundle stores one), the exact branch and bound
(`curves.knapsack`, numpy alone, milliseconds at any fleet size) and the paper's ILP in
PuLP/CBC or HiGHS (`curves.solvers`, imported only when one is asked for: the independent
references). All use the same rules, checked exactly in Python whatever a solver's tolerances:

- feasible: the total bandwidth is <= B, exactly (steps are whole bits/s, so the sum is exact:
  `curves.utility.MAX_SERVICES`);
- better: more utility by more than `curves.utility.UTILITY_TOL`; of the optima that differ
  by less, the cheapest is returned.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from curves.frontier import ApplicationFrontier, application_frontier, check_curves, sums_mismatch
from curves.knapsack import NODE_LIMIT, Knapsack, Solution
from curves.utility import ServiceCurve, UtilityStep, rtt_fits, same_rtt

SOLVERS = ("frontier", "bnb", "pulp", "highs")
"""Names `allocate` accepts: the frontier lookup, the branch and bound (`curves.knapsack`),
the paper's ILP in PuLP/CBC ("pulp") or HiGHS ("highs"; both in `curves.solvers`, imported only
when asked for)."""
AUTO = "auto"
"""`Bundle.allocate`'s default: the lookup where the bundle stores an exact frontier for the
RTT, the branch and bound elsewhere (`curves.bundle.Bundle.allocate`)."""


@dataclass(frozen=True)
class ServiceChoice:
    """The step a service runs: its configuration and the bandwidth b_c it is granted."""

    service: str
    config: str
    bandwidth_bps: float
    accuracy: float
    utility: float

    @property
    def bandwidth_mbps(self) -> float:
        return self.bandwidth_bps / 1e6


@dataclass(frozen=True)
class Allocation:
    """An answer for the car: one choice per service, for an available bandwidth and RTT.

    `utility` is the objective sum of f_s(U_s). `fallback` says why the on-vehicle
    allocation was returned instead of an optimum; `note` carries caveats from the caller
    (e.g. which RTT grid point was used). `bound` is set when the answer is not proven
    optimal: a proven upper bound on the optimum's utility (an approximate frontier's lookup,
    or a branch and bound that reached its work limit).
    """

    bandwidth_bps: float
    rtt_s: float
    solver: str
    utility: float
    services: tuple[ServiceChoice, ...]
    fallback: str | None = None
    note: str | None = None
    bound: float | None = None

    @property
    def bandwidth_mbps(self) -> float:
        return self.bandwidth_bps / 1e6

    @property
    def allocated_bps(self) -> float:
        """Total bandwidth granted to services (the sum of their b_c)."""
        return sum(choice.bandwidth_bps for choice in self.services)

    def to_dict(self) -> dict[str, object]:
        """The JSON shape of the allocate command; non-finite readings become null.

        `fallback`, `note` and `bound` appear only when set.
        """
        shape: dict[str, object] = {
            "bandwidth_mbps": _finite_or_none(self.bandwidth_mbps),
            "rtt_ms": _finite_or_none(self.rtt_s * 1e3),
            "solver": self.solver,
            "utility": self.utility,
            "services": [
                {
                    "service": choice.service,
                    "config": choice.config,
                    "bandwidth_mbps": choice.bandwidth_mbps,
                    "accuracy": choice.accuracy,
                }
                for choice in self.services
            ],
        }
        if self.fallback is not None:
            shape["fallback"] = self.fallback
        if self.note is not None:
            shape["note"] = self.note
        if self.bound is not None:
            shape["bound"] = self.bound
        return shape


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _choice(curve: ServiceCurve, step: UtilityStep) -> ServiceChoice:
    return ServiceChoice(
        curve.service, step.config, step.bandwidth_bps, step.accuracy, step.utility
    )


def choices(curves: Sequence[ServiceCurve], indices: Sequence[int]) -> tuple[ServiceChoice, ...]:
    """The records of a choice of one step per service (`indices` into each curve's steps)."""
    return tuple(_choice(curve, curve.steps[i]) for curve, i in zip(curves, indices, strict=True))


_Point = tuple[float, tuple[ServiceChoice, ...]]


class FrontierPoints:
    """A frontier's allocations materialised once, for the curves it was built from.

    Building six ServiceChoice records costs ~4 us, most of the lookup budget, so the owner of
    a frontier (`curves.bundle.Bundle`, one per grid RTT) builds this once and passes it to
    `allocate`. Construction checks that frontier and curves belong together: same services,
    same RTT, chosen steps that exist, and each point's bandwidth and utility equal to the sums
    of the steps it chooses. Raises ValueError otherwise.
    """

    __slots__ = ("_bandwidths", "_points", "curves", "frontier")

    def __init__(self, frontier: ApplicationFrontier, curves: Sequence[ServiceCurve]) -> None:
        curves = tuple(curves)
        check_curves(curves)
        if frontier.services != tuple(curve.service for curve in curves):
            raise ValueError("frontier and curves are for different services")
        if not same_rtt(frontier.rtt_s, curves[0].rtt_s):
            raise ValueError(
                f"frontier is for RTT {frontier.rtt_s * 1e3:g} ms, the curves for "
                f"{curves[0].rtt_s * 1e3:g} ms"
            )
        problem = sums_mismatch(frontier, curves)
        if problem is not None:
            raise ValueError(f"{problem} (built from other curves?)")
        per_step = [[_choice(curve, step) for step in curve.steps] for curve in curves]
        self.frontier = frontier
        self.curves = curves
        self._bandwidths = frontier.bandwidth_bps.tolist()
        self._points: list[_Point] = [
            (utility, tuple(step[i] for step, i in zip(per_step, row, strict=True)))
            for utility, row in zip(
                frontier.utility.tolist(), frontier.choice.tolist(), strict=True
            )
        ]

    def best(self, budget_bps: float) -> _Point:
        """(utility, choices) of the best point within a valid budget (>= 0, not NaN): the
        last with bandwidth <= budget, as ApplicationFrontier.best_within."""
        return self._points[bisect_right(self._bandwidths, budget_bps) - 1]

    def indices(self, budget_bps: float) -> list[int]:
        """The steps chosen by the best point within the budget (a branch and bound's first
        incumbent)."""
        return self.frontier.choice[self.frontier.best_within(budget_bps)].tolist()

    @property
    def on_vehicle(self) -> _Point:
        """Point 0: every service on its on-vehicle floor."""
        return self._points[0]


def as_float(value: object) -> float | None:
    """A network reading as a float, or None when it is not a number.

    One rule for the Python API (`allocate`, `Bundle.allocate`): real numbers (int, float,
    numpy scalars and 0-d arrays of numbers, Decimal, Fraction) convert; bool, strings, bytes,
    numpy arrays of other shapes or of strings and booleans (np.array('150'), np.array(True)),
    and anything whose conversion raises (Decimal('sNaN'), an int too large for a float, an
    object whose __float__ fails) are not numbers. Strings are never parsed: the CLI parses
    its own (curves.units). Never raises.
    """
    if isinstance(value, float):
        return value
    if isinstance(value, (bool, np.bool_, str, bytes, bytearray)):
        return None
    if isinstance(value, (np.ndarray, np.generic)) and (
        value.ndim != 0 or value.dtype.kind not in "iuf"
    ):
        return None
    try:
        return float(value)  # type: ignore[arg-type]
    except Exception:  # a reading is untrusted: whatever its __float__ raises, it is no number
        return None


def _reading_problem(what: str, value: float | None) -> str | None:
    if value is None:
        return f"{what} is not a number"
    if math.isnan(value):
        return f"{what} is NaN"
    if value < 0.0:
        return f"{what} is negative"
    if value == math.inf:
        return f"{what} is infinite"
    return None


def _on_vehicle(
    curves: Sequence[ServiceCurve],
    budget: float | None,
    rtt: float | None,
    solver: str,
    note: str | None,
    points: FrontierPoints | None,
) -> Allocation:
    """The fallback every service can run without the network, with the reason it was used."""
    reason = (
        _reading_problem("bandwidth", budget)
        or _reading_problem("RTT", rtt)
        or f"RTT {rtt * 1e3:g} ms exceeds the curves' {curves[0].rtt_s * 1e3:g} ms"  # type: ignore[operator]
    )
    if points is not None:
        utility, services = points.on_vehicle
    else:
        services = choices(curves, [0] * len(curves))
        utility = sum(choice.utility for choice in services)
    return Allocation(
        math.nan if budget is None else budget,
        math.nan if rtt is None else rtt,
        solver,
        utility,
        services,
        reason,
        note,
    )


def allocate(
    curves: Sequence[ServiceCurve],
    budget_bps: object,
    rtt_s: object,
    solver: str = "bnb",
    frontier: ApplicationFrontier | None = None,
    note: str | None = None,
    *,
    points: FrontierPoints | None = None,
    knapsack: Knapsack | None = None,
    incumbent: Sequence[int] | None = None,
    node_limit: int = NODE_LIMIT,
) -> Allocation:
    """Allocate a measured bandwidth at a measured RTT with curves built for an RTT >= it.

    Network readings are untrusted and never raise: a bandwidth or RTT that is not a number
    (`as_float`), NaN, negative or infinite (+inf bandwidth is treated as unknown, not
    unlimited), or an RTT above the curves' RTT (`curves.utility.rtt_fits`), gives the
    on-vehicle allocation with `fallback` saying why. "frontier" looks up on the precompiled
    `frontier`, or its `FrontierPoints` (the microsecond path, also for the fallback), building
    one without either; "bnb" (the default) solves exactly with the branch and bound, on the
    prepared `knapsack` for these curves if given, from the lookup on a given frontier (or
    `incumbent`, a choice within the budget), within `node_limit` partial choices (beyond it
    the answer carries its proven `bound`). Frontier and curves that do not belong together
    raise ValueError; an ILP that fails raises SolverError.
    """
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}: use one of {', '.join(SOLVERS)}")
    if not curves:
        raise ValueError("allocation needs at least one service curve")
    if points is not None:
        if frontier is not None and frontier is not points.frontier:
            raise ValueError("points were built for another frontier")
        if curves is not points.curves and tuple(curves) != points.curves:
            raise ValueError("points were built for other curves")
    elif frontier is not None:
        points = FrontierPoints(frontier, curves)  # checks that they belong together
    if knapsack is not None and curves is not knapsack.curves and tuple(curves) != knapsack.curves:
        raise ValueError("the knapsack was prepared for other curves")
    budget, rtt = as_float(budget_bps), as_float(rtt_s)
    if not (
        budget is not None
        and rtt is not None
        and 0.0 <= budget < math.inf
        and rtt >= 0.0
        and rtt_fits(rtt, curves[0].rtt_s)
    ):
        return _on_vehicle(curves, budget, rtt, solver, note, points)
    if solver == "frontier":
        if points is None:
            points = FrontierPoints(application_frontier(curves), curves)
        utility, services = points.best(budget)  # allocate_frontier, inline: the hot path
        return Allocation(budget, rtt, "frontier", utility, services, None, note)
    if solver == "bnb":
        knapsack = Knapsack(curves) if knapsack is None else knapsack
        if incumbent is None and points is not None:
            incumbent = points.indices(budget)  # an approximate lookup: a head start
        solution = knapsack.solve(budget, incumbent, node_limit)
        bound = None
        if not solution.proved:
            bound = solution.bound
            note = joined_notes(note, stopped_note(solution, node_limit))
        services = choices(curves, solution.indices)
        return Allocation(budget, rtt, "bnb", solution.utility, services, None, note, bound)
    from curves.solvers import allocate_ilp  # PuLP and scipy.optimize: only for an ILP

    return allocate_ilp(curves, budget, solver, rtt_s=rtt, note=note)


def stopped_note(solution: Solution, node_limit: int) -> str:
    """What an allocation says when the branch and bound reached its work limit."""
    return (
        f"branch and bound reached its work limit of {node_limit:,} partial choices: within "
        f"{solution.bound - solution.utility:.3g} utility of the optimum"
    )


def joined_notes(note: str | None, more: str | None) -> str | None:
    """Notes in the order they were added, "; "-separated."""
    return more if note is None else note if more is None else f"{note}; {more}"
