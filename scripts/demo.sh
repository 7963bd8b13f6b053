#!/usr/bin/env bash
# The main job on the built-in defaults: set up .venv; profile this machine's CPU as the vehicle
# on the built-in sample frames (cameras) and synthetic scenes (motion: rasterize + MotionCNN,
# and the track serialization of the cloud configurations; MotionCNN takes seconds a run on a
# CPU, so motion stages get MOTION_SAMPLES runs); build a utility-curve bundle from that
# profile, the published cloud references (or a measured H100 profile in artifacts/profiles/
# when there is one; motion-configs.parquet serves only the cloud MTR row, the measured
# motioncnn-vehicle row replaces its published one) and the reference accuracy table; verify
# it; show and plot the curves at 20 ms RTT; allocate 150 Mbps; simulate the paper's policies
# (B0, B1, B2, TURBO) over 0-1000 Mbps. Where this CPU's on-vehicle
# models miss their SLOs, build (stderr), show and plot say so: late results earn nothing.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export HF_HUB_OFFLINE=1
OUT=${OUT:-out}
REF=artifacts/reference
mkdir -p "$OUT"
.venv/bin/turbo-profile --device cpu --role vehicle --samples "${SAMPLES:-30}" --warmup 2 --resume \
    --task-samples "motion=${MOTION_SAMPLES:-3}" --builtin-scenes "${SCENES:-4}" \
    --out "$OUT/cpu-vehicle.parquet"
cloud=(--config-table "$REF/turbo-authors-configs.parquet")
if [ -f artifacts/profiles/h100-cloud.parquet ]; then
    cloud=(--cloud-profile artifacts/profiles/h100-cloud.parquet)
fi
# A quick look, not a fleet profile: 30 samples per stage and payloads from 4 built-in stand-in
# frames cannot support a P99 (459 of each are needed at 99% confidence), so the build passes
# --allow-weak and records every such row in the manifest (show, plot and verify report them).
# The measured rows are at their upper bounds (the default statistic); the reference tables'
# published point P99s keep their statistic, which the build records and says.
echo "demo: --allow-weak: ${SAMPLES:-30} samples and 4 built-in stand-in frames are a quick look, too few for a P99 claim (459)"
.venv/bin/turbo-curves build --vehicle-profile "$OUT/cpu-vehicle.parquet" "${cloud[@]}" \
    --config-table "$REF/motion-configs.parquet" --accuracy "$REF/reference-accuracy.csv" \
    --allow-weak -o "$OUT/demo.curves.zip"
.venv/bin/turbo-curves verify "$OUT/demo.curves.zip"
.venv/bin/turbo-curves show "$OUT/demo.curves.zip" --rtt 20
.venv/bin/turbo-curves plot "$OUT/demo.curves.zip" --rtt 20 -o "$OUT/curves-rtt20.png"
.venv/bin/turbo-curves allocate "$OUT/demo.curves.zip" --bandwidth 150Mbps --rtt 20ms
.venv/bin/turbo-curves simulate "$OUT/demo.curves.zip" --bandwidth 0:1000:5 --rtt 20 \
    -o "$OUT/simulate-rtt20.png" --csv > "$OUT/simulate-rtt20.csv"
