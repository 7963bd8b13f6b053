#!/usr/bin/env bash
# The main job on the built-in defaults: set up .venv, then profile this machine's CPU as the
# vehicle on the built-in sample frames and print the summary.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export HF_HUB_OFFLINE=1
OUT=${OUT:-out}
mkdir -p "$OUT"
.venv/bin/turbo-profile --device cpu --role vehicle --samples "${SAMPLES:-30}" --warmup 2 \
    --out "$OUT/cpu-vehicle.parquet"
