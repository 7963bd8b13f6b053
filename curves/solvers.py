"""The paper's ILP (section 3.4) in PuLP/CBC ("pulp") or HiGHS ("highs").

Each backend imports its library when it is built, so a vehicle with only scipy (the `ilp`
extra) can solve with HiGHS, and the frontier lookup loads neither. HiGHS runs through
`scipy.optimize.milp`, which prints nothing. Both solvers get the same model and every answer
is checked exactly in Python against the shared rules (`curves.allocate`), whatever a
solver's tolerances.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from fractions import Fraction
from typing import TYPE_CHECKING, Protocol

import numpy as np
import numpy.typing as npt

from curves.allocate import Allocation, choices
from curves.errors import SolverError
from curves.frontier import check_curves
from curves.utility import UTILITY_TOL, ServiceCurve, utility_threshold
from formats.extras import MissingExtraError, importable, install_hint

if TYPE_CHECKING:
    import pulp

ILP_IMPORTS = {"highs": ("scipy", "ilp"), "pulp": ("pulp", "compile")}
"""Each ILP solver's library and the extra that installs it."""


def _library(solver: str) -> None:
    """MissingExtraError (one line) unless the solver's library is installed."""
    module, _ = ILP_IMPORTS[solver]
    if not importable(module):
        raise MissingExtraError(f"the {solver} ILP needs {module}: {install_hint((module,))}")


ILP_TIME_LIMIT_S = 60.0
"""Wall-clock limit of one ILP solve, a guard against a solver that loops (HiGHS once spun for
minutes inside one solve): generous, so that a busy machine never decides an answer; a solve
that stops on it is a SolverError. The vehicle's own exact solver counts work, not seconds
(`curves.knapsack`); these ILPs are the independent references."""
ILP_UNIT = 1e-8
"""HiGHS's bandwidth row counts whole units of this fraction of the budget (10 bit/s at 1
Gbit/s): up to ~1e8 units a step, exact in a double. With 1e-10 (1e10 units a step) HiGHS
1.16 ended first solves on the reference bundle in "Solve error" (e.g. 520405251.53118414
bit/s at 11 ms); choices that the rounding lets over the budget are cut (allocate_ilp)."""
ILP_UTILITY_MARGIN = 1e-6
"""How far below the optimum phase 2 lets the solver look (see _solver_floor)."""
ILP_MAX_SOLVES = 100
"""Most solves of one ILP allocation (each over-budget or not-quite-optimal answer of a solver
adds a cut and solves again); more is a SolverError."""
_MAX_PERMUTATIONS = 720
"""Most twin permutations of a rejected answer cut at once (6 twins choosing 6 steps)."""
_HIGHS_OBJECTIVE_SCALE = 1e6
"""HiGHS stops at an absolute gap of 1e-6 (scipy's milp cannot set it): a maximised utility
is scaled by this so that gap lies below UTILITY_TOL of a utility."""


class _Backend(Protocol):
    """One solver over binary columns: rows lower <= sum(coefficient * x) <= upper."""

    name: str

    def add_row(
        self, columns: Sequence[int], coefficients: Sequence[float], lower: float, upper: float
    ) -> int: ...

    def set_lower(self, row: int, lower: float) -> None: ...

    def solve(self, objective: Sequence[float], maximize: bool) -> list[float] | None:
        """Column values of a proven optimum; None when the model is proven infeasible;
        SolverError for anything else (a time limit, a numerical failure)."""
        ...


