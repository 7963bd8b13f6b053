#!/usr/bin/env bash
# The project's measured H100 reference: the cloud role of the full default catalog.
# Prepared for a session lent a GPU machine (the device tool): one call, about 500 samples per
# stage, a budget that ends well inside a 10-minute command; results land in $OUT (or out/).
# That machine has its own Python and torch and no registry: carry effdet, timm, omegaconf
# and opencv-python-headless as wheels in .whl/ (see the device README) and install them to
# /tmp/site first. That machine may lack scikit-image too: export the built-in frames here first
# (`.venv/bin/python scripts/export_frames.py .frames`, an ignored folder) and name `.frames` in
# the call's carry. Afterwards copy the files to artifacts/profiles/ and commit them.
set -euo pipefail
cd "$(dirname "$0")/.."
DEST=${OUT:-out}
mkdir -p "$DEST"
PY=${PY:-python3}
[ -x .venv/bin/python ] && PY=.venv/bin/python
export HF_HUB_OFFLINE=1 PYTHONUNBUFFERED=1 PYTHONPATH=".${PYTHONPATH:+:$PYTHONPATH}"
frames=()
if [ -f .frames/args.txt ]; then read -ra frames < .frames/args.txt; fi
if command -v nvidia-smi >/dev/null; then
    nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$DEST/gpu.txt"
fi
"$PY" -m profiler.cli --device "${DEVICE:-h100}" --role cloud --samples "${SAMPLES:-500}" \
    --warmup 20 --budget "${BUDGET:-420}" "${frames[@]}" --out "$DEST/h100-cloud.parquet" --quiet --json \
    > "$DEST/h100-cloud-summary.json"
