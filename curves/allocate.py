"""Runtime bandwidth allocation (paper section 3.4): one step per service within a budget.

Three solvers give the same optimum: a lookup on the precompiled application frontier (the
vehicle's microsecond path), the paper's ILP in PuLP with CBC or HiGHS, and brute force for
tests. All use the same rules, checked exactly in Python whatever a solver's tolerances:

- feasible: the total bandwidth, summed in service order, is <= `budget_limit(B)`
  (B * (1 + RTOL));
- better: more utility by more than `curves.utility.UTILITY_TOL`; of the optima that differ
  by less, the cheapest is returned.
"""

from __future__ import annotations

import contextlib
import ctypes
import itertools
import math
import os
import sys
import threading
from bisect import bisect_right
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction

import numpy as np
import pulp

from curves.frontier import ApplicationFrontier, application_frontier
from curves.utility import (
    RTOL,
    UTILITY_TOL,
    ServiceCurve,
    UtilityStep,
    budget_limit,
    rtt_fits,
    same_rtt,
    utility_threshold,
)

SOLVERS = ("frontier", "pulp", "highs")
"""Names `allocate` accepts; "pulp" is the paper's PuLP/CBC, "highs" the same ILP in HiGHS."""

ILP_TIME_LIMIT_S = 2.0
"""Wall-clock limit of one ILP solve; a solve that stops on it is a SolverError."""
ILP_UNIT = 1e-10
"""HiGHS's bandwidth row counts whole units of this fraction of the budget (1 bit/s at 10
Gbit/s): up to ~1e10 units a step, exact in a double."""
ILP_UTILITY_MARGIN = 1e-6
"""How far below the optimum phase 2 lets the solver look (see _solver_floor)."""
_MAX_PERMUTATIONS = 720
"""Most twin permutations of a rejected answer cut at once (6 twins choosing 6 steps)."""
ILP_MAX_SOLVES = 100
"""Most solves of one ILP allocation (each over-budget or not-quite-optimal answer of a solver
adds a cut and solves again); more is a SolverError."""


_SLACK = 1.0 + RTOL  # budget_limit, inline on the lookup path


class SolverError(RuntimeError):
    """An ILP solver did not prove an optimum (status, time limit, or too many re-solves)."""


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
    (e.g. which RTT grid point was used).
    """

    bandwidth_bps: float
    rtt_s: float
    solver: str
    utility: float
    services: tuple[ServiceChoice, ...]
    fallback: str | None = None
    note: str | None = None

    @property
    def bandwidth_mbps(self) -> float:
        return self.bandwidth_bps / 1e6

    @property
    def allocated_bps(self) -> float:
        """Total bandwidth granted to services (the sum of their b_c)."""
        return sum(choice.bandwidth_bps for choice in self.services)

    def to_dict(self) -> dict[str, object]:
        """The JSON shape of the allocate command; non-finite readings become null.

        `fallback` and `note` appear only when set.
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
        return shape


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _choice(curve: ServiceCurve, step: UtilityStep) -> ServiceChoice:
    return ServiceChoice(
        curve.service, step.config, step.bandwidth_bps, step.accuracy, step.utility
    )


def _choices(curves: Sequence[ServiceCurve], indices: Sequence[int]) -> tuple[ServiceChoice, ...]:
    return tuple(_choice(curve, curve.steps[i]) for curve, i in zip(curves, indices, strict=True))


def _check_curves(curves: Sequence[ServiceCurve]) -> None:
    services = [curve.service for curve in curves]
    if not services or len(set(services)) != len(services):
        raise ValueError("allocation needs at least one curve and unique service names")
    if len({curve.rtt_s for curve in curves}) != 1:
        raise ValueError("all service curves must be for the same RTT")


_C_STDOUT_LOCK = threading.Lock()


def _flush_c_stdio() -> None:
    with contextlib.suppress(OSError, AttributeError, TypeError):  # no C library (Windows)
        ctypes.CDLL(None).fflush(None)


