"""Issue 19: exact allocation at fleet size. 48 jittered camera services (the authors' 49
configurations per camera) built with the defaults: a small bundle, and the vehicle's default
allocation equal to an independent exact ILP optimum at random readings, capped RTTs (where no
frontier is stored) included. Times are benchmarks/test_bench_scale.py's; this asserts
behaviour only."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from helpers import needs_compile

from curves.allocate import Allocation, allocate
from curves.build import write_bundle
from curves.bundle import Bundle
from curves.compile import Resolution, Settings, compile_curves, rtt_grid
from curves.frontier import ApplicationFrontier, application_frontier

K = 48
GRID = rtt_grid(0, 300, 1)
BUNDLE_LIMIT_BYTES = 5_000_000


@pytest.fixture(scope="module")
def fleet_bundle(
    fleet: Callable[[int], Resolution], tmp_path_factory: pytest.TempPathFactory
) -> Bundle:
    path = tmp_path_factory.mktemp("fleet") / "fleet.curves.zip"
    write_bundle(path, compile_curves(fleet(K), Settings(rtt_ms=GRID)), [])
    return Bundle.load(path)


def test_the_default_fleet_bundle_is_small(fleet_bundle: Bundle) -> None:
    """Staircases only where the frontier would be large: no --frontier-epsilon needed."""
    assert Path(fleet_bundle.path).stat().st_size <= BUNDLE_LIMIT_BYTES
    assert fleet_bundle.manifest["frontier"]["epsilon"] == 0.0
    # The RTTs where cloud steps exist store no frontier: thousands of points there.
    assert fleet_bundle.frontier(20) is None and fleet_bundle.stored_frontiers < len(GRID)
    fleet_bundle.verify()


def _readings(n: int, seed: int) -> list[tuple[float, float]]:
    """Bandwidths log-uniform over 1 Mbps - 30 Gbps (a camera's steps run to ~700 Mbps), RTTs
    uniform over the grid where cloud steps exist, on and between grid points."""
    rng = np.random.default_rng(seed)
    mbps = 10 ** rng.uniform(0.0, np.log10(30_000.0), n)
    rtt = np.where(rng.random(n) < 0.5, rng.integers(0, 131, n), rng.uniform(0, 130, n))
    return list(zip(mbps.tolist(), rtt.tolist(), strict=True))


def _check(auto: Allocation, exact: Allocation, mbps: float) -> None:
    assert auto.fallback is None and auto.bound is None
    assert auto.solver in ("bnb", "frontier")  # the lookup where a frontier is stored
    assert auto.allocated_bps <= mbps * 1e6
    assert auto.utility == pytest.approx(exact.utility, abs=1e-9)
    assert auto.allocated_bps == pytest.approx(exact.allocated_bps, rel=1e-9)


def test_the_default_allocation_is_the_exact_frontier_optimum(fleet_bundle: Bundle) -> None:
    """Against the whole exact frontier of each RTT (~6,600 points, built here uncapped)."""
    frontiers: dict[int, ApplicationFrontier] = {}
    for mbps, rtt_ms in _readings(40, seed=19):
        at = fleet_bundle.grid_index(rtt_ms)
        curves = fleet_bundle.curves(rtt_ms)
        frontier = frontiers.setdefault(at, application_frontier(curves))
        lookup = allocate(curves, mbps * 1e6, rtt_ms / 1e3, "frontier", frontier)
        _check(fleet_bundle.allocate(mbps, rtt_ms), lookup, mbps)


@needs_compile
@pytest.mark.parametrize(("mbps", "rtt_ms"), _readings(2, seed=20))
def test_the_default_allocation_is_the_ilp_optimum(
    fleet_bundle: Bundle, mbps: float, rtt_ms: float
) -> None:
    """Against HiGHS (seconds a solve at 48 services: two readings)."""
    _check(fleet_bundle.allocate(mbps, rtt_ms), fleet_bundle.allocate(mbps, rtt_ms, "highs"), mbps)
