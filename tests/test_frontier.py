"""The application frontier: exact Pareto set of one step per service."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from helpers import ReferenceTables
from hypothesis import given, settings
from hypothesis import strategies as st

from curves.compile import Settings, compile_rows
from curves.frontier import ApplicationFrontier, application_frontier
from curves.utility import (
    UTILITY_TOL,
    Candidate,
    ServiceCurve,
    UtilityStep,
    service_curve,
    utility_threshold,
)

RTT = 0.020


def staircase(service: str, points: list[tuple[float, float]]) -> ServiceCurve:
    """A service curve from (bandwidth, utility) steps, the first at bandwidth 0."""
    steps = tuple(UtilityStep(f"{service}-{i}", b, u, u) for i, (b, u) in enumerate(points))
    return ServiceCurve(service, RTT, steps)


@st.composite
def service_curves(
    draw: st.DrawFn, max_services: int = 4, max_steps: int = 5
) -> list[ServiceCurve]:
    """Random staircases with integer bandwidths and utilities in 1/1024: sums are exact."""
    curves = []
    for s in range(draw(st.integers(1, max_services))):
        n = draw(st.integers(1, max_steps))
        bandwidth = np.cumsum(
            [0, *draw(st.lists(st.integers(1, 10**8), min_size=n - 1, max_size=n - 1))]
        )
        utility = np.cumsum(
            [
                draw(st.integers(0, 1024)),
                *draw(st.lists(st.integers(1, 512), min_size=n - 1, max_size=n - 1)),
            ]
        )
        curves.append(
            staircase(
                f"s{s}", [(float(b), u / 1024) for b, u in zip(bandwidth, utility, strict=True)]
            )
        )
    return curves


def pareto_by_enumeration(curves: list[ServiceCurve]) -> list[tuple[float, float]]:
    points = sorted(
        (sum(s.bandwidth_bps for s in combo), -sum(s.utility for s in combo))
        for combo in itertools.product(*(c.steps for c in curves))
    )
    frontier: list[tuple[float, float]] = []
    for b, negative_u in points:
        if not frontier or -negative_u > frontier[-1][1]:
            frontier.append((b, -negative_u))
    return frontier


@settings(max_examples=150, deadline=None)
@given(curves=service_curves())
def test_frontier_equals_enumeration(curves: list[ServiceCurve]) -> None:
    frontier = application_frontier(curves)
    assert list(zip(frontier.bandwidth_bps.tolist(), frontier.utility.tolist(), strict=True)) == (
        pareto_by_enumeration(curves)
    )
    assert (np.diff(frontier.bandwidth_bps) > 0).all()
    assert (np.diff(frontier.utility) > 0).all()
    assert frontier.choice[0].tolist() == [0] * len(curves)  # all on-vehicle at bandwidth 0
    assert frontier.rtt_s == RTT
    for b, u, row in zip(frontier.bandwidth_bps, frontier.utility, frontier.choice, strict=True):
        steps = [c.steps[i] for c, i in zip(curves, row, strict=True)]
        assert sum(s.bandwidth_bps for s in steps) == b
        assert sum(s.utility for s in steps) == u


def test_paper_like_frontier() -> None:
    # Front camera: ED1 on the vehicle, ED4 with JPEG q90 input, ED4 raw input; motion: MTR.
    front = [
        Candidate("ed1-vehicle", 0.0, 135.6, 0.401, 0.401, True),
        Candidate("ed4-input-jpeg90", 1.63e6, 70.5, 0.487, 0.487, False),
        Candidate("ed4-input-raw", 25.17e6, 55.0, 0.492, 0.492, False),
    ]
    motion = [
        Candidate("motioncnn-vehicle", 0.0, 241.77, 0.2213, 0.2213, True),
        Candidate("mtr-cloud", 0.1462e6, 45.86, 0.3995, 0.3995, False),
    ]
    curves = [
        service_curve("front", front, RTT * 1e3, 150.0),
        service_curve("motion", motion, RTT * 1e3, 250.0),
    ]
    frontier = application_frontier(curves)
    # b_c rounded up to whole bits/s
    mtr = math.ceil(0.1462e6 / (0.250 - 0.04586 - RTT))
    jpeg = math.ceil(1.63e6 / (0.150 - 0.0705 - RTT))
    raw = math.ceil(25.17e6 / (0.150 - 0.055 - RTT))
    assert frontier.bandwidth_bps.tolist() == [0.0, mtr, mtr + jpeg, mtr + raw]
    np.testing.assert_allclose(frontier.utility, [0.6223, 0.8005, 0.8865, 0.8915])
    assert frontier.choice.tolist() == [[0, 0], [0, 1], [1, 1], [2, 1]]
    assert frontier.services == ("front", "motion")
    assert frontier.best_within(1e6) == 1  # MTR first: small input, big gain
    assert frontier.bandwidth_mbps[1] == pytest.approx(mtr / 1e6)


def test_best_within_is_strict() -> None:
    """A point fits a budget when its total is <= B, exactly (the paper's sum x b_c <= B)."""
    frontier = application_frontier([staircase("a", [(0.0, 0.1), (100.0, 0.2), (300.0, 0.5)])])
    assert frontier.best_within(0.0) == 0
    assert frontier.best_within(99.0) == 0
    assert frontier.best_within(100.0) == 1
    assert frontier.best_within(math.nextafter(100.0, 0.0)) == 0
    assert frontier.best_within(math.inf) == 2
    for bad in (math.nan, -1.0):
        with pytest.raises(ValueError):
            frontier.best_within(bad)


def test_frontier_is_read_only() -> None:
    frontier = application_frontier([staircase("a", [(0.0, 0.1), (100.0, 0.2)])])
    with pytest.raises(ValueError):
        frontier.bandwidth_bps[0] = 1.0
    assert len(frontier) == 2


@pytest.mark.parametrize(
    "curves",
    [
        [],
        [staircase("a", [(0.0, 0.1)]), staircase("a", [(0.0, 0.1)])],
        [staircase("a", [(0.0, 0.1)]), ServiceCurve("b", 0.03, (UtilityStep("v", 0.0, 0.1, 0.1),))],
    ],
)
def test_frontier_rejects_inconsistent_curves(curves: list[ServiceCurve]) -> None:
    with pytest.raises(ValueError):
        application_frontier(curves)


@pytest.mark.parametrize(
    ("bandwidth", "utility", "choice"),
    [
        ([1.0, 2.0], [0.1, 0.2], [[0], [1]]),  # does not start at 0
        ([0.0, 0.0], [0.1, 0.2], [[0], [1]]),  # bandwidth not increasing
        ([0.0, 1.0], [0.2, 0.2], [[0], [1]]),  # utility not increasing
        ([0.0, 1.0], [0.1, 0.2], [[0, 0], [1, 0]]),  # choice of the wrong shape
        ([0.0, 1.0], [0.1, 0.2], [[0], [-1]]),
        ([0.0, math.inf], [0.1, 0.2], [[0], [1]]),
        ([0.0, 1.0], [0.1, 0.1 + 1e-13], [[0], [1]]),  # a gain within the tolerance
        ([0.0, 1.0], [1e3, 1e3 + 1e-10], [[0], [1]]),  # relative to |utility| above 1
    ],
)
def test_frontier_validates_its_arrays(
    bandwidth: list[float], utility: list[float], choice: list[list[int]]
) -> None:
    with pytest.raises(ValueError):
        ApplicationFrontier(np.array(bandwidth), np.array(utility), np.array(choice), ("a",), RTT)


@pytest.mark.parametrize("rtt_s", [-0.001, math.nan, math.inf])
def test_frontier_needs_a_valid_rtt(rtt_s: float) -> None:
    with pytest.raises(ValueError, match="RTT"):
        ApplicationFrontier(np.array([0.0]), np.array([0.1]), np.array([[0]]), ("a",), rtt_s)


def test_frontier_records_the_rtt_of_its_curves() -> None:
    curve = ServiceCurve("a", 0.037, (UtilityStep("v", 0.0, 0.1, 0.1),))
    assert application_frontier([curve]).rtt_s == 0.037


def test_a_gain_of_rounding_noise_is_not_a_point() -> None:
    """0.4 + 0.2 is 0.6000000000000001 but 0.1 + 0.5 is 0.6: the dearer sum is no better."""
    a = staircase("a", [(0.0, 0.1), (100.0, 0.4)])
    b = staircase("b", [(0.0, 0.2), (10.0, 0.5)])
    assert 0.4 + 0.2 > 0.1 + 0.5  # the noise this is about
    frontier = application_frontier([a, b])
    assert frontier.bandwidth_bps.tolist() == [0.0, 10.0, 110.0]
    assert frontier.choice.tolist() == [[0, 0], [0, 1], [1, 1]]
    assert frontier.best_within(100.0) == 1


def test_utility_threshold() -> None:
    assert utility_threshold(0.5) == 0.5 + UTILITY_TOL
    assert utility_threshold(-0.5) == -0.5 + UTILITY_TOL
    assert utility_threshold(1e3) == pytest.approx(1e3 + 1e3 * UTILITY_TOL, rel=0, abs=1e-15)
    np.testing.assert_array_equal(
        utility_threshold(np.array([0.5, -3.0])), [0.5 + UTILITY_TOL, -3.0 + 3 * UTILITY_TOL]
    )


def test_no_frontier_step_is_within_the_tolerance_on_the_reference_bundle(
    reference_tables: ReferenceTables,
) -> None:
    """Every point of every frontier (default grid, 0-200 ms) buys more than noise: before the
    tolerance, RTT 0 had a point at 1003 Mbps only 4.4e-16 above the one at 442 Mbps."""
    compilation = compile_rows(*reference_tables, Settings())
    for rtt_ms, frontier in zip(compilation.settings.rtt_ms, compilation.frontiers, strict=True):
        u = frontier.utility
        gains = np.diff(u)
        assert (gains > UTILITY_TOL * np.maximum(1.0, np.abs(u[:-1]))).all(), rtt_ms
        assert frontier.rtt_s == rtt_ms / 1e3
    at_0 = compilation.frontiers[0]
    i = at_0.best_within(1003.0197773725919e6)
    assert at_0.bandwidth_bps[i] == pytest.approx(442.1920021459105e6)
