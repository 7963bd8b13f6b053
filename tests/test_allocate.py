"""Allocation: frontier lookup, the paper's ILP (CBC and HiGHS) and brute force agree."""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from curves.allocate import (
    SOLVERS,
    Allocation,
    allocate,
    allocate_bruteforce,
    allocate_frontier,
    allocate_ilp,
    c_stdout_to_stderr,
)
from curves.frontier import application_frontier
from curves.utility import RTOL, ServiceCurve, UtilityStep, budget_limit

# PuLP 3.3 announces that PULP_CBC_CMD (its bundled CBC) goes away in PuLP 4, which needs
# Python 3.12; this project pins pulp<4.
pytestmark = pytest.mark.filterwarnings("ignore:PULP_CBC_CMD is deprecated:DeprecationWarning")

RTT = 0.020


def staircase(service: str, points: list[tuple[float, float]]) -> ServiceCurve:
    steps = tuple(UtilityStep(f"{service}-{i}", b, u, u) for i, (b, u) in enumerate(points))
    return ServiceCurve(service, RTT, steps)


CURVES = (
    staircase("front", [(0.0, 0.40), (12e6, 0.43), (27e6, 0.49), (335e6, 0.50)]),
    staircase("side", [(0.0, 0.40), (20e6, 0.45), (60e6, 0.52)]),
    staircase("motion", [(0.0, 0.22), (0.8e6, 0.40)]),
)


@st.composite
def instances(draw: st.DrawFn) -> tuple[list[ServiceCurve], float]:
    """2-6 services of 1-8 steps (bandwidth in whole bits/s, utility in 1e-4), and a budget.

    Half the budgets are the exact total of some combination, to probe the boundary.
    """
    curves = []
    for s in range(draw(st.integers(2, 6))):
        n = draw(st.integers(1, 8))
        gaps = draw(st.lists(st.integers(1, 10**9), min_size=n - 1, max_size=n - 1))
        gains = draw(st.lists(st.integers(1, 3000), min_size=n - 1, max_size=n - 1))
        bandwidth = np.cumsum([0, *gaps]).tolist()
        utility = np.cumsum([draw(st.integers(0, 5000)), *gains]).tolist()
        curves.append(
            staircase(
                f"s{s}", [(float(b), u / 1e4) for b, u in zip(bandwidth, utility, strict=True)]
            )
        )
    if draw(st.booleans()):
        combo = [c.steps[draw(st.integers(0, len(c.steps) - 1))] for c in curves]
        budget = sum(step.bandwidth_bps for step in combo)
    else:
        budget = float(draw(st.integers(0, 10**10)))
    return curves, budget


def check_feasible(allocation: Allocation, curves: list[ServiceCurve], budget: float) -> None:
    assert [c.service for c in allocation.services] == [c.service for c in curves]
    assert allocation.allocated_bps <= budget_limit(budget)
    assert allocation.utility == pytest.approx(
        sum(c.utility for c in allocation.services), abs=1e-12
    )
    assert allocation.fallback is None


@settings(max_examples=40, deadline=None)
@given(instance=instances())
def test_solvers_agree_on_the_optimum(instance: tuple[list[ServiceCurve], float]) -> None:
    curves, budget = instance
    frontier = application_frontier(curves)
    results = [allocate(curves, budget, RTT, solver, frontier) for solver in SOLVERS]
    for result in results:
        check_feasible(result, curves, budget)
        assert result.utility == pytest.approx(results[0].utility, abs=1e-9)
    if math.prod(len(c.steps) for c in curves) <= 5000:
        brute = allocate_bruteforce(curves, budget)
        assert results[0].utility == pytest.approx(brute.utility, abs=1e-9)


@settings(max_examples=200, deadline=None)
@given(instance=instances())
def test_frontier_equals_brute_force(instance: tuple[list[ServiceCurve], float]) -> None:
    curves, budget = instance
    if math.prod(len(c.steps) for c in curves) > 5000:
        curves = curves[:3]
    result = allocate(curves, budget, RTT)
    check_feasible(result, curves, budget)
    assert result.utility == pytest.approx(allocate_bruteforce(curves, budget).utility, abs=1e-9)


@pytest.mark.parametrize("backend", ["cbc", "highs"])
def test_ilp_tolerances_stay_within_the_budget(backend: str) -> None:
    # Found by hypothesis: with default tolerances HiGHS took s1-6, 1 bit/s (1 ppm) over.
    a = staircase("a", [(0.0, 0.0), (1.0, 1e-4), (2.0, 2e-4)])
    b = staircase("b", [*((float(i), i * 1e-4) for i in range(6)), (999001.0, 6e-4)])
    result = allocate_ilp([a, b], 999001.0, backend)
    assert result.allocated_bps <= 999001.0
    assert result.utility == pytest.approx(7e-4)


