"""Issues 13 and 19: the vehicle's costs as the fleet grows. K = 6, 24 and 48 detection
services, each the TURBO authors' 49 cloud configurations and ED1 jittered per service with a
fixed seed (conftest.py `fleet`), RTT grid 0:300:1 ms, every other setting the default: compile
time, bundle size, load, the allocation at random readings (each call timed, the first at an
RTT included), the steady lookup, PuLP/CBC's ILP on the same instance, and the branch and
bound on the 2^K instance the LP bound cannot prune.

    .venv/bin/pytest benchmarks/test_bench_scale.py

Targets: 48 services compile < 2 s, bundle <= 5 MB (asserted always: a size, not a time), load
< 0.2 s, every allocation at random readings < 10 ms; the 2^K instance proved optimal in
< 10 ms at K = 20, and answered with its proof or bound in < 10 ms at K = 48 (reported, not
asserted); 6 services steady <= 5 us. The figures are printed at the end of the run (README
"Scale" states them).
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from curves.allocate import Allocation
from curves.build import write_bundle
from curves.bundle import Bundle
from curves.compile import Resolution, Settings, compile_curves, rtt_grid
from curves.knapsack import Knapsack
from curves.utility import ServiceCurve, UtilityStep

SIZES = (6, 24, 48)
BANDWIDTH_MBPS, RTT_MS = 150.0, 20.0
TARGET_K = 48
COMPILE_TARGET_S, BUNDLE_TARGET_BYTES, LOAD_TARGET_S = 2.0, 5_000_000, 0.2
CALL_TARGET_S, STEADY_TARGET_S = 10e-3, 5e-6
SETTINGS = Settings(rtt_ms=rtt_grid(0, 300, 1))
READINGS = 200
ILP_READINGS = 5


@pytest.fixture(scope="module")
def bundles(
    fleet: Callable[[int], Resolution], tmp_path_factory: pytest.TempPathFactory
) -> dict[int, Path]:
    paths = {}
    for k in SIZES:
        paths[k] = tmp_path_factory.mktemp(f"k{k}") / "scale.curves.zip"
        write_bundle(paths[k], compile_curves(fleet(k), SETTINGS), [])
    return paths


@pytest.mark.parametrize("k", SIZES)
def test_compile(benchmark, fleet, summary, k: int) -> None:  # type: ignore[no-untyped-def]
    compilation = benchmark.pedantic(compile_curves, (fleet(k), SETTINGS), rounds=3, iterations=1)
    stored = [f for f in compilation.frontiers if f is not None]
    if benchmark.disabled:
        return
    points = [len(f) for f in stored if len(f) > 1]
    benchmark.extra_info.update(stored_frontiers=len(stored))
    summary.append(
        f"K={k}: compile {benchmark.stats['median']:.2f} s, frontiers stored at {len(stored)} "
        f"of {len(SETTINGS.rtt_ms)} RTTs (<= {SETTINGS.max_points} points"
        + (f"; median {int(np.median(points))} where a cloud step exists)" if points else ")")
    )
    if k == TARGET_K:
        assert benchmark.stats["median"] < COMPILE_TARGET_S


def _timed(what: Callable[[], object]) -> float:
    start = time.perf_counter()
    what()
    return time.perf_counter() - start


@pytest.mark.parametrize("k", SIZES)
def test_load(benchmark, bundles, summary, k: int) -> None:  # type: ignore[no-untyped-def]
    size = bundles[k].stat().st_size
    if k == TARGET_K:
        assert size <= BUNDLE_TARGET_BYTES
    benchmark.pedantic(Bundle.load, (bundles[k],), rounds=5, iterations=1)
    if benchmark.disabled:
        return
    benchmark.extra_info.update(bundle_bytes=size)
    summary.append(f"K={k}: bundle {size / 1e6:.2f} MB, load {benchmark.stats['median']:.3f} s")
    if k == TARGET_K:
        assert benchmark.stats["median"] < LOAD_TARGET_S


def _readings(seed: int = 19) -> list[tuple[float, float]]:
    """Bandwidths log-uniform over 1 Mbps - 30 Gbps, RTTs uniform over 0-130 ms (where cloud
    steps exist), half of them between grid points."""
    rng = np.random.default_rng(seed)
    mbps = 10 ** rng.uniform(0.0, np.log10(30_000.0), READINGS)
    rtt = np.where(
        rng.random(READINGS) < 0.5, rng.integers(0, 131, READINGS), rng.uniform(0, 130, READINGS)
    )
    return list(zip(mbps.tolist(), rtt.tolist(), strict=True))


@pytest.mark.parametrize("k", SIZES)
def test_allocations_at_random_readings(benchmark, bundles, summary, k: int) -> None:  # type: ignore[no-untyped-def]
    """Every call on a fresh bundle timed on its own (the first at an RTT reads its curves
    and prepares its branch and bound); then PuLP/CBC on the first readings."""
    readings = _readings()
    bundle = Bundle.load(bundles[k])
    calls: list[float] = []
    answers: list[Allocation] = []

    def run() -> None:
        gc.disable()  # as timeit does: a collection of this process's heap is not the call's
        try:
            for mbps, rtt in readings:
                start = time.perf_counter()
                answers.append(bundle.allocate(mbps, rtt))
                calls.append(time.perf_counter() - start)
        finally:
            gc.enable()

    benchmark.pedantic(run, rounds=1, iterations=1)
    assert all(a.fallback is None and a.bound is None for a in answers)
    if benchmark.disabled:
        return
    ilp = [_timed(lambda r=r: bundle.allocate(*r, solver="pulp")) for r in readings[:ILP_READINGS]]
    solvers = sorted({a.solver for a in answers})
    benchmark.extra_info.update(call_median_s=float(np.median(calls)), call_max_s=max(calls))
    summary.append(
        f"K={k}: {READINGS} allocations at random readings ({', '.join(solvers)}): median "
        f"{np.median(calls) * 1e3:.2f} ms, max {max(calls) * 1e3:.2f} ms; PuLP/CBC on the first "
        f"{ILP_READINGS}: median {np.median(ilp) * 1e3:.0f} ms, max {max(ilp) * 1e3:.0f} ms"
    )
    if k == TARGET_K:
        assert max(calls) < CALL_TARGET_S


def test_steady_lookup_at_6_services(benchmark, bundles, summary) -> None:  # type: ignore[no-untyped-def]
    bundle = Bundle.load(bundles[6])
    bundle.allocate(BANDWIDTH_MBPS, RTT_MS)
    allocation = benchmark(bundle.allocate, BANDWIDTH_MBPS, RTT_MS)
    assert allocation.fallback is None and allocation.solver == "frontier"
    if benchmark.disabled:
        return
    summary.append(f"K=6: steady lookup {benchmark.stats['median'] * 1e6:.2f} us")
    assert benchmark.stats["median"] <= STEADY_TARGET_S


def two_to_the_k(k: int, seed: int = 13) -> list[ServiceCurve]:
    """One cloud configuration per service, utility gain proportional to payload."""
    rng = np.random.default_rng(seed)
    sizes = np.round(rng.uniform(1e6, 2e6, k))
    return [
        ServiceCurve(
            f"s{i}",
            0.02,
            (UtilityStep("floor", 0.0, 0.3, 0.3), UtilityStep("cloud", b, 0.3 + 1e-7 * b, 0.4)),
        )
        for i, b in enumerate(sizes.tolist())
    ]


@pytest.mark.parametrize("k", [20, 48])
def test_the_2_to_the_k_instance(benchmark, summary, k: int) -> None:  # type: ignore[no-untyped-def]
    curves = two_to_the_k(k)
    budget = float(round(0.47 * sum(c.steps[1].bandwidth_bps for c in curves)))
    solution = benchmark(lambda: Knapsack(curves).solve(budget))
    assert solution.proved == (k == 20)
    if benchmark.disabled:
        return
    gap = solution.bound - solution.utility
    summary.append(
        f"2^K instance, K={k}: prepare + solve median {benchmark.stats['median'] * 1e3:.2f} ms, "
        f"max {benchmark.stats['max'] * 1e3:.2f} ms, {solution.nodes:,} partial choices, "
        + ("proved optimal" if solution.proved else f"bound {gap:.3g} above the answer")
    )
