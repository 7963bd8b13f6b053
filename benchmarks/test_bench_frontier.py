"""Compiling every service curve and application frontier of the six-service instance (the
reference bundle's configurations, benchmarks/conftest.py) over a 0-300 ms RTT grid at 1 ms
steps. Target (issue 3): under 0.5 s in total."""

from __future__ import annotations

import numpy as np

from curves.frontier import ApplicationFrontier, application_frontier
from curves.simulate import Service
from curves.utility import service_curves

RTT_GRID_MS = np.arange(301.0)


def compile_frontiers(services: tuple[Service, ...]) -> list[ApplicationFrontier]:
    per_service = [
        service_curves(s.name, s.candidates, RTT_GRID_MS, s.t_slo_ms, s.late_utility)
        for s in services
    ]
    return [application_frontier(curves) for curves in zip(*per_service, strict=True)]


def test_compile_frontiers(benchmark, six_services) -> None:  # type: ignore[no-untyped-def]
    frontiers = benchmark(compile_frontiers, six_services)
    assert len(frontiers) == len(RTT_GRID_MS)
    benchmark.extra_info["frontier_points_at_20ms"] = len(frontiers[20])
    benchmark.extra_info["frontier_points_total"] = sum(len(f) for f in frontiers)