@pytest.mark.parametrize("solver", SOLVERS)
def test_known_allocation(solver: str) -> None:
    result = allocate(CURVES, 30e6, RTT, solver)
    assert [c.config for c in result.services] == ["front-2", "side-0", "motion-1"]
    assert result.utility == pytest.approx(0.49 + 0.40 + 0.40)
    assert result.solver == solver
    assert result.allocated_bps == pytest.approx(27.8e6)


def test_budget_on_the_boundary_is_feasible_for_all_solvers() -> None:
    budget = (27e6 + 0.8e6) * (1 + RTOL / 2)
    for solver in SOLVERS:
        assert allocate(CURVES, budget, RTT, solver).utility == pytest.approx(1.29)
    assert allocate_ilp(CURVES, 0.0, "highs").utility == pytest.approx(1.02)


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize(
    ("bandwidth", "rtt", "reason"),
    [
        (math.nan, RTT, "bandwidth is NaN"),
        (-1.0, RTT, "bandwidth is negative"),
        (math.inf, RTT, "bandwidth is infinite"),
        ("150", RTT, "bandwidth is not a number"),
        (None, RTT, "bandwidth is not a number"),
        (100e6, math.nan, "RTT is NaN"),
        (100e6, -0.001, "RTT is negative"),
        (100e6, math.inf, "RTT is infinite"),
        (100e6, 0.021, "RTT 21 ms exceeds the curves' 20 ms"),
    ],
)
def test_bad_readings_fall_back_on_vehicle(
    solver: str, bandwidth: object, rtt: object, reason: str
) -> None:
    result = allocate(CURVES, bandwidth, rtt, solver)  # type: ignore[arg-type]
    assert result.fallback == reason
    assert [c.config for c in result.services] == ["front-0", "side-0", "motion-0"]
    assert result.allocated_bps == 0.0
    assert result.utility == pytest.approx(1.02)
    json.dumps(result.to_dict(), allow_nan=False)


def test_rtt_below_the_curves_is_recorded_with_the_note() -> None:
    note = "RTT 18.5 ms between grid points: used 20 ms"
    result = allocate(CURVES, 30e6, 0.0185, note=note)
    assert result.rtt_s == 0.0185
    assert result.note == note
    assert result.fallback is None


def test_to_dict_shape() -> None:
    result = allocate(CURVES, 30e6, RTT)
    assert result.to_dict() == {
        "bandwidth_mbps": 30.0,
        "rtt_ms": 20.0,
        "solver": "frontier",
        "utility": result.utility,
        "services": [
            {"service": "front", "config": "front-2", "bandwidth_mbps": 27.0, "accuracy": 0.49},
            {"service": "side", "config": "side-0", "bandwidth_mbps": 0.0, "accuracy": 0.40},
            {"service": "motion", "config": "motion-1", "bandwidth_mbps": 0.8, "accuracy": 0.40},
        ],
    }
    noted = allocate(CURVES, 30e6, 0.0185, note="used 20 ms").to_dict()
    assert noted["note"] == "used 20 ms" and "fallback" not in noted
    fallback = allocate(CURVES, math.nan, RTT).to_dict()
    assert fallback["fallback"] == "bandwidth is NaN" and fallback["bandwidth_mbps"] is None


def test_c_stdout_goes_to_stderr_inside_and_comes_back(capfd: pytest.CaptureFixture[str]) -> None:
    print("before", flush=False)  # still buffered when the redirection starts
    with c_stdout_to_stderr():
        os.write(1, b"native banner\n")
    print("after", flush=True)
    os.write(1, b"native again\n")
    out, err = capfd.readouterr()
    assert out == "before\nafter\nnative again\n"
    assert err == "native banner\n"


def test_c_stdout_is_restored_when_the_solve_raises(capfd: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(RuntimeError), c_stdout_to_stderr():
        raise RuntimeError("solver failed")
    os.write(1, b"still stdout\n")
    assert capfd.readouterr().out == "still stdout\n"


def test_frontier_lookup_reuses_records_and_checks_its_curves() -> None:
    frontier = application_frontier(CURVES)
    first = allocate_frontier(frontier, CURVES, 30e6)
    assert allocate_frontier(frontier, list(CURVES), 30e6).services is first.services
    with pytest.raises(ValueError, match="different services"):
        allocate_frontier(frontier, CURVES[:2], 30e6)
    other = (staircase("front", [(0.0, 0.4)]), *CURVES[1:])
    with pytest.raises(ValueError, match="do not have"):
        allocate_frontier(frontier, other, 30e6)


def test_programming_errors_raise() -> None:
    with pytest.raises(ValueError):
        allocate(CURVES, 30e6, RTT, "cplex")
    with pytest.raises(ValueError):
        allocate((), 30e6, RTT)
    with pytest.raises(ValueError):
        allocate_ilp(CURVES, 30e6, "gurobi")
