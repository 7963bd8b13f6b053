"""Issue 13: the vehicle's costs as the fleet grows. K = 6, 24 and 48 detection services, each
the TURBO authors' 49 cloud configurations and ED1 jittered per service with a fixed seed
(benchmarks/scale.py), RTT grid 0:300:1 ms as in the issue's table: compile time, bundle size,
load time, first allocation (reads that RTT's frontier row group) and steady allocation.

    .venv/bin/pytest benchmarks/test_bench_scale.py

Targets: 48 services compile < 2 s, bundle < 5 MB, load < 0.2 s, steady allocation <= 5 us,
exact or within the recorded epsilon. 6 and 24 services are exact (the default); 48 services
use --frontier-epsilon 1% (exact is ~6,600 points per RTT). The sizes, points and bounds are
printed at the end of the run (README "Scale" states them).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from scale import jittered

from curves.build import write_bundle
from curves.bundle import Bundle
from curves.compile import Compilation, Resolution, Settings, compile_curves, rtt_grid

SIZES = {6: (0.0, False), 24: (0.0, False), 48: (0.01, True)}
"""K -> (frontier epsilon, relative)."""
BANDWIDTH_MBPS, RTT_MS = 150.0, 20.0
TARGET_K = 48
"""The fleet size the issue's targets are for."""
COMPILE_TARGET_S, BUNDLE_TARGET_MB, LOAD_TARGET_S, STEADY_TARGET_S = 2.0, 5.0, 0.2, 5e-6


def _settings(k: int) -> Settings:
    epsilon, relative = SIZES[k]
    return Settings(
        rtt_ms=rtt_grid(0, 300, 1), frontier_epsilon=epsilon, frontier_relative=relative
    )


@pytest.fixture(scope="module")
def instances(reference_compilation: Compilation) -> dict[int, Resolution]:
    front = tuple(
        c for c in reference_compilation.resolution.configurations if c.service == "front"
    )
    return {k: jittered(front, k) for k in SIZES}


@pytest.fixture(scope="module")
def bundles(
    instances: dict[int, Resolution], tmp_path_factory: pytest.TempPathFactory
) -> dict[int, Path]:
    paths = {}
    for k, resolution in instances.items():
        paths[k] = tmp_path_factory.mktemp(f"k{k}") / "scale.curves.zip"
        write_bundle(paths[k], compile_curves(resolution, _settings(k)), [])
    return paths


@pytest.mark.parametrize("k", SIZES)
def test_compile(benchmark, instances, summary, k: int) -> None:  # type: ignore[no-untyped-def]
    compilation = benchmark.pedantic(
        compile_curves, (instances[k], _settings(k)), rounds=3, iterations=1
    )
    # Past SLO - t_exec no cloud configuration is feasible and the frontier is its one
    # all-on-vehicle point: the median is over the RTTs where the network can add something.
    points = [len(f) for f in compilation.frontiers if len(f) > 1]
    worst = max(f.epsilon for f in compilation.frontiers)
    if benchmark.disabled:
        return
    benchmark.extra_info.update(
        points_median=int(np.median(points)), points_max=max(points), epsilon_max=worst
    )
    summary.append(
        f"K={k}: compile {benchmark.stats['median']:.2f} s, frontier points per RTT median "
        f"{int(np.median(points))} / max {max(points)} over the {len(points)} RTTs with a cloud "
        f"step, {sum(f.capped for f in compilation.frontiers)} RTTs capped, "
        f"largest bound {worst:.3g}"
    )
    if k == TARGET_K:
        assert benchmark.stats["median"] < COMPILE_TARGET_S


def _timed(what: Callable[[], object]) -> float:
    start = time.perf_counter()
    what()
    return time.perf_counter() - start


@pytest.mark.parametrize("k", SIZES)
def test_load_and_first_allocation(benchmark, bundles, summary, k: int) -> None:  # type: ignore[no-untyped-def]
    """Load, then the first allocation at 20 ms (reads and builds that RTT only)."""
    loaded: list[Bundle] = []
    first: list[float] = []

    def load() -> None:
        bundle = Bundle.load(bundles[k])
        first.append(_timed(lambda: bundle.allocate(BANDWIDTH_MBPS, RTT_MS)))
        loaded.append(bundle)

    benchmark.pedantic(load, rounds=5, iterations=1)
    size = bundles[k].stat().st_size / 1e6
    if benchmark.disabled:
        return
    benchmark.extra_info.update(bundle_mb=size, first_allocation_s=float(np.median(first)))
    summary.append(
        f"K={k}: bundle {size:.2f} MB, load + first allocation {benchmark.stats['median']:.3f} s "
        f"(first allocation {np.median(first) * 1e3:.1f} ms)"
    )
    if k == TARGET_K:
        assert size < BUNDLE_TARGET_MB and benchmark.stats["median"] < LOAD_TARGET_S


@pytest.mark.parametrize("k", SIZES)
def test_steady_allocation(benchmark, bundles, summary, k: int) -> None:  # type: ignore[no-untyped-def]
    bundle = Bundle.load(bundles[k])
    bundle.allocate(BANDWIDTH_MBPS, RTT_MS)
    allocation = benchmark(bundle.allocate, BANDWIDTH_MBPS, RTT_MS)
    assert allocation.fallback is None and len(allocation.services) == k
    if benchmark.disabled:
        return
    summary.append(f"K={k}: steady allocation {benchmark.stats['median'] * 1e6:.2f} us")
    if k == TARGET_K:
        assert benchmark.stats["median"] <= STEADY_TARGET_S
