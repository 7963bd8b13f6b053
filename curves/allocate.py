"""Runtime bandwidth allocation (paper section 3.4): one step per service within a budget.

Three solvers give the same optimum: a lookup on the precompiled application frontier (the
vehicle's microsecond path), the paper's ILP in PuLP with CBC or HiGHS, and brute force for
tests. All use the same feasibility rule, total bandwidth <= budget * (1 + RTOL).
"""

from __future__ import annotations

import contextlib
import ctypes
import itertools
import math
import operator
import os
import sys
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import SupportsFloat
from weakref import WeakKeyDictionary

import pulp

from curves.frontier import ApplicationFrontier, application_frontier
from curves.utility import RTOL, ServiceCurve, UtilityStep, budget_limit

SOLVERS = ("frontier", "pulp", "highs")
"""Names `allocate` accepts; "pulp" is the paper's PuLP/CBC, "highs" the same ILP in HiGHS."""

ILP_TOL = 1e-10
"""Feasibility and integrality tolerance given to the ILP solvers (HiGHS's smallest allowed)."""

RTT_ATOL_S = 1e-12
"""A measured RTT this far (1 ps) above the curves' RTT still uses them (unit changes round;
RTOL alone gives no slack at RTT 0)."""
_RTT_SLACK = 1.0 + RTOL  # a measured RTT equal to the curves' RTT up to rounding is usable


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

# Building six ServiceChoice records costs ~4 us, most of the lookup budget, so each
# frontier's points are materialised once (for the curves they index) and reused.
_POINTS: WeakKeyDictionary[ApplicationFrontier, tuple[tuple[ServiceCurve, ...], list[_Point]]]
_POINTS = WeakKeyDictionary()


def _frontier_points(frontier: ApplicationFrontier, curves: Sequence[ServiceCurve]) -> list[_Point]:
    cached = _POINTS.get(frontier)
    if (
        cached is not None
        and len(cached[0]) == len(curves)
        and all(map(operator.is_, cached[0], curves))
    ):
        return cached[1]
    if frontier.services != tuple(curve.service for curve in curves):
        raise ValueError("frontier and curves are for different services")
    if (frontier.choice.max(axis=0) >= [len(curve.steps) for curve in curves]).any():
        raise ValueError("frontier chooses steps the curves do not have")
    per_step = [[_choice(curve, step) for step in curve.steps] for curve in curves]
    points = [
        (utility, tuple(step[i] for step, i in zip(per_step, row, strict=True)))
        for utility, row in zip(frontier.utility.tolist(), frontier.choice.tolist(), strict=True)
    ]
    _POINTS[frontier] = (tuple(curves), points)
    return points


