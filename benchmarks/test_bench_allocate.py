"""Allocation speed through the public API, `Bundle.load(path).allocate(...)`, on the
six-service reference bundle (benchmarks/conftest.py): the frontier lookup against the
paper's ILP in PuLP/CBC and in HiGHS, at 150 Mbps and RTT 20 ms, in one run.

    .venv/bin/pytest benchmarks/test_bench_allocate.py

Targets (issue 4): frontier median <= 5 us and >= 1000x faster than PuLP/CBC in the same run.
The medians and ratios are printed at the end of the run.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from curves.bundle import Bundle

pytestmark = pytest.mark.filterwarnings("ignore:PULP_CBC_CMD is deprecated:DeprecationWarning")

SOLVERS = ("frontier", "pulp", "highs")
BANDWIDTH_MBPS = 150.0
RTT_MS = 20.0
FRONTIER_TARGET_S = 5e-6
PULP_RATIO_TARGET = 1000.0


@pytest.fixture(scope="module")
def medians(summary: list[str]) -> Iterator[dict[str, float]]:
    """Median seconds per solver, filled by the tests; summarised at the end of the run."""
    found: dict[str, float] = {}
    yield found
    if "frontier" not in found:
        return
    parts = [f"frontier {found['frontier'] * 1e6:.2f} us"]
    parts += [
        f"{s} {found[s] * 1e3:.2f} ms ({found[s] / found['frontier']:,.0f}x the frontier)"
        for s in SOLVERS[1:]
        if s in found
    ]
    summary.append(f"allocate medians via Bundle.allocate: {'; '.join(parts)}")


_UTILITY: dict[str, float] = {}


@pytest.mark.parametrize("solver", SOLVERS)
def test_allocate(  # type: ignore[no-untyped-def]
    benchmark, reference_bundle: Bundle, medians: dict[str, float], solver: str
) -> None:
    result = benchmark(
        reference_bundle.allocate, bandwidth_mbps=BANDWIDTH_MBPS, rtt_ms=RTT_MS, solver=solver
    )
    assert result.fallback is None and result.note is None and result.solver == solver
    _UTILITY[solver] = result.utility
    assert result.utility == pytest.approx(next(iter(_UTILITY.values())), abs=1e-9)
    benchmark.extra_info["frontier_points"] = len(reference_bundle.frontier(RTT_MS))
    benchmark.extra_info["utility"] = result.utility
    if benchmark.disabled:
        return
    median = medians[solver] = benchmark.stats.stats.median
    if solver == "frontier":
        assert median <= FRONTIER_TARGET_S, f"frontier median {median * 1e6:.2f} us"
    elif "frontier" in medians:
        ratio = median / medians["frontier"]
        benchmark.extra_info["times_slower_than_frontier"] = ratio
        if solver == "pulp":
            assert ratio >= PULP_RATIO_TARGET, f"frontier only {ratio:,.0f}x faster than pulp"