class _Cbc:
    """PuLP's bundled CBC. Found on the reference bundle and on random staircases: CBC's
    preprocessing has called feasible models infeasible, so it is off (CBC still presolves
    and cuts); with primalT 1e-10 CBC missed feasible optima."""

    name = "pulp"

    def __init__(self, n_columns: int, time_limit_s: float) -> None:
        import pulp

        self._pulp = pulp
        self._problem = pulp.LpProblem("turbo_bandwidth_allocation", pulp.LpMaximize)
        self._x = [
            self._problem.add_variable(f"x_{j}", cat=pulp.LpBinary) for j in range(n_columns)
        ]
        self._rows: list[pulp.LpConstraint] = []
        self._time_limit_s = time_limit_s
        self._solver = pulp.PULP_CBC_CMD(
            msg=False, gapRel=0, gapAbs=0, timeLimit=time_limit_s, options=["preprocess off"]
        )

    def _sum(
        self, columns: Sequence[int], coefficients: Sequence[float]
    ) -> pulp.LpAffineExpression:
        return self._pulp.lpSum(c * self._x[j] for j, c in zip(columns, coefficients, strict=True))

    def add_row(
        self, columns: Sequence[int], coefficients: Sequence[float], lower: float, upper: float
    ) -> int:
        expression = self._sum(columns, coefficients)
        if lower == upper:
            row = expression == upper
        elif lower == -math.inf:
            row = expression <= upper
        else:
            row = expression >= lower
        self._problem.addConstraint(row, f"row_{len(self._rows)}")
        self._rows.append(row)  # PuLP keeps this object: changing it changes the model
        return len(self._rows) - 1

    def set_lower(self, row: int, lower: float) -> None:
        self._rows[row].constant = -lower  # expression - lower >= 0

    def solve(self, objective: Sequence[float], maximize: bool) -> list[float] | None:
        pulp, problem = self._pulp, self._problem
        problem.sense = pulp.LpMaximize if maximize else pulp.LpMinimize
        problem.setObjective(self._sum(range(len(self._x)), objective))
        try:
            problem.solve(self._solver)  # a subprocess whose output PuLP discards
        except pulp.PulpSolverError as exc:
            raise SolverError(f"{self.name} failed: {exc}") from None
        if problem.status == pulp.LpStatusInfeasible:
            return None
        if problem.sol_status == pulp.LpSolutionIntegerFeasible:
            # PuLP reports CBC's "Stopped on time" with a solution as status "Optimal".
            raise SolverError(
                f"{self.name} (CBC) stopped at its time limit of {self._time_limit_s:g} s "
                "with a solution it had not proven optimal"
            )
        if problem.status != pulp.LpStatusOptimal or problem.sol_status != pulp.LpSolutionOptimal:
            status = pulp.LpStatus[problem.status]
            solution = pulp.LpSolution.get(problem.sol_status, problem.sol_status)
            raise SolverError(
                f"{self.name} (CBC) ended without a proven optimum within its time limit of "
                f"{self._time_limit_s:g} s: status {status}, solution {solution}"
            )
        return [math.nan if (v := var.value()) is None else float(v) for var in self._x]