def allocate_frontier(
    frontier: ApplicationFrontier,
    curves: Sequence[ServiceCurve],
    budget_bps: float,
    *,
    rtt_s: float | None = None,
    note: str | None = None,
) -> Allocation:
    """The best frontier point within the budget; `curves` are the ones it was built from.

    Expects a valid budget (>= 0, not NaN; see `allocate` for untrusted readings). `rtt_s`
    records the measured RTT (default: the curves' RTT). The lookup is fast when called again
    with the same frontier and the same curve objects (their records are built once).
    """
    points = _frontier_points(frontier, curves)
    utility, services = points[frontier.best_within(budget_bps)]
    rtt = curves[0].rtt_s if rtt_s is None else rtt_s
    return Allocation(budget_bps, rtt, "frontier", utility, services, None, note)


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
    highspy). Both run with zero optimality gap. The bandwidth row is divided by B and the
    solvers' feasibility and integrality tolerances are set to ILP_TOL: their defaults
    (1e-7 to 1e-6) let HiGHS pick a choice 1 ppm over budget. The row's right-hand side,
    1 + RTOL/2, leaves room for those tolerances, so whatever they accept fits within RTOL;
    a result over it still raises RuntimeError.
    """
    tol = f"{ILP_TOL:g}"
    backends = {
        "cbc": (
            "pulp",
            lambda: pulp.PULP_CBC_CMD(
                msg=False, gapRel=0, gapAbs=0, options=[f"primalT {tol}", f"integerT {tol}"]
            ),
        ),
        # One thread: this small a model gains nothing from a pool (16-22 ms vs 0.5 ms a solve
        # on a 2-core machine).
        "highs": (
            "highs",
            lambda: pulp.HiGHS(
                msg=False,
                gapRel=0,
                gapAbs=0,
                threads=1,
                primal_feasibility_tolerance=ILP_TOL,
                mip_feasibility_tolerance=ILP_TOL,
            ),
        ),
    }
    if solver not in backends:
        raise ValueError(f"unknown ILP solver {solver!r}: use 'cbc' or 'highs'")
    _check_curves(curves)
    name, backend = backends[solver]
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
    problem += pulp.lpSum(step.utility * var for step, var in pairs)
    for s, row in enumerate(x):
        problem += pulp.lpSum(row) == 1, f"one_model_{s}"
    scale = budget_bps if budget_bps > 0.0 else 1.0
    problem += (
        pulp.lpSum(step.bandwidth_bps / scale * var for step, var in pairs)
        <= budget_bps / scale * (1.0 + RTOL / 2),
        "bandwidth",
    )
    if name == "highs":
        with c_stdout_to_stderr():
            status = problem.solve(backend())
    else:  # CBC runs as a subprocess whose output PuLP discards
        status = problem.solve(backend())
    if pulp.LpStatus[status] != "Optimal":
        raise RuntimeError(f"{name} returned status {pulp.LpStatus[status]}")
    indices = [
        steps[max(enumerate(row), key=lambda pick: pick[1].value() or 0.0)[0]]
        for steps, row in zip(fitting, x, strict=True)
    ]
    services = _choices(curves, indices)
    allocated = sum(choice.bandwidth_bps for choice in services)
    if allocated > budget_limit(budget_bps):
        raise RuntimeError(f"{name} chose {allocated} bits/s over the budget {budget_bps}")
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
    """Enumerate every combination of steps (for tests: exponential in services)."""
    _check_curves(curves)
    limit = budget_limit(budget_bps)
    best: tuple[float, tuple[int, ...]] = (-math.inf, ())
    for indices in itertools.product(*(range(len(curve.steps)) for curve in curves)):
        steps = [curve.steps[i] for curve, i in zip(curves, indices, strict=True)]
        utility = sum(step.utility for step in steps)
        if sum(step.bandwidth_bps for step in steps) <= limit and utility > best[0]:
            best = (utility, indices)
    rtt = curves[0].rtt_s if rtt_s is None else rtt_s
    return Allocation(budget_bps, rtt, "bruteforce", best[0], _choices(curves, best[1]), None, note)


def _number(value: object) -> float:
    return float(value) if isinstance(value, SupportsFloat) else math.nan


def _reading_problem(what: str, value: object) -> str | None:
    if not isinstance(value, SupportsFloat):
        return f"{what} is not a number"
    number = float(value)
    if math.isnan(number):
        return f"{what} is NaN"
    if number < 0.0:
        return f"{what} is negative"
    if number == math.inf:
        return f"{what} is infinite"
    return None


def _on_vehicle(
    curves: Sequence[ServiceCurve], budget_bps: object, rtt_s: object, solver: str, note: str | None
) -> Allocation:
    """The fallback every service can run without the network, with the reason it was used."""
    reason = (
        _reading_problem("bandwidth", budget_bps)
        or _reading_problem("RTT", rtt_s)
        or f"RTT {_number(rtt_s) * 1e3:g} ms exceeds the curves' {curves[0].rtt_s * 1e3:g} ms"
    )
    services = _choices(curves, [0] * len(curves))
    utility = sum(choice.utility for choice in services)
    return Allocation(_number(budget_bps), _number(rtt_s), solver, utility, services, reason, note)


def allocate(
    curves: Sequence[ServiceCurve],
    budget_bps: float,
    rtt_s: float,
    solver: str = "frontier",
    frontier: ApplicationFrontier | None = None,
    note: str | None = None,
) -> Allocation:
    """Allocate a measured bandwidth at a measured RTT with curves built for an RTT >= it.

    Network readings are untrusted and never raise: a bandwidth or RTT that is not a number,
    NaN, negative or infinite (+inf bandwidth is treated as unknown, not unlimited), or an RTT
    above the curves' RTT, gives the on-vehicle allocation with `fallback` saying why.
    Pass the precompiled `frontier` for the fast path; without it "frontier" builds one.
    """
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}: use one of {', '.join(SOLVERS)}")
    if not curves:
        raise ValueError("allocation needs at least one service curve")
    try:
        usable = (
            0.0 <= budget_bps < math.inf
            and 0.0 <= rtt_s <= curves[0].rtt_s * _RTT_SLACK + RTT_ATOL_S
        )
    except (TypeError, ValueError):
        usable = False
    if not usable:
        return _on_vehicle(curves, budget_bps, rtt_s, solver, note)
    if solver == "frontier":
        frontier = application_frontier(curves) if frontier is None else frontier
        return allocate_frontier(frontier, curves, budget_bps, rtt_s=rtt_s, note=note)
    backend = "cbc" if solver == "pulp" else "highs"
    return allocate_ilp(curves, budget_bps, backend, rtt_s=rtt_s, note=note)
