"""Issue 21: one hour of trace, six services and five policies replays in under 5 s on one
core. The reference bundle's six services at 10 Hz (216,000 frames a policy), a generated
random walk around 150 Mbps in 100 ms steps (36,000 rows, reflected at 0), RTT 20 ms, and the
policies turbo, b0, b1, b2 and a Python allocator (`equal_share` below, called every period
with the documented request); the process is pinned to one CPU while it runs.

    .venv/bin/pytest benchmarks/test_bench_replay.py

Timed: reading the trace, the five replays (one process) and the summary, in CPU seconds of
the pinned process (`time.process_time`): on the shared development VM the wall clock also
counts whoever else runs on that core; the wall time is printed beside it. Writing the
Parquet log is timed once and printed, not asserted. Target: median < 5 s.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest

from curves.bundle import Bundle
from curves.replay.api import ReplayResult, read_traces, run
from curves.replay.harness import ReplaySettings

HOUR_S = 3600.0
TARGET_S = 5.0
POLICIES = ("turbo", "b0", "b1", "b2", "test_bench_replay:equal_share")


def equal_share(request: dict[str, Any]) -> dict[str, str]:
    """Each service the best step an equal share of the budget buys."""
    share = request["bandwidth_mbps"] / len(request["services"])
    answer = {}
    for s in request["services"]:
        fits = [step for step in s["steps"] if step["bandwidth_mbps"] <= share]
        answer[s["service"]] = fits[-1]["config"]
    return answer


@pytest.fixture(scope="module")
def hour(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rng = np.random.default_rng(21)
    steps = int(HOUR_S / 0.1)
    walk = np.abs(150.0 + np.cumsum(rng.normal(0.0, 3.0, steps)))
    path = tmp_path_factory.mktemp("hour") / "walk.csv"
    pa.csv.write_csv(pa.table({"time_s": np.arange(steps) * 0.1, "uplink_mbps": walk}), path)
    return path


@pytest.fixture()
def one_core() -> Iterator[None]:
    """The process (and every thread it starts) on one CPU for the test."""
    if not hasattr(os, "sched_setaffinity"):
        yield
        return
    before = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(before)})
    yield
    os.sched_setaffinity(0, before)


@pytest.mark.benchmark(timer=time.process_time)
def test_an_hour_six_services_five_policies(  # type: ignore[no-untyped-def]
    benchmark,
    reference_bundle: Bundle,
    hour: Path,
    summary: list[str],
    one_core: None,
    tmp_path: Path,
) -> None:
    settings = ReplaySettings(rtt_ms=20.0, policies=POLICIES)

    def replay() -> ReplayResult:
        return run(reference_bundle, read_traces([hour]), settings, progress=False)

    walls: list[float] = []

    def timed() -> ReplayResult:
        start = time.perf_counter()
        result = replay()
        walls.append(time.perf_counter() - start)
        return result

    result = benchmark.pedantic(timed, rounds=3, iterations=1)
    frames = result.frames.num_rows
    assert frames == 5 * 6 * 36_000
    if benchmark.disabled:
        return
    start = time.perf_counter()
    result.write(tmp_path / "hour.parquet")
    written = time.perf_counter() - start
    size = (tmp_path / "hour.parquet").stat().st_size / 1e6
    median = benchmark.stats["median"]
    late = {p: m["late_fraction"] for p, m in result.summary["policies"].items()}
    summary.append(
        f"replay: 1 h, 6 services, 5 policies ({frames:,} frames) on one core: median "
        f"{median:.2f} CPU s (target < {TARGET_S:g} s; wall {np.median(walls):.2f} s at load "
        f"{os.getloadavg()[0]:.1f}); writing the log {written:.2f} s, "
        f"{size:.1f} MB; late fractions "
        + ", ".join(f"{p.split(':')[-1]} {v:.3f}" for p, v in late.items())
    )
    assert median < TARGET_S