class _Highs:
    """HiGHS through scipy.optimize.milp (zero relative gap, a time limit, no presolve).

    Found with HiGHS 1.16: a fractional right-hand side on the integral bandwidth row made its
    postsolve fail, so the caller counts bandwidth in whole units (allocate_ilp, ILP_UNIT).
    With presolve on, random budgets on the reference bundle sometimes ended in "Solve error"
    and a failed solution transform printed a line to the C-level stdout (e.g. 11326169503.2
    bit/s at 72 ms), which would corrupt `turbo-curves allocate --json`; without presolve
    neither happened in 900 such budgets. These models are small (tens of columns)."""

    name = "highs"

    def __init__(self, n_columns: int, time_limit_s: float) -> None:
        self._n = n_columns
        self._time_limit_s = time_limit_s
        self._rows: list[tuple[Sequence[int], Sequence[float]]] = []
        self._lower: list[float] = []
        self._upper: list[float] = []

    def add_row(
        self, columns: Sequence[int], coefficients: Sequence[float], lower: float, upper: float
    ) -> int:
        # No explicit zeros (the b = 0 steps): with them HiGHS has ended in "Solve error".
        kept = [(j, c) for j, c in zip(columns, coefficients, strict=True) if c != 0.0]
        self._rows.append(([j for j, _ in kept], [c for _, c in kept]))
        self._lower.append(lower)
        self._upper.append(upper)
        return len(self._rows) - 1

    def set_lower(self, row: int, lower: float) -> None:
        self._lower[row] = lower

    def solve(self, objective: Sequence[float], maximize: bool) -> list[float] | None:
        from scipy.optimize import Bounds, LinearConstraint, milp
        from scipy.sparse import csr_array

        lengths = [len(columns) for columns, _ in self._rows]
        matrix = csr_array(
            (
                np.fromiter(itertools.chain.from_iterable(c for _, c in self._rows), float),
                np.fromiter(itertools.chain.from_iterable(j for j, _ in self._rows), np.intp),
                np.concatenate(([0], np.cumsum(lengths))),
            ),
            shape=(len(self._rows), self._n),
        )
        c: npt.NDArray[np.float64] = np.asarray(objective, dtype=np.float64)
        if maximize:
            c = -_HIGHS_OBJECTIVE_SCALE * c
        result = milp(
            c,
            integrality=np.ones(self._n),
            bounds=Bounds(0.0, 1.0),
            constraints=LinearConstraint(matrix, self._lower, self._upper),
            options={"time_limit": self._time_limit_s, "mip_rel_gap": 0.0, "presolve": False},
        )
        if result.status == 2:  # scipy's milp: "the problem is infeasible"
            return None
        if result.status == 1:
            raise SolverError(
                f"{self.name} stopped at its time limit of {self._time_limit_s:g} s without a "
                f"proven optimum ({result.message})"
            )
        if result.status != 0 or result.x is None:
            raise SolverError(f"{self.name} returned status {result.status} ({result.message})")
        if not math.isfinite(result.fun):  # HiGHS has called a NaN objective optimal
            raise SolverError(f"{self.name} returned an optimum of {result.fun}")
        return [float(v) for v in result.x]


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


def _twin_groups(curves: Sequence[ServiceCurve]) -> list[list[int]]:
    """Services with the same staircase (e.g. five cameras): their choices interchange."""
    twins: dict[tuple[tuple[float, float], ...], list[int]] = {}
    for s, curve in enumerate(curves):
        twins.setdefault(tuple((st.bandwidth_bps, st.utility) for st in curve.steps), []).append(s)
    return [group for group in twins.values() if len(group) > 1]


