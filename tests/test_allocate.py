"""Allocation: frontier lookup, the paper's ILP (CBC and HiGHS) and brute force agree."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap
from decimal import Decimal
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from helpers import ANY_READING, allocate_bruteforce
from hypothesis import given, settings
from hypothesis import strategies as st

import curves.allocate
import curves.solvers
from curves.allocate import SOLVERS, Allocation, FrontierPoints, allocate, as_float
from curves.compile import Compilation
from curves.errors import SolverError
from curves.frontier import application_frontier
from curves.solvers import ILP_TIME_LIMIT_S, allocate_ilp
from curves.utility import ServiceCurve, UtilityStep

RTT = 0.020


def staircase(service: str, points: list[tuple[float, float]]) -> ServiceCurve:
    steps = tuple(UtilityStep(f"{service}-{i}", b, u, u) for i, (b, u) in enumerate(points))
    return ServiceCurve(service, RTT, steps)


CURVES = (
    staircase("front", [(0.0, 0.40), (12e6, 0.43), (27e6, 0.49), (335e6, 0.50)]),
    staircase("side", [(0.0, 0.40), (20e6, 0.45), (60e6, 0.52)]),
    staircase("motion", [(0.0, 0.22), (0.8e6, 0.40)]),
)


BOUNDARY_KS = (-2.0, -1.01, -0.01, 0.0, 0.01, 0.5, 1.01, 2.5)
"""Budgets total / (1 + k * 1e-9): the total fits for k <= 0 and does not for k > 0, by as
little as 1e-11 of it (k = -0.01, 0.01), far inside any ILP solver's own tolerance: the budget
is strict (sum x b_c <= B, the paper's constraint)."""


def on_the_boundary(total: float, k: float) -> float:
    return total / (1 + k * 1e-9)


@st.composite
def instances(draw: st.DrawFn) -> tuple[list[ServiceCurve], float]:
    """2-6 services of 1-8 steps (bandwidth in whole bits/s, utility in 1e-4), and a budget.

    Three budgets in four sit on the boundary of some combination's total (BOUNDARY_KS).
    Services are often twins of the one before (as five cameras are: every choice comes in
    permutations), and steps are often a few bits/s, tiny next to a budget of up to 1e10.
    """
    curves: list[ServiceCurve] = []
    for s in range(draw(st.integers(2, 6))):
        if curves and draw(st.integers(0, 3)) == 0:
            twin = [(step.bandwidth_bps, step.utility) for step in curves[-1].steps]
            curves.append(staircase(f"s{s}", twin))
            continue
        n = draw(st.integers(1, 8))
        gap = st.one_of(st.integers(1, 10**9), st.integers(1, 10))
        gaps = draw(st.lists(gap, min_size=n - 1, max_size=n - 1))
        gains = draw(st.lists(st.integers(1, 3000), min_size=n - 1, max_size=n - 1))
        bandwidth = np.cumsum([0, *gaps]).tolist()
        utility = np.cumsum([draw(st.integers(0, 5000)), *gains]).tolist()
        curves.append(
            staircase(
                f"s{s}", [(float(b), u / 1e4) for b, u in zip(bandwidth, utility, strict=True)]
            )
        )
    if draw(st.integers(0, 3)) > 0:
        combo = [c.steps[draw(st.integers(0, len(c.steps) - 1))] for c in curves]
        total = sum(step.bandwidth_bps for step in combo)
        budget = on_the_boundary(total, draw(st.sampled_from(BOUNDARY_KS)))
    else:
        budget = float(draw(st.one_of(st.integers(0, 10**10), st.just(10**10))))
    return curves, budget


def check_feasible(allocation: Allocation, curves: list[ServiceCurve], budget: float) -> None:
    assert [c.service for c in allocation.services] == [c.service for c in curves]
    assert allocation.allocated_bps <= budget
    assert allocation.utility == pytest.approx(
        sum(c.utility for c in allocation.services), abs=1e-12
    )
    assert allocation.fallback is None


@settings(max_examples=60, deadline=None)
@given(instance=instances())
def test_solvers_agree_on_the_optimum(instance: tuple[list[ServiceCurve], float]) -> None:
    """Same utility and the same (cheapest) bandwidth from every solver; none raises."""
    curves, budget = instance
    frontier = application_frontier(curves)
    results = [allocate(curves, budget, RTT, solver, frontier) for solver in SOLVERS]
    for result in results:
        check_feasible(result, curves, budget)
        assert result.utility == pytest.approx(results[0].utility, abs=1e-9)
        assert result.allocated_bps == pytest.approx(results[0].allocated_bps, rel=1e-9)
    if math.prod(len(c.steps) for c in curves) <= 5000:
        brute = allocate_bruteforce(curves, budget)
        assert results[0].utility == pytest.approx(brute.utility, abs=1e-9)
        assert results[0].allocated_bps == brute.allocated_bps


@settings(max_examples=200, deadline=None)
@given(instance=instances())
def test_frontier_equals_brute_force(instance: tuple[list[ServiceCurve], float]) -> None:
    curves, budget = instance
    if math.prod(len(c.steps) for c in curves) > 5000:
        curves = curves[:3]
    result = allocate(curves, budget, RTT)
    check_feasible(result, curves, budget)
    assert result.utility == pytest.approx(allocate_bruteforce(curves, budget).utility, abs=1e-9)


@pytest.mark.parametrize("backend", ["pulp", "highs"])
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


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("k", BOUNDARY_KS)
def test_budget_on_the_boundary(solver: str, k: float) -> None:
    """front-2 + motion-1 (27.8 Mbps, utility 1.29) fits B exactly when k <= 0 (B >= 27.8
    Mbps); otherwise the best is side-1 + motion-1 (20.8 Mbps, 1.25)."""
    result = allocate(CURVES, on_the_boundary(27e6 + 0.8e6, k), RTT, solver)
    if k <= 0:
        assert [c.config for c in result.services] == ["front-2", "side-0", "motion-1"]
        assert result.utility == pytest.approx(1.29)
    else:
        assert [c.config for c in result.services] == ["front-0", "side-1", "motion-1"]
        assert result.utility == pytest.approx(1.25)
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
        (True, RTT, "bandwidth is not a number"),
        (np.array([30e6, 1.0]), RTT, "bandwidth is not a number"),
        (np.array([30e6]), RTT, "bandwidth is not a number"),
        (Decimal("NaN"), RTT, "bandwidth is NaN"),
        (Decimal("sNaN"), RTT, "bandwidth is not a number"),
        (10**400, RTT, "bandwidth is not a number"),
        (1j, RTT, "bandwidth is not a number"),
        (100e6, np.bool_(False), "RTT is not a number"),
        (100e6, Decimal("-1"), "RTT is negative"),
        (100e6, 0.020 * (1 + 2e-9), "RTT 20 ms exceeds the curves' 20 ms"),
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


@pytest.mark.parametrize(
    "number",
    [
        30e6,
        30_000_000,
        np.float64(30e6),
        np.float32(30e6),
        np.int64(30_000_000),
        Decimal("30000000"),
        Fraction(30_000_000),
        np.array(30e6),
    ],
)
def test_numbers_of_any_kind_are_readings(number: object) -> None:
    result = allocate(CURVES, number, RTT)  # type: ignore[arg-type]
    assert result.fallback is None and result.utility == pytest.approx(1.29)
    assert as_float(number) == pytest.approx(30e6, rel=1e-7)


def test_an_rtt_equal_to_the_curves_within_the_tolerance_uses_them() -> None:
    for rtt in (RTT * (1 + 0.5e-9), RTT * (1 - 0.5e-9)):
        assert allocate(CURVES, 30e6, rtt).fallback is None
    at_zero = [ServiceCurve(c.service, 0.0, c.steps) for c in CURVES]
    assert allocate(at_zero, 30e6, 1e-13).fallback is None
    assert allocate(at_zero, 30e6, 1e-9).fallback == "RTT 1e-06 ms exceeds the curves' 0 ms"


@settings(max_examples=150, deadline=None)
@given(bandwidth=ANY_READING, rtt=ANY_READING)
def test_allocate_answers_any_reading(bandwidth: object, rtt: object) -> None:
    """Whatever the readings, an allocation (never an exception): one rule for what is a
    number (`as_float`), shared with Bundle.allocate."""
    points = FrontierPoints(application_frontier(CURVES), CURVES)
    for result in (
        allocate(CURVES, bandwidth, rtt),
        allocate(CURVES, bandwidth, rtt, points=points),
    ):
        json.dumps(result.to_dict(), allow_nan=False)
        assert len(result.services) == len(CURVES)
        number = as_float(bandwidth)
        if isinstance(bandwidth, (bool, np.bool_, str, bytes)):
            assert number is None
        if result.fallback is None:
            assert number is not None and 0 <= number < math.inf
            assert result.allocated_bps <= number
        else:
            assert result.allocated_bps == 0.0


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
        "solver": "bnb",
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


def test_frontier_lookup_reuses_records_and_checks_its_curves() -> None:
    frontier = application_frontier(CURVES)
    points = FrontierPoints(frontier, CURVES)
    first = allocate(CURVES, 30e6, RTT, "frontier", frontier=frontier, points=points)
    assert allocate(list(CURVES), 30e6, RTT, "frontier", points=points).services is first.services
    fallback = allocate(CURVES, math.nan, RTT, points=points)
    assert fallback.services is points.on_vehicle[1]  # the fallback reuses them too
    assert not hasattr(curves.allocate, "_POINTS")  # no hidden module-level cache
    with pytest.raises(ValueError, match="different services"):
        allocate(CURVES[:2], 30e6, RTT, frontier=frontier)
    other = (staircase("front", [(0.0, 0.4)]), *CURVES[1:])
    with pytest.raises(ValueError, match="do not have"):
        allocate(other, 30e6, RTT, frontier=frontier)
    with pytest.raises(ValueError, match="another frontier"):
        allocate(CURVES, 30e6, RTT, frontier=application_frontier(CURVES), points=points)
    with pytest.raises(ValueError, match="other curves"):
        allocate(other, 30e6, RTT, points=points)


def test_a_frontier_of_other_curves_is_refused() -> None:
    """Same services and step counts, but other bandwidths or another RTT: an error, not a
    wrong answer."""
    frontier = application_frontier(CURVES)
    cheaper = (staircase("front", [(0.0, 0.40), (1e6, 0.43), (2e6, 0.49), (3e6, 0.50)]),)
    with pytest.raises(ValueError, match="bandwidth is not the sum of the steps it chooses"):
        allocate(cheaper + CURVES[1:], 30e6, RTT, frontier=frontier)
    later = [ServiceCurve(c.service, 0.060, c.steps) for c in CURVES]
    with pytest.raises(ValueError, match="frontier is for RTT 20 ms, the curves for 60 ms"):
        allocate(later, 30e6, 0.060, frontier=frontier)


# --- the reference bundle's reproductions -------------------------------------------------


@pytest.fixture(scope="module")
def reference(reference_compilation: Compilation) -> Compilation:
    """The six services of artifacts/reference/ at the default settings (0-200 ms)."""
    return reference_compilation


def test_wrong_frontier_from_the_reference_bundle_is_refused(reference: Compilation) -> None:
    with pytest.raises(ValueError, match="frontier is for RTT 60 ms, the curves for 20 ms"):
        allocate(reference.curves[20], 150e6, 0.02, frontier=reference.frontiers[60])


def test_highs_does_not_hang_on_a_frontier_total(tmp_path: Path) -> None:
    """Found in review: Bundle.allocate(9515.967084438349, 20, "highs") on the reference
    bundle spun for minutes (HiGHS looping inside one solve), at the total of a frontier point.
    The same point's total now (whole bits/s): every solver gives its utility. In a
    subprocess, so a hang fails the test instead of stopping the suite."""
    script = textwrap.dedent(
        f"""
        import math, sys
        sys.path.insert(0, {str(Path(__file__).parents[1])!r})
        from conftest import read_reference_tables
        from curves.build import write_bundle
        from curves.bundle import Bundle
        from curves.compile import Settings, compile_rows
        rows, accuracy = read_reference_tables()
        path = {str(tmp_path / "ref.curves.zip")!r}
        write_bundle(path, compile_rows(rows, accuracy, Settings()), [])
        bundle = Bundle.load(path)
        frontier = bundle.frontier(20)
        point = int(abs(frontier.bandwidth_bps - 9515.967084438349e6).argmin())
        total = float(frontier.bandwidth_bps[point])
        mbps = total / 1e6 if total / 1e6 * 1e6 >= total else math.nextafter(total / 1e6, 2e9)
        print(frontier.utility[point])
        for solver in ("frontier", "bnb", "highs", "pulp"):
            print(bundle.allocate(mbps, 20, solver).utility)
        """
    )
    try:
        done = subprocess.run(
            [sys.executable, "-c", script], capture_output=True, text=True, timeout=60
        )
    except subprocess.TimeoutExpired:
        pytest.fail("allocating a frontier total at 20 ms did not finish in 60 s")
    assert done.returncode == 0, done.stderr
    point, *solved = map(float, done.stdout.split())
    assert point == pytest.approx(3.0355)
    assert solved == pytest.approx([point] * 4, abs=1e-9)


@pytest.mark.parametrize(
    ("rtt_ms", "budget_bps"),
    [
        (11, 520405251.53118414),
        (38, 264801639.06830463),
        (77, 151434789.8951105),
        (72, 11326169503.169918),
    ],
)
def test_highs_solves_quietly_where_it_failed(
    reference: Compilation, capfd: pytest.CaptureFixture[str], rtt_ms: int, budget_bps: float
) -> None:
    """Found in review: with a bandwidth unit of 1e-10 of the budget, explicit zeros or
    presolve, HiGHS 1.16 ended these first solves in "Solve error", or printed a line to the
    C-level stdout (the last). Each now gives the frontier's optimum, and stdout stays empty."""
    curves, frontier = reference.curves[rtt_ms], reference.frontiers[rtt_ms]
    want = allocate(curves, budget_bps, rtt_ms / 1e3, frontier=frontier)
    got = allocate(curves, budget_bps, rtt_ms / 1e3, "highs")
    assert got.utility == pytest.approx(want.utility, abs=1e-9)
    assert got.allocated_bps == pytest.approx(want.allocated_bps, rel=1e-12)
    assert capfd.readouterr().out == ""


@pytest.mark.parametrize("k", [0.7, 1.0, 1.5, 2.5, -0.99, 0.99, 1.01])
@pytest.mark.parametrize("solver", ["pulp", "highs"])
def test_ilps_follow_the_shared_budget_rule_on_the_reference_bundle(
    reference: Compilation, solver: str, k: float
) -> None:
    """Found in review: at budgets total / (1 + k * 1e-9), k in 0.7..2.5, HiGHS returned lower
    optima and CBC raised "chose ... over the budget" (when the budget had a tolerance)."""
    curves, frontier = reference.curves[20], reference.frontiers[20]
    for point in (10, 40, 95, len(frontier) - 1):
        budget = on_the_boundary(float(frontier.bandwidth_bps[point]), k)
        want = allocate(curves, budget, 0.02, frontier=frontier)
        got = allocate(curves, budget, 0.02, solver)
        assert got.utility == pytest.approx(want.utility, abs=1e-9)
        assert got.allocated_bps == pytest.approx(want.allocated_bps, rel=1e-9)
        assert got.allocated_bps <= budget


@pytest.mark.parametrize("solver", SOLVERS)
def test_tiny_steps_next_to_a_big_one(solver: str) -> None:
    """Found in review: one 1e10 bit/s step and five 5 bit/s steps (HiGHS drops coefficients
    below 1e-9 of B). At B = 1e10 + 10 bits/s the big step and two small ones fit (1.2), not
    all five (1.5); at B = 1e10 the big one alone (1.0), not one small one more."""
    big = staircase("big", [(0.0, 0.0), (1e10, 1.0)])
    small = [staircase(f"small{i}", [(0.0, 0.0), (5.0, 0.1)]) for i in range(5)]
    for budget, utility in ((1e10 + 10, 1.2), (1e10, 1.0)):
        result = allocate([big, *small], budget, RTT, solver)
        brute = allocate_bruteforce([big, *small], budget)
        assert result.utility == pytest.approx(brute.utility) == pytest.approx(utility)
        assert result.allocated_bps == brute.allocated_bps <= budget


@pytest.mark.parametrize("solver", SOLVERS)
def test_no_bandwidth_for_a_gain_of_rounding_noise(reference: Compilation, solver: str) -> None:
    """Found in review: at RTT 0 the 1003 Mbps choice beat the 442 Mbps one by 4.4e-16 (sums
    in another order), so the car was granted 561 Mbps that buy nothing. Every solver returns
    the cheapest of the optima."""
    result = allocate(reference.curves[0], 1003.0197773725919e6, 0.0, solver)
    assert result.allocated_bps == pytest.approx(442.1920021459105e6)
    assert result.utility == pytest.approx(2.9745)


def test_rounding_noise_ties_go_to_the_cheapest() -> None:
    a = staircase("a", [(0.0, 0.1), (100.0, 0.4)])
    b = staircase("b", [(0.0, 0.2), (10.0, 0.5)])  # 0.1 + 0.5 < 0.4 + 0.2 by 1e-16
    for solver in SOLVERS:
        assert allocate([a, b], 100.0, RTT, solver).allocated_bps == 10.0
    assert allocate_bruteforce([a, b], 100.0).allocated_bps == 10.0


# --- solver failures ----------------------------------------------------------------------


@pytest.mark.parametrize("solver", ["pulp", "highs"])
def test_a_solve_without_a_proven_optimum_is_an_error(solver: str) -> None:
    """A solve that stops on its time limit (here at once) is a SolverError, never its
    incumbent: CBC reports that as status Not Solved, or Optimal with solution status
    Integer Feasible ("Solution Found"); HiGHS as "Time limit reached"."""
    with pytest.raises(SolverError, match=f"^{solver}.* time limit of 0 s") as raised:
        allocate_ilp(CURVES, 30e6, solver, time_limit_s=0.0)
    assert "Optimal" not in str(raised.value)


def test_cbc_stopped_on_time_is_not_called_optimal(monkeypatch: pytest.MonkeyPatch) -> None:
    """PuLP reports CBC's "Stopped on time" with an incumbent as status Optimal, solution
    Integer Feasible (with 24 identical services, in 5 of 30 calls): an error that says so."""
    import pulp

    def stopped(problem: pulp.LpProblem, solver: object = None) -> int:
        problem.assignStatus(pulp.LpStatusOptimal, pulp.LpSolutionIntegerFeasible)
        return pulp.LpStatusOptimal

    monkeypatch.setattr(pulp.LpProblem, "solve", stopped)
    with pytest.raises(SolverError, match="stopped at its time limit of 60 s") as raised:
        allocate_ilp(CURVES, 30e6, "pulp")
    assert "Optimal" not in str(raised.value)


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("budget", [5e-324, 1e-300, 1.0, 1e300])
def test_extreme_budgets(solver: str, budget: float) -> None:
    """Found by hypothesis: a subnormal budget made the ILP's bandwidth unit 0."""
    result = allocate(CURVES, budget, RTT, solver)
    want = allocate_bruteforce(CURVES, budget)
    assert result.utility == pytest.approx(want.utility) and result.fallback is None
    assert result.allocated_bps == want.allocated_bps


def test_the_solvers_get_a_time_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    """The ILPs' wall-clock limit guards against a looping solver; read per call."""
    assert ILP_TIME_LIMIT_S > 0
    monkeypatch.setattr(curves.solvers, "ILP_TIME_LIMIT_S", 0.0)  # the default, read per call
    for solver in ("pulp", "highs"):
        with pytest.raises(SolverError):
            allocate(CURVES, 30e6, RTT, solver)


def test_cuts_are_bounded() -> None:
    """An allocation takes at least two solves (the optimum, then the cheapest of its ties),
    more when an answer is cut off (k = 1.01: the total misses the limit by 1e-11 of it).
    Past ILP_MAX_SOLVES that is a SolverError, not a wrong answer."""
    with pytest.raises(SolverError, match="no exact optimum after 1 solves"):
        allocate_ilp(CURVES, on_the_boundary(27.8e6, 1.01), "pulp", max_solves=1)


def test_programming_errors_raise() -> None:
    with pytest.raises(ValueError):
        allocate(CURVES, 30e6, RTT, "cplex")
    with pytest.raises(ValueError):
        allocate((), 30e6, RTT)
    with pytest.raises(ValueError):
        allocate_ilp(CURVES, 30e6, "gurobi")
