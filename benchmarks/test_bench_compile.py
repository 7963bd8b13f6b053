"""Compile, write and load the six-service reference catalog over a 0-300 ms RTT grid (1 ms).

    .venv/bin/pytest benchmarks/test_bench_compile.py

Target (issue 3): compiling under 0.5 s on this CPU.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from curves.build import write_bundle
from curves.bundle import Bundle
from curves.compile import Compilation, Settings, compile_rows, rtt_grid
from formats.tables import AccuracyRow, ConfigRow

TARGET_S = 0.5


@pytest.fixture(scope="module")
def inputs(
    reference_tables: tuple[tuple[ConfigRow, ...], tuple[AccuracyRow, ...]],
) -> tuple[tuple[ConfigRow, ...], tuple[AccuracyRow, ...], Settings]:
    return (*reference_tables, Settings(rtt_ms=rtt_grid(0, 300, 1)))


@pytest.fixture(scope="module")
def compilation(
    inputs: tuple[tuple[ConfigRow, ...], tuple[AccuracyRow, ...], Settings],
) -> Compilation:
    return compile_rows(*inputs)


def test_bench_compile(benchmark, inputs) -> None:  # type: ignore[no-untyped-def]
    result = benchmark.pedantic(compile_rows, args=inputs, rounds=5, warmup_rounds=1)
    assert len(result.resolution.services) == 6 and len(result.frontiers) == 301
    if benchmark.disabled:
        return
    assert benchmark.stats.stats.median < TARGET_S


def test_bench_write(benchmark, compilation, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    benchmark.pedantic(write_bundle, args=(tmp_path / "b.zip", compilation, []), rounds=5)


def test_bench_load(benchmark, compilation, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    write_bundle(tmp_path / "b.zip", compilation, [])
    bundle = benchmark.pedantic(Bundle.load, args=(tmp_path / "b.zip",), rounds=5)
    assert len(bundle.rtt_grid_ms) == 301
