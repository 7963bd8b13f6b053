"""Frontiers that stay small (epsilon, the stored cap) within a proven bound, and the exact
allocators (branch and bound, ILPs) checked against an offline optimum on the 2^K instance,
where utility is proportional to payload and the LP bound cannot prune."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest
from helpers import needs_compile
from hypothesis import given, settings
from hypothesis import strategies as st

from curves.allocate import FrontierPoints, allocate
from curves.frontier import ApplicationFrontier, application_frontier, small_frontier
from curves.knapsack import Knapsack
from curves.utility import ServiceCurve, UtilityStep, allowance

pytestmark = pytest.mark.vehicle  # the branch and bound is the vehicle's allocator

RTT = 0.02
GAIN_PER_BIT = 1e-7


def curve(service: str, points: list[tuple[float, float]]) -> ServiceCurve:
    steps = tuple(UtilityStep(f"{service}-{i}", b, u, u) for i, (b, u) in enumerate(points))
    return ServiceCurve(service, RTT, steps)


def two_to_the_k(k: int, seed: int = 13) -> list[ServiceCurve]:
    """Utility proportional to payload (whole bits/s): every subset of cloud steps is a
    frontier point, and every step is as efficient as any other."""
    rng = np.random.default_rng(seed)
    sizes = np.round(rng.uniform(1e6, 2e6, k))
    return [curve(f"s{i}", [(0.0, 0.3), (b, 0.3 + GAIN_PER_BIT * b)]) for i, b in enumerate(sizes)]


def brute_force(curves: list[ServiceCurve], budgets: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The optimum of every budget by enumerating every choice (small instances)."""
    bandwidth, utility = np.zeros(1), np.zeros(1)
    for c in curves:
        bandwidth = (bandwidth[:, None] + [s.bandwidth_bps for s in c.steps]).ravel()
        utility = (utility[:, None] + [s.utility for s in c.steps]).ravel()
    order = np.argsort(bandwidth, kind="stable")
    best = np.maximum.accumulate(utility[order])
    at = np.searchsorted(bandwidth[order], np.asarray(budgets), side="right") - 1
    return best[at]


def subset_sum_optimum(curves: list[ServiceCurve], budget: float) -> float:
    """The 2^K instance's optimum by dynamic programming over whole bits (a Python integer
    as the bitset of reachable totals): independent of every solver here."""
    reachable = 1
    for c in curves:
        reachable |= reachable << int(c.steps[1].bandwidth_bps)
    within = reachable & ((1 << (int(budget) + 1)) - 1)
    best_total = within.bit_length() - 1
    return sum(c.steps[0].utility for c in curves) + GAIN_PER_BIT * best_total


def lookup(
    curves: list[ServiceCurve], frontier: ApplicationFrontier, budgets: npt.ArrayLike
) -> list[float]:
    """What the vehicle's lookup returns (FrontierPoints: checked against the curves once)."""
    points = FrontierPoints(frontier, curves)
    return [points.best(b)[0] for b in np.asarray(budgets).tolist()]


def test_the_2_to_the_k_frontier_is_not_stored_and_the_branch_and_bound_is_exact() -> None:
    curves = two_to_the_k(14)
    exact = application_frontier(curves)
    assert len(exact) > 16_000  # 2^14 = 16,384 less rounding ties: nothing bounds it
    assert small_frontier(curves, 0.0, 512) is None  # a bundle stores none for it
    budgets = np.linspace(0.0, 30e6, 197)
    optimum = brute_force(curves, budgets)
    knapsack = Knapsack(curves)
    for budget, best in zip(budgets.tolist(), optimum.tolist(), strict=True):
        solution = knapsack.solve(budget)
        assert solution.proved and solution.bandwidth_bps <= budget
        assert best - allowance(best) <= solution.utility <= best + 1e-12, budget
    exact_got = np.array(lookup(curves, exact, budgets))
    assert (optimum - exact_got <= np.array([allowance(o, 0.0, 14) for o in optimum])).all()


