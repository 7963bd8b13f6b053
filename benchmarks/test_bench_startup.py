"""Issue 22's target: every command refuses syntax, catalog and missing-file errors within 1 s
of its start. Each case is a fresh process (`python -m <cli>`, as the installed command runs
it), timed from start to exit; tests/test_startup.py checks, untimed, that these paths import
no torch or OpenCV."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TARGET_S = 1.0
"""Start to exit of a refusal (issue 22)."""

CASES = {
    "turbo-profile --services nosuch": ("profiler.cli", "--services", "nosuch"),
    "turbo-profile --configs nothing-*": ("profiler.cli", "--configs", "nothing-*"),
    "turbo-profile --checkpoint missing": ("profiler.cli", "--checkpoint", "ed4=/nonexistent.pth"),
    "turbo-profile --samples x (syntax)": ("profiler.cli", "--samples", "x"),
    "turbo-profile --device cuda": ("profiler.cli", "--device", "cuda"),
    "turbo-profile compare missing": ("profiler.cli", "compare", "/nonexistent/a.parquet", "b"),
    "turbo-curves build missing": (
        "curves.cli",
        *("build", "--accuracy", "/nonexistent.csv", "--config-table", "/nonexistent.parquet"),
        *("-o", "never.curves.zip"),
    ),
    "turbo-curves show missing": ("curves.cli", "show", "/nonexistent.curves.zip", "--rtt", "20"),
    "turbo-eval run missing dataset": (
        "evaluator.cli",
        "--dataset",
        "/nonexistent.json",
        "-o",
        "a",
    ),
}
ANSWERS = {"turbo-profile --list-configs": ("profiler.cli", "--list-configs")}
"""Not refusals, but answered without torch too (the issue: 21-34 s before)."""


def _run(cwd: Path, module: str, *argv: str) -> int:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1"}
    done = subprocess.run(
        [sys.executable, "-m", module, *argv], cwd=cwd, env=env, capture_output=True, check=False
    )
    return done.returncode


@pytest.mark.parametrize("case", [*CASES, *ANSWERS])
def test_startup(benchmark, summary, tmp_path, case: str) -> None:  # type: ignore[no-untyped-def]
    if case == "turbo-profile --device cuda":
        from profiler.device import nvidia_trace

        if nvidia_trace() is not None:
            pytest.skip("this machine has an NVIDIA GPU: --device cuda is not a refusal here")
    module, *argv = CASES.get(case) or ANSWERS[case]
    code = benchmark.pedantic(_run, args=(tmp_path, module, *argv), rounds=5, iterations=1)
    assert code == (0 if case in ANSWERS else 2)
    assert list(tmp_path.iterdir()) == []  # nothing written
    if benchmark.disabled:
        return
    median = benchmark.stats["median"]
    summary.append(f"{case}: {median:.2f} s from start to exit (median of 5)")
    assert median < TARGET_S, f"{case}: {median:.2f} s, target {TARGET_S} s"
