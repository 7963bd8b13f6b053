"""Allocation speed through the public API, `Bundle.load(path).allocate(...)`, on the
six-service reference bundle (benchmarks/conftest.py): the frontier lookup against the
branch and bound (what the vehicle solves where no frontier is stored) and the paper's ILP in
PuLP/CBC and in HiGHS, at 150 Mbps and RTT 20 ms (a grid point) and 19.5 ms
(between grid points: the 20 ms curves, with a note), in one run.

    .venv/bin/pytest benchmarks/test_bench_allocate.py

Targets (issue 4): frontier median <= 5 us and >= 1000x faster than PuLP/CBC in the same run,
at both RTTs. The medians and ratios are printed at the end of the run.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from curves.bundle import Bundle

SOLVERS = ("frontier", "bnb", "pulp", "highs")
BANDWIDTH_MBPS = 150.0
RTTS_MS = (20.0, 19.5)
"""A grid point, and an RTT between grid points (the lookup maps it to 20 ms and notes it)."""
FRONTIER_TARGET_S = 5e-6
PULP_RATIO_TARGET = 1000.0


@pytest.fixture(scope="module")
def medians(summary: list[str]) -> Iterator[dict[tuple[float, str], float]]:
    """Median seconds per (RTT, solver), filled by the tests; summarised at the end."""
    found: dict[tuple[float, str], float] = {}
    yield found
    for rtt in RTTS_MS:
        if (rtt, "frontier") not in found:
            continue
        frontier = found[rtt, "frontier"]
        parts = [f"frontier {frontier * 1e6:.2f} us"]
        parts += [
            f"{s} {found[rtt, s] * 1e3:.3f} ms ({found[rtt, s] / frontier:,.0f}x the frontier)"
            for s in SOLVERS[1:]
            if (rtt, s) in found
        ]
        summary.append(f"allocate medians via Bundle.allocate at {rtt:g} ms: {'; '.join(parts)}")


_UTILITY: dict[int, float] = {}


@pytest.mark.parametrize("rtt_ms", RTTS_MS)
@pytest.mark.parametrize("solver", SOLVERS)
def test_allocate(  # type: ignore[no-untyped-def]
    benchmark,
    reference_bundle: Bundle,
    medians: dict[tuple[float, str], float],
    solver: str,
    rtt_ms: float,
) -> None:
    result = benchmark(
        reference_bundle.allocate, bandwidth_mbps=BANDWIDTH_MBPS, rtt_ms=rtt_ms, solver=solver
    )
    on_grid = rtt_ms in reference_bundle.rtt_grid_ms
    assert result.fallback is None and result.solver == solver
    assert (result.note is None) == on_grid
    # every solver, and 19.5 ms (the 20 ms curves), give the same optimum
    assert result.utility == pytest.approx(_UTILITY.setdefault(0, result.utility), abs=1e-9)
    benchmark.extra_info["frontier_points"] = len(reference_bundle.frontier(rtt_ms))
    benchmark.extra_info["utility"] = result.utility
    if benchmark.disabled:
        return
    median = medians[rtt_ms, solver] = benchmark.stats.stats.median
    if solver == "frontier":
        assert median <= FRONTIER_TARGET_S, f"frontier median {median * 1e6:.2f} us"
    elif (rtt_ms, "frontier") in medians:
        ratio = median / medians[rtt_ms, "frontier"]
        benchmark.extra_info["times_slower_than_frontier"] = ratio
        if solver == "pulp":
            assert ratio >= PULP_RATIO_TARGET, f"frontier only {ratio:,.0f}x faster than pulp"
