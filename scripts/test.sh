#!/usr/bin/env bash
# Set up the environment, then lint, type-check, run the test suite and (without arguments)
# each benchmark once.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export HF_HUB_OFFLINE=1
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/mypy
.venv/bin/python -m pytest "$@"
if [ $# -eq 0 ]; then
    # Each benchmark once, untimed: they stay runnable (timings: `.venv/bin/pytest benchmarks`).
    .venv/bin/python -m pytest benchmarks --benchmark-disable -q
fi