def _permutations(groups: Sequence[Sequence[int]], indices: Sequence[int]) -> list[list[int]]:
    """The distinct choices that permute `indices` among twins (at most _MAX_PERMUTATIONS;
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


def allocate_ilp(
    curves: Sequence[ServiceCurve],
    budget_bps: float,
    solver: str = "pulp",
    *,
    rtt_s: float | None = None,
    note: str | None = None,
    time_limit_s: float | None = None,
    max_solves: int | None = None,
) -> Allocation:
    """The paper's ILP: binary x_{s,m}, one per service, sum x*b_c <= B, max sum x*utility.

    `solver` is "pulp" (PuLP's bundled CBC) or "highs" (HiGHS through scipy.optimize.milp),
    both with zero optimality gap and a time limit per solve (default ILP_TIME_LIMIT_S), at
    most `max_solves` solves (default ILP_MAX_SOLVES).

    The bandwidth row's right-hand side is B itself, the rule every solver shares.
    For HiGHS it counts whole units of B * ILP_UNIT, each b_c and the right-hand side rounded
    down (exactly, in rationals): tolerances cannot blur whole units, and rounding down means
    no choice within the budget looks over it to the solver. For CBC (whose preprocessing
    mishandled such large integer rows) it is divided by B. Either way a choice just over the
    budget can look within it, and in phase 2 one a little less useful than the optimum can
    pass (see _solver_floor): every answer is checked exactly in Python, and a rejected one is
    cut off, with every choice that is as bad for the same reason (dearer in every service
    that pays, or no more useful in any; and its twin permutations), and the model solved
    again. Phase 1 maximises utility; the proof then adds the row utility >
    `utility_threshold(best)` and solves until the solver proves it infeasible (each answer
    that passes the exact check raises the bar), so the result is optimal by the tolerance
    rule whatever the solver's own gaps; phase 2 minimises bandwidth among the choices within
    the utility tolerance of that optimum, so ties go to the cheapest, as on the frontier.
    Raises SolverError when a solve ends without a proven optimum (a time limit included: CBC
    reports it as "Optimal" with an integer-feasible solution, which is refused), when a
    solver calls a model infeasible that is not, or after `max_solves` solves; ValueError for
    an unknown solver.
    """
    if solver not in ILP_IMPORTS:
        raise ValueError(f"unknown ILP solver {solver!r}: use 'pulp' or 'highs'")
    _library(solver)
    check_curves(curves)
    limit_s = ILP_TIME_LIMIT_S if time_limit_s is None else time_limit_s
    most = ILP_MAX_SOLVES if max_solves is None else max_solves
    # A step dearer than the whole budget cannot be chosen, so it gets no column: this keeps
    # the scaled bandwidth coefficients <= 1 (a tiny budget made them ~1e200 and CBC called
    # the model infeasible). Step 0 (b = 0) always fits.
    limit = budget_bps
    fitting = [
        [m for m, step in enumerate(curve.steps) if step.bandwidth_bps <= limit] for curve in curves
    ]
    starts = list(itertools.accumulate((len(steps) for steps in fitting), initial=0))
    columns = [(s, m) for s, steps in enumerate(fitting) for m in steps]
    step_of = [curves[s].steps[m] for s, m in columns]
    utilities = [step.utility for step in step_of]
    scale = budget_bps if budget_bps > 0.0 else 1.0
    if solver == "highs":
        unit = Fraction(scale) * Fraction(ILP_UNIT)  # exact: never 0 for a tiny budget
        bandwidths = [float(math.floor(Fraction(step.bandwidth_bps) / unit)) for step in step_of]
        rhs = float(math.floor(Fraction(limit) / unit))
    else:
        bandwidths = [step.bandwidth_bps / scale for step in step_of]
        rhs = limit / scale
    everything = range(len(columns))

    def model(bar: float) -> tuple[_Backend, int]:
        """The ILP, and its utility row (utility >= bar) for phase 2 and the proof."""
        backend: _Backend = (_Highs if solver == "highs" else _Cbc)(len(columns), limit_s)
        for s in range(len(curves)):
            backend.add_row(range(starts[s], starts[s + 1]), [1.0] * len(fitting[s]), 1.0, 1.0)
        backend.add_row(everything, bandwidths, -math.inf, rhs)
        return backend, backend.add_row(everything, utilities, bar, math.inf)

    # A rejected answer would come back once per permutation of twins, one solve each, so each
    # cut is added for every permutation that is rejected for the same reason.
    # (Symmetry-breaking rows instead made CBC call feasible models infeasible.)
    groups = _twin_groups(curves)
    solves = 0

    def solve(objective: Sequence[float], maximize: bool) -> list[int] | None:
        nonlocal solves
        solves += 1
        if solves > most:
            raise SolverError(f"{backend.name}: no exact optimum after {most} solves")
        values = backend.solve(objective, maximize)
        if values is None:
            return None
        indices = []
        for s, steps in enumerate(fitting):
            row = values[starts[s] : starts[s + 1]]
            chosen = [m for m, v in zip(steps, row, strict=True) if v > 0.5]
            if len(chosen) != 1 or not all(math.isfinite(v) for v in row):
                raise SolverError(
                    f"{backend.name} returned a solution that is not one step per service"
                )
            indices.append(chosen[0])
        return indices

    def useful(utility: float) -> bool:
        """Whether a choice's utility passes the current bar (above it while proving)."""
        return utility > floor if proving else utility >= floor

    def cut(indices: Sequence[int], dearer: bool) -> None:
        """Cut off a rejected answer and every choice that is as bad for the same reason: with
        `dearer`, every choice whose steps cost at least as much in each service that pays
        (over the budget too: float sums are monotone); else every choice whose steps are no
        more useful in any service (below the utility bar too). The same for each of its
        twin permutations that the exact check rejects too (sums in another order round
        differently)."""
        for choice in _permutations(groups, indices):
            bandwidth, utility = _totals(curves, choice)
            if (bandwidth <= limit) if dearer else useful(utility):
                continue
            if dearer:
                paying = [s for s, m in enumerate(choice) if curves[s].steps[m].bandwidth_bps > 0]
                terms = [j for j, (s, m) in enumerate(columns) if s in paying and m >= choice[s]]
                bound = len(paying) - 1
            else:
                terms = [j for j, (s, m) in enumerate(columns) if m <= choice[s]]
                bound = len(choice) - 1
            backend.add_row(terms, [1.0] * len(terms), -math.inf, float(bound))

    def infeasible(what: str) -> SolverError:
        return SolverError(f"{backend.name} called a model infeasible that has {what}")

    # Every choice passes the first bar (a finite row: CBC takes no infinite bounds); a proof
    # that finds a better choice raises it, and the search starts again on a fresh model.
    least = sum(min(step.utility for step in curve.steps) for curve in curves)
    most_useful = sum(
        max(curves[s].steps[m].utility for m in steps) for s, steps in enumerate(fitting)
    )
    bar = start = least - max(1.0, abs(least))
    while True:
        backend, optimum = model(bar)
        # Phase 1: the best utility within the budget.
        floor, proving = bar, False
        while True:
            found = solve(utilities, maximize=True)
            if found is None:
                raise infeasible("the all-on-vehicle choice" if bar == start else "a choice")
            best_bandwidth, best_utility = _totals(curves, found)
            best = found
            if best_bandwidth <= limit and best_utility >= floor:
                break
            cut(best, dearer=best_bandwidth > limit)
        # Phase 2: the cheapest choice within the tolerance of that utility.
        floor = _utility_floor(best_utility)
        backend.set_lower(optimum, _solver_floor(best_utility))
        while True:
            cheapest = solve(bandwidths, maximize=False)
            if cheapest is None:
                raise infeasible(f"the choice {best} of utility {best_utility!r}")
            bandwidth, utility = _totals(curves, cheapest)
            if bandwidth > limit or utility < floor:
                cut(cheapest, dearer=bandwidth > limit)
                continue
            if utility > utility_threshold(best_utility):  # phase 1 stopped short
                best, best_bandwidth, best_utility = cheapest, bandwidth, utility
                floor = _utility_floor(best_utility)
                backend.set_lower(optimum, _solver_floor(best_utility))
                continue
            break
        if bandwidth < best_bandwidth:
            best, best_bandwidth = cheapest, bandwidth
        # Proof: no choice within the budget beats it (curves.utility.utility_threshold): the
        # model with utility above the threshold must be infeasible. A solver's own gaps let
        # it stop short (CBC by 9.9e-6, HiGHS by 9e-7 on a 14-service instance).
        floor, proving = utility_threshold(best_utility), True
        if most_useful <= floor:  # nothing can beat it (CBC fails on such a model)
            break
        backend.set_lower(optimum, floor)
        while (better := solve(utilities, maximize=True)) is not None:
            bandwidth, utility = _totals(curves, better)
            if bandwidth <= limit and useful(utility):
                break
            cut(better, dearer=bandwidth > limit)
        if better is None:
            break
        bar = _solver_floor(utility)
    services = choices(curves, best)
    rtt = curves[0].rtt_s if rtt_s is None else rtt_s
    total = sum(choice.utility for choice in services)
    return Allocation(budget_bps, rtt, solver, total, services, None, note)
