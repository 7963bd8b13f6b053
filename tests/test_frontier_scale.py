"""Issue 13: frontiers that stay small (epsilon, cap) within a proven bound, and ILPs that are
exact, checked against brute force on a 2^K instance."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from curves.allocate import FrontierPoints, allocate
from curves.frontier import ApplicationFrontier, application_frontier, cap_epsilon
from curves.utility import ServiceCurve, UtilityStep, allowance

RTT = 0.02


def curve(service: str, points: list[tuple[float, float]]) -> ServiceCurve:
    steps = tuple(UtilityStep(f"{service}-{i}", b, u, u) for i, (b, u) in enumerate(points))
    return ServiceCurve(service, RTT, steps)


def two_to_the_k(k: int, seed: int = 13) -> list[ServiceCurve]:
    """Utility proportional to payload: every subset of cloud steps is a frontier point."""
    rng = np.random.default_rng(seed)
    sizes = rng.uniform(1e6, 2e6, k)
    return [curve(f"s{i}", [(0.0, 0.3), (b, 0.3 + 1e-7 * b)]) for i, b in enumerate(sizes)]


def brute_force(curves: list[ServiceCurve], budgets: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The optimum of every budget by enumerating every choice (small instances)."""
    bandwidth, utility = np.zeros(1), np.zeros(1)
    for c in curves:
        bandwidth = (bandwidth[:, None] + [s.bandwidth_bps for s in c.steps]).ravel()
        utility = (utility[:, None] + [s.utility for s in c.steps]).ravel()
    order = np.argsort(bandwidth, kind="stable")
    best = np.maximum.accumulate(utility[order])
    at = np.searchsorted(bandwidth[order], np.asarray(budgets) * (1 + 1e-9), side="right") - 1
    return best[at]


def lookup(
    curves: list[ServiceCurve], frontier: ApplicationFrontier, budgets: npt.ArrayLike
) -> list[float]:
    """What the vehicle's lookup returns (FrontierPoints: checked against the curves once)."""
    points = FrontierPoints(frontier, curves)
    return [points.best(b)[0] for b in np.asarray(budgets).tolist()]


def test_the_2_to_the_k_instance_builds_within_the_cap_and_allocates_within_epsilon() -> None:
    curves = two_to_the_k(14)
    exact = application_frontier(curves)
    assert len(exact) > 16_000  # 2^14 = 16,384 less rounding ties: nothing bounds it
    capped = application_frontier(curves, max_points=512)
    assert capped.capped and len(capped) <= 512
    assert capped.epsilon == pytest.approx(cap_epsilon(curves, 512))
    budgets = np.linspace(0.0, 30e6, 997)
    optimum = brute_force(curves, budgets)
    got = np.array(lookup(curves, capped, budgets))
    assert (got <= optimum + 1e-12).all()
    assert (optimum - got <= np.array([allowance(o, capped.epsilon, 14) for o in optimum])).all()
    assert (optimum - got).max() > 0.0  # approximate indeed
    exact_got = np.array(lookup(curves, exact, budgets))
    assert (optimum - exact_got <= np.array([allowance(o, 0.0, 14) for o in optimum])).all()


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
        b = np.cumsum([0.0, *draw(st.lists(st.floats(1.0, 1e8), min_size=n - 1, max_size=n - 1))])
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
    frontier = application_frontier(curves, epsilon, cap)
    assert cap is None or len(frontier) <= cap
    assert frontier.epsilon >= epsilon and frontier.capped == (frontier.epsilon > epsilon)
    top = sum(c.steps[-1].bandwidth_bps for c in curves)
    budgets = np.concatenate([np.linspace(0.0, top * 1.1, 101), frontier.bandwidth_bps])
    optimum = brute_force(curves, budgets)
    got = np.array(lookup(curves, frontier, budgets))
    bound = np.array([allowance(o, frontier.epsilon, len(curves)) for o in optimum])
    assert (got <= optimum + 1e-12).all()
    assert (optimum - got <= bound).all()