@pytest.mark.parametrize(("k", "budget_share"), [(20, 0.47), (20, 0.8), (24, 0.31)])
def test_the_branch_and_bound_proves_the_2_to_the_k_optimum(k: int, budget_share: float) -> None:
    """Meet in the middle: 2 x 2^(K/2) partial choices, within the work limit at K = 24."""
    curves = two_to_the_k(k)
    budget = float(round(budget_share * sum(c.steps[1].bandwidth_bps for c in curves)))
    solution = Knapsack(curves).solve(budget)
    optimum = subset_sum_optimum(curves, budget)
    assert solution.proved and solution.bandwidth_bps <= budget
    assert solution.utility == pytest.approx(optimum, abs=allowance(optimum))
    assert solution.nodes <= 3 * 2 ** (k // 2 + 1)  # both halves, and their join


@pytest.mark.parametrize("seed", [13, 14])
def test_at_48_services_the_work_limit_gives_a_proven_bound(seed: int) -> None:
    """Where the work limit is reached, the answer is feasible and below the offline optimum,
    and the bound it reports is above it."""
    curves = two_to_the_k(48, seed)
    budget = float(round(0.47 * sum(c.steps[1].bandwidth_bps for c in curves)))
    solution = Knapsack(curves).solve(budget)
    optimum = subset_sum_optimum(curves, budget)
    assert not solution.proved and solution.bandwidth_bps <= budget
    assert solution.utility <= optimum + 1e-12 <= solution.bound + 2e-12
    result = allocate(curves, budget, RTT)
    assert result.bound == solution.bound and result.utility == solution.utility
    assert result.note is not None and "work limit" in result.note


@needs_compile
@pytest.mark.parametrize("solver", ["pulp", "highs"])
def test_the_ilps_give_the_brute_force_optimum_on_the_14_service_instance(solver: str) -> None:
    """CBC returned up to 9.9e-6 and HiGHS 9e-7 below the optimum here before the proof solve."""
    curves = two_to_the_k(14)
    budgets = np.linspace(1e6, 25e6, 4)
    for budget, optimum in zip(budgets, brute_force(curves, budgets), strict=True):
        got = allocate(curves, budget, RTT, solver).utility
        assert optimum - allowance(optimum) <= got <= optimum + 1e-12, budget


@st.composite
def instances(draw: st.DrawFn) -> tuple[list[ServiceCurve], float]:
    curves = []
    for s in range(draw(st.integers(1, 5))):
        n = draw(st.integers(1, 5))
        gaps = draw(st.lists(st.integers(1, 10**8), min_size=n - 1, max_size=n - 1))
        b = np.cumsum([0.0, *gaps])
        u = np.cumsum(
            [
                draw(st.floats(0.0, 1.0)),
                *draw(st.lists(st.floats(1e-3, 0.5), min_size=n - 1, max_size=n - 1)),
            ]
        )
        curves.append(curve(f"s{s}", list(zip(b.tolist(), u.tolist(), strict=True))))
    return curves, draw(st.sampled_from([0.0, 1e-3, 0.01, 0.1, 0.5]))


@settings(max_examples=150, deadline=None)
@given(instance=instances(), cap=st.sampled_from([None, 2, 3, 8]))
def test_an_epsilon_frontier_is_within_epsilon_of_brute_force(
    instance: tuple[list[ServiceCurve], float], cap: int | None
) -> None:
    curves, epsilon = instance
    frontier = (
        application_frontier(curves, epsilon)
        if cap is None
        else small_frontier(curves, epsilon, cap)
    )
    if frontier is None:  # a merge kept more points than the cap: a bundle stores none
        assert cap is not None
        return
    assert cap is None or len(frontier) <= cap
    assert frontier.epsilon == epsilon
    top = sum(c.steps[-1].bandwidth_bps for c in curves)
    budgets = np.concatenate([np.linspace(0.0, top * 1.1, 101), frontier.bandwidth_bps])
    optimum = brute_force(curves, budgets)
    got = np.array(lookup(curves, frontier, budgets))
    bound = np.array([allowance(o, frontier.epsilon, len(curves)) for o in optimum])
    assert (got <= optimum + 1e-12).all()
    assert (optimum - got <= bound).all()
    knapsack = Knapsack(curves)
    for budget, best in zip(budgets.tolist(), optimum.tolist(), strict=True):
        solution = knapsack.solve(budget, FrontierPoints(frontier, curves).indices(budget))
        assert solution.proved and solution.bandwidth_bps <= budget
        assert solution.utility == pytest.approx(best, abs=allowance(best))