@contextlib.contextmanager
def c_stdout_to_stderr() -> Iterator[None]:
    """Point file descriptor 1 at stderr while native code runs, then restore it.

    highspy 1.16 prints a copyright banner to the C-level stdout on first use even with
    msg=False, which would corrupt `turbo-curves allocate --json`. Python's buffered stdout
    is flushed first (it keeps its order), and C stdio after (the banner goes to stderr).
    One redirection at a time (a lock): file descriptors are process-wide. Without a usable
    descriptor 1 there is nothing to protect and nothing is changed.
    """
    with _C_STDOUT_LOCK:
        try:
            saved: int | None = os.dup(1)
        except OSError:
            saved = None
        if saved is not None:
            # No stderr, or a closed sys.stdout: leave fd 1 be.
            with contextlib.suppress(OSError, ValueError):
                if sys.stdout is not None:
                    sys.stdout.flush()
                _flush_c_stdio()
                os.dup2(2, 1)
        try:
            yield
        finally:
            if saved is not None:
                _flush_c_stdio()
                os.dup2(saved, 1)
                os.close(saved)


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
        _check_curves(curves)
        if frontier.services != tuple(curve.service for curve in curves):
            raise ValueError("frontier and curves are for different services")
        if not same_rtt(frontier.rtt_s, curves[0].rtt_s):
            raise ValueError(
                f"frontier is for RTT {frontier.rtt_s * 1e3:g} ms, the curves for "
                f"{curves[0].rtt_s * 1e3:g} ms"
            )
        if (frontier.choice.max(axis=0) >= [len(curve.steps) for curve in curves]).any():
            raise ValueError("frontier chooses steps the curves do not have")
        columns = frontier.choice.T
        sums = (("bandwidth_bps", frontier.bandwidth_bps), ("utility", frontier.utility))
        for name, want in sums:
            got = np.zeros(len(frontier))
            for curve, column in zip(curves, columns, strict=True):
                got = got + np.array([getattr(step, name) for step in curve.steps])[column]
            if not np.allclose(got, want, rtol=1e-9, atol=0.0):
                raise ValueError(
                    f"frontier {name.split('_')[0]} is not the sum of the steps it chooses "
                    "(built from other curves?)"
                )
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
        last with bandwidth <= budget_limit(budget), as ApplicationFrontier.best_within."""
        return self._points[bisect_right(self._bandwidths, budget_bps * _SLACK) - 1]

    @property
    def on_vehicle(self) -> _Point:
        """Point 0: every service on its on-vehicle floor."""
        return self._points[0]


def allocate_frontier(
    frontier: ApplicationFrontier,
    curves: Sequence[ServiceCurve],
    budget_bps: float,
    *,
    rtt_s: float | None = None,
    note: str | None = None,
    points: FrontierPoints | None = None,
) -> Allocation:
    """The best frontier point within the budget; `curves` are the ones it was built from.

    Expects a valid budget (>= 0, not NaN; see `allocate` for untrusted readings). `rtt_s`
    records the measured RTT (default: the curves' RTT). Pass `points`, the frontier's
    `FrontierPoints`, for the microsecond path; without it they are built (and checked) here.
    """
    if points is None:
        points = FrontierPoints(frontier, curves)
    elif points.frontier is not frontier:
        raise ValueError("points were built for another frontier")
    utility, services = points.best(budget_bps)
    rtt = curves[0].rtt_s if rtt_s is None else rtt_s
    return Allocation(budget_bps, rtt, "frontier", utility, services, None, note)


def _ilp_backends(solver: str) -> tuple[str, pulp.LpSolver]:
    """The solver with zero gap and a time limit, and otherwise the settings that held up.

    Found on the reference bundle and on random staircases: CBC's preprocessing has called
    feasible models infeasible, so it is off (CBC still presolves and cuts); with primalT
    1e-10 CBC missed feasible optima. HiGHS 1.16 with mip_feasibility_tolerance 1e-10 looped
    forever inside one solve, ignoring its time limit; with small_matrix_value 1e-12 it called
    a NaN objective optimal; with a fractional right-hand side on the integral bandwidth row
    its postsolve failed. Exactness comes from checking every answer in Python (allocate_ilp).
    """
    if solver == "cbc":
        return "pulp", pulp.PULP_CBC_CMD(
            msg=False, gapRel=0, gapAbs=0, timeLimit=ILP_TIME_LIMIT_S, options=["preprocess off"]
        )
    if solver == "highs":
        # One thread: this small a model gains nothing from a pool (16-22 ms vs 0.5 ms a solve
        # on a 2-core machine).
        return "highs", pulp.HiGHS(
            msg=False, gapRel=0, gapAbs=0, threads=1, timeLimit=ILP_TIME_LIMIT_S
        )
    raise ValueError(f"unknown ILP solver {solver!r}: use 'cbc' or 'highs'")


def _totals(curves: Sequence[ServiceCurve], indices: Sequence[int]) -> tuple[float, float]:
    """(bandwidth, utility) of a choice, summed in service order as the frontier sums them."""
    steps = [curve.steps[i] for curve, i in zip(curves, indices, strict=True)]
    return sum(s.bandwidth_bps for s in steps), sum(s.utility for s in steps)


def _utility_floor(best: float) -> float:
    """The least utility within the tolerance of `best` (ties with it, see UTILITY_TOL)."""
    return best - UTILITY_TOL * max(1.0, abs(best))


def _solver_floor(best: float) -> float:
    """The utility row phase 2 gives the solver: ILP_UTILITY_MARGIN below the exact floor, so
    the optimum is not on the row's edge (CBC's preprocessing has called such models
    infeasible); the choices it lets through are checked exactly and cut."""
    return best - ILP_UTILITY_MARGIN * max(1.0, abs(best))


def allocate_ilp(
    curves: Sequence[ServiceCurve],
    budget_bps: float,
    solver: str = "cbc",
    *,
    rtt_s: float | None = None,
    note: str | None = None,
) -> Allocation:
    """The paper's ILP: binary x_{s,m}, one per service, sum x*b_c <= B, max sum x*utility.

    `solver` is "cbc" (PuLP's bundled CBC; recorded as "pulp") or "highs" (HiGHS through
    highspy), both with zero optimality gap and a time limit (ILP_TIME_LIMIT_S).

    The bandwidth row's right-hand side is `budget_limit(B)`, the rule every solver shares.
    For HiGHS it counts whole units of B * ILP_UNIT, each b_c and the right-hand side rounded
    down (exactly, in rationals): tolerances cannot blur whole units, and rounding down means
    no choice within the budget looks over it to the solver. For CBC (whose preprocessing
    mishandled such large integer rows) it is divided by B. Either way a choice just over the
    budget can look within it, and in phase 2 one a little less useful than the optimum can
    pass (see _solver_floor): every answer is checked exactly in Python, and a rejected one is
    cut off, with every choice that is as bad for the same reason (dearer in every service
    that pays, or no more useful in any; and its twin permutations), and the model solved
    again. Phase 1 maximises utility; phase 2 minimises bandwidth among the choices within
    the utility tolerance of that optimum, so ties go to the cheapest, as on the frontier.
    Raises SolverError when a solve ends without a proven optimum or after ILP_MAX_SOLVES
    solves.
    """
    name, backend = _ilp_backends(solver)
    _check_curves(curves)
    problem = pulp.LpProblem("turbo_bandwidth_allocation", pulp.LpMaximize)
    # A step dearer than the whole budget cannot be chosen, so it gets no variable: this keeps
    # the scaled bandwidth coefficients <= 1 + RTOL (a tiny budget made them ~1e200 and CBC
    # called the model infeasible). Step 0 (b = 0) always fits.
    limit = budget_limit(budget_bps)
    fitting = [
        [m for m, step in enumerate(curve.steps) if step.bandwidth_bps <= limit] for curve in curves
    ]
    x = [
        [problem.add_variable(f"x_{s}_{m}", cat=pulp.LpBinary) for m in steps]
        for s, steps in enumerate(fitting)
    ]
    pairs = [
        (curve.steps[m], var)
        for curve, steps, row in zip(curves, fitting, x, strict=True)
        for m, var in zip(steps, row, strict=True)
    ]
    scale = budget_bps if budget_bps > 0.0 else 1.0
    utility_sum = pulp.lpSum(step.utility * var for step, var in pairs)
    if name == "highs":
        unit = Fraction(scale) * Fraction(ILP_UNIT)  # exact: never 0 for a tiny budget
        bandwidth_sum = pulp.lpSum(
            math.floor(Fraction(step.bandwidth_bps) / unit) * var for step, var in pairs
        )
        rhs: float = math.floor(Fraction(limit) / unit)
    else:
        bandwidth_sum = pulp.lpSum(step.bandwidth_bps / scale * var for step, var in pairs)
        rhs = limit / scale
    problem += utility_sum
    for s, row in enumerate(x):
        problem += pulp.lpSum(row) == 1, f"one_model_{s}"
    problem += bandwidth_sum <= rhs, "bandwidth"
    # Services with the same staircase (e.g. five cameras) have interchangeable choices: a
    # rejected answer would come back once per permutation, one solve each, so each cut is
    # added for every permutation that is rejected for the same reason. (Symmetry-breaking
    # rows instead made CBC call feasible models infeasible.)
    twins: dict[tuple[tuple[float, float], ...], list[int]] = {}
    for s, curve in enumerate(curves):
        twins.setdefault(tuple((st.bandwidth_bps, st.utility) for st in curve.steps), []).append(s)
    groups = [group for group in twins.values() if len(group) > 1]

    def permutations(indices: Sequence[int]) -> list[list[int]]:
        """The distinct choices that permute `indices` among twins (at most MAX_PERMUTATIONS;
        `indices` first)."""
        options = [sorted(set(itertools.permutations([indices[s] for s in g]))) for g in groups]
        if math.prod(len(o) for o in options) > _MAX_PERMUTATIONS:
            return [list(indices)]
        found = [list(indices)]
        for picks in itertools.product(*options):
            choice = list(indices)
            for group, values in zip(groups, picks, strict=True):
                for s, m in zip(group, values, strict=True):
                    choice[s] = m
            if choice != found[0]:
                found.append(choice)
        return found

    solves = 0

    def solve() -> list[int]:
        nonlocal solves
        solves += 1
        if solves > ILP_MAX_SOLVES:
            raise SolverError(f"{name}: no exact optimum after {ILP_MAX_SOLVES} solves")
        try:
            if name == "highs":
                with c_stdout_to_stderr():
                    problem.solve(backend)
            else:  # CBC runs as a subprocess whose output PuLP discards
                problem.solve(backend)
        except pulp.PulpSolverError as exc:
            raise SolverError(f"{name} failed: {exc}") from None
        if problem.sol_status != pulp.LpSolutionOptimal:
            status = pulp.LpStatus[problem.status]
            solution = pulp.LpSolution.get(problem.sol_status, problem.sol_status)
            raise SolverError(f"{name} returned status {status} ({solution})")
        if name == "highs":  # HiGHS has called NaN optimal (see _ilp_backends)
            objective = problem.solverModel.getInfo().objective_function_value
            if not math.isfinite(objective):
                raise SolverError(f"{name} returned an optimum of {objective}")
        indices = []
        for steps, row in zip(fitting, x, strict=True):
            values = [var.value() for var in row]
            chosen = [m for m, v in zip(steps, values, strict=True) if v is not None and v > 0.5]
            if len(chosen) != 1 or not all(v is not None and math.isfinite(v) for v in values):
                raise SolverError(f"{name} returned a solution that is not one step per service")
            indices.append(chosen[0])
        return indices

    def cut(indices: Sequence[int], dearer: bool) -> None:
        """Cut off a rejected answer and every choice that is as bad for the same reason: with
        `dearer`, every choice whose steps cost at least as much in each service that pays
        (over the budget too: float sums are monotone); else every choice whose steps are no
        more useful in any service (below the utility floor too). The same for each of its
        twin permutations that the exact check rejects too (sums in another order round
        differently)."""
        for k, choice in enumerate(permutations(indices)):
            bandwidth, utility = _totals(curves, choice)
            if (bandwidth <= limit) if dearer else (utility >= floor):
                continue
            if dearer:
                paying = [s for s, m in enumerate(choice) if curves[s].steps[m].bandwidth_bps > 0]
                terms = [
                    var
                    for s in paying
                    for m, var in zip(fitting[s], x[s], strict=True)
                    if m >= choice[s]
                ]
                bound = len(paying) - 1
            else:
                terms = [
                    var
                    for s, chosen in enumerate(choice)
                    for m, var in zip(fitting[s], x[s], strict=True)
                    if m <= chosen
                ]
                bound = len(choice) - 1
            problem.addConstraint(pulp.lpSum(terms) <= bound, f"cut_{solves}_{k}")

    # Phase 1: the best utility within the budget.
    while True:
        best = solve()
        best_bandwidth, best_utility = _totals(curves, best)
        if best_bandwidth <= limit:
            break
        cut(best, dearer=True)
    # Phase 2: the cheapest choice within the tolerance of that utility.
    problem.sense = pulp.LpMinimize
    problem.setObjective(bandwidth_sum)
    floor = _utility_floor(best_utility)
    problem += utility_sum >= _solver_floor(best_utility), "optimum"
    while True:
        cheapest = solve()
        bandwidth, utility = _totals(curves, cheapest)
        if bandwidth > limit or utility < floor:
            cut(cheapest, dearer=bandwidth > limit)
            continue
        if utility > utility_threshold(best_utility):  # phase 1 stopped short: raise the bar
            best, best_bandwidth, best_utility = cheapest, bandwidth, utility
            floor = _utility_floor(best_utility)
            problem.constraints["optimum"].constant = -_solver_floor(best_utility)
            continue
        break
    if bandwidth < best_bandwidth:
        best = cheapest
    services = _choices(curves, best)
    rtt = curves[0].rtt_s if rtt_s is None else rtt_s
    utility = sum(choice.utility for choice in services)
    return Allocation(budget_bps, rtt, name, utility, services, None, note)


def allocate_bruteforce(
    curves: Sequence[ServiceCurve],
    budget_bps: float,
    *,
    rtt_s: float | None = None,
    note: str | None = None,
) -> Allocation:
    """Enumerate every combination of steps (for tests: exponential in services).

    The frontier's definition applied to all combinations: sorted by bandwidth (ties: higher
    utility first, then enumeration order), a combination counts only if it beats every
    cheaper one by more than the tolerance; the answer is the last that fits the budget.
    """
    _check_curves(curves)
    limit = budget_limit(budget_bps)
    combos = []
    for indices in itertools.product(*(range(len(curve.steps)) for curve in curves)):
        bandwidth, utility = _totals(curves, indices)
        if bandwidth <= limit:
            combos.append((bandwidth, -utility, indices))
    combos.sort(key=lambda c: (c[0], c[1]))
    best_seen, answer = -math.inf, combos[0]
    for combo in combos:
        if -combo[1] > utility_threshold(best_seen):
            answer = combo
        best_seen = max(best_seen, -combo[1])
    rtt = curves[0].rtt_s if rtt_s is None else rtt_s
    return Allocation(
        budget_bps, rtt, "bruteforce", -answer[1], _choices(curves, answer[2]), None, note
    )


def as_float(value: object) -> float | None:
    """A network reading as a float, or None when it is not a number.

    One rule for the Python API (`allocate`, `Bundle.allocate`): real numbers (int, float,
    numpy scalars and 0-d arrays, Decimal, Fraction) convert; bool, strings, bytes, arrays of
    other shapes, and anything whose conversion raises TypeError, ValueError or
    ArithmeticError (e.g. Decimal('sNaN'), an int too large for a float) are not numbers.
    Strings are never parsed: the CLI parses its own (curves.units). Never raises for those.
    """
    if isinstance(value, float):
        return value
    if isinstance(value, (bool, np.bool_, str, bytes, bytearray)):
        return None
    if isinstance(value, np.ndarray) and value.ndim != 0:
        return None
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, ArithmeticError):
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
        services = _choices(curves, [0] * len(curves))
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
    solver: str = "frontier",
    frontier: ApplicationFrontier | None = None,
    note: str | None = None,
    *,
    points: FrontierPoints | None = None,
) -> Allocation:
    """Allocate a measured bandwidth at a measured RTT with curves built for an RTT >= it.

    Network readings are untrusted and never raise: a bandwidth or RTT that is not a number
    (`as_float`), NaN, negative or infinite (+inf bandwidth is treated as unknown, not
    unlimited), or an RTT above the curves' RTT (`curves.utility.rtt_fits`), gives the
    on-vehicle allocation with `fallback` saying why. Pass the precompiled `frontier`, or its
    `FrontierPoints` (the microsecond path, also for the fallback); without either "frontier"
    builds one. Frontier and curves that do not belong together raise ValueError; an ILP that
    fails raises SolverError.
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
            frontier = application_frontier(curves) if frontier is None else frontier
            points = FrontierPoints(frontier, curves)
        utility, services = points.best(budget)  # allocate_frontier, inline: the hot path
        return Allocation(budget, rtt, "frontier", utility, services, None, note)
    backend = "cbc" if solver == "pulp" else "highs"
    return allocate_ilp(curves, budget, backend, rtt_s=rtt, note=note)
